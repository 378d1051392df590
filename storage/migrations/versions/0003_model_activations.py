"""model activations (the registry's undo stack for roll back)

Existing active versions get one activation row each, so a roll back right after the upgrade
knows what is active.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "model_activations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("model_version_id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("reason", sa.String(length=32), nullable=False),
        sa.Column("undone", sa.Boolean(), nullable=False),
        sa.ForeignKeyConstraint(["model_version_id"], ["model_versions.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("model_activations", schema=None) as b:
        b.create_index(b.f("ix_model_activations_model_version_id"), ["model_version_id"])
    op.execute(
        "INSERT INTO model_activations (model_version_id, at, reason, undone) "
        "SELECT id, created_at, 'activate', false FROM model_versions WHERE status = 'active'"
    )


def downgrade() -> None:
    with op.batch_alter_table("model_activations", schema=None) as b:
        b.drop_index(b.f("ix_model_activations_model_version_id"))
    op.drop_table("model_activations")
