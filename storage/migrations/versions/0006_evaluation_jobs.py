"""evaluations run by the trainer worker: status, owner, spec, error, finished_at

Existing evaluations were finished when they were stored.

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("evaluations", schema=None) as b:
        b.add_column(sa.Column("status", sa.String(16), nullable=False, server_default="finished"))
        b.add_column(sa.Column("owner", sa.String(128), nullable=True))
        b.add_column(sa.Column("spec", sa.JSON(), nullable=True))
        b.add_column(sa.Column("error", sa.Text(), nullable=True))
        b.add_column(sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("evaluations", schema=None) as b:
        for c in ("finished_at", "error", "spec", "owner", "status"):
            b.drop_column(c)
