"""Columns the session runtime records: phase, delivery and respiration per tick, alarm clearing.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12 20:40:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Upgrade schema."""
    with op.batch_alter_table("control_log") as batch:
        batch.add_column(sa.Column("phase", sa.String(length=32), nullable=True))
        batch.add_column(sa.Column("resp_rate", sa.Double(), nullable=True))
        batch.add_column(sa.Column("delivered", sa.Boolean(), nullable=True))
        batch.add_column(sa.Column("reason", sa.String(length=16), nullable=True))
    with op.batch_alter_table("alarms") as batch:
        batch.add_column(sa.Column("cleared_t", sa.Double(), nullable=True))


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table("alarms") as batch:
        batch.drop_column("cleared_t")
    with op.batch_alter_table("control_log") as batch:
        batch.drop_column("reason")
        batch.drop_column("delivered")
        batch.drop_column("resp_rate")
        batch.drop_column("phase")
