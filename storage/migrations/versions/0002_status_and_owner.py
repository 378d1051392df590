"""explicit episode status and owners; rounds 'done' -> 'finished'

Episodes get ``status`` (running / finished / aborted / failed) and ``owner``; training rounds
get ``owner``. Existing episodes with an end time are ``finished``; those without one were
interrupted before this revision existed and are ``aborted``.

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("episodes", schema=None) as b:
        b.add_column(
            sa.Column("status", sa.String(length=16), nullable=False, server_default="running")
        )
        b.add_column(sa.Column("owner", sa.String(length=128), nullable=True))
        b.create_index(b.f("ix_episodes_status"), ["status"], unique=False)
    with op.batch_alter_table("training_rounds", schema=None) as b:
        b.add_column(sa.Column("owner", sa.String(length=128), nullable=True))
    op.execute("UPDATE episodes SET status = 'finished' WHERE ended_at IS NOT NULL")
    op.execute("UPDATE episodes SET status = 'aborted' WHERE ended_at IS NULL")
    op.execute("UPDATE training_rounds SET status = 'finished' WHERE status = 'done'")


def downgrade() -> None:
    op.execute("UPDATE training_rounds SET status = 'done' WHERE status = 'finished'")
    with op.batch_alter_table("training_rounds", schema=None) as b:
        b.drop_column("owner")
    with op.batch_alter_table("episodes", schema=None) as b:
        b.drop_index(b.f("ix_episodes_status"))
        b.drop_column("owner")
        b.drop_column("status")
