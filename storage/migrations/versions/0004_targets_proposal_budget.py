"""route target points and the MOBC proposal on frames; the intervention budget on episodes

Existing frames keep null ``targets`` / ``a_mobc`` (collected before they were recorded);
existing episodes keep a null ``budget`` (no cap was recorded).

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("frames", schema=None) as b:
        b.add_column(sa.Column("targets", sa.JSON(), nullable=True))
        b.add_column(sa.Column("a_mobc", sa.JSON(), nullable=True))
    with op.batch_alter_table("episodes", schema=None) as b:
        b.add_column(sa.Column("budget", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("episodes", schema=None) as b:
        b.drop_column("budget")
    with op.batch_alter_table("frames", schema=None) as b:
        b.drop_column("a_mobc")
        b.drop_column("targets")
