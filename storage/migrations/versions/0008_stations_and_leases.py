"""stations and leases: the supervisor station (HILOBC_STATION) an episode was recorded at, and
the heartbeat of a running round or evaluation (its lease, seen from any host)

Revision ID: 0008
Revises: 0007
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # batch mode: SQLite cannot ALTER an indexed column in place on every version.
    with op.batch_alter_table("episodes") as b:
        b.add_column(sa.Column("station", sa.String(64), nullable=True))
        b.create_index("ix_episodes_station", ["station"])
    for table in ("training_rounds", "evaluations"):
        with op.batch_alter_table(table) as b:
            b.add_column(sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    for table in ("training_rounds", "evaluations"):
        with op.batch_alter_table(table) as b:
            b.drop_column("heartbeat_at")
    with op.batch_alter_table("episodes") as b:
        b.drop_index("ix_episodes_station")
        b.drop_column("station")
