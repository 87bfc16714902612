"""Gas-analyser VO2 breaths, personal models, and the VO2 / PRBS columns of the control log.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-12 22:52:39.624169+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Upgrade schema."""
    op.create_table(
        "personal_models",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("subject_id", sa.Integer(), nullable=False),
        sa.Column("source_session_id", sa.Integer(), nullable=True),
        sa.Column("kind", sa.String(length=32), nullable=False),
        sa.Column("exercise", sa.String(length=16), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.Column("fit", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "exercise IN ('walking', 'cycling', 'rowing')", name=op.f("ck_personal_models_exercise")
        ),
        sa.CheckConstraint(
            "kind IN ('hr-arx', 'vo2-hammerstein')", name=op.f("ck_personal_models_kind")
        ),
        sa.ForeignKeyConstraint(
            ["source_session_id"],
            ["sessions.id"],
            name=op.f("fk_personal_models_source_session_id_sessions"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["subject_id"],
            ["subjects.id"],
            name=op.f("fk_personal_models_subject_id_subjects"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_personal_models")),
    )
    with op.batch_alter_table("personal_models", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_personal_models_subject_id"), ["subject_id"], unique=False
        )

    op.create_table(
        "vo2_measurements",
        sa.Column("id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("t", sa.Double(), nullable=False),
        sa.Column("vo2", sa.Double(), nullable=False),
        sa.CheckConstraint("vo2 >= 0", name=op.f("ck_vo2_measurements_vo2_nonnegative")),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["sessions.id"],
            name=op.f("fk_vo2_measurements_session_id_sessions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_vo2_measurements")),
    )
    with op.batch_alter_table("vo2_measurements", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_vo2_measurements_session_id"), ["session_id"], unique=False
        )

    with op.batch_alter_table("control_log", schema=None) as batch_op:
        batch_op.add_column(sa.Column("vo2_target", sa.Double(), nullable=True))
        batch_op.add_column(sa.Column("prbs_bit", sa.Integer(), nullable=True))


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table("control_log", schema=None) as batch_op:
        batch_op.drop_column("prbs_bit")
        batch_op.drop_column("vo2_target")

    with op.batch_alter_table("vo2_measurements", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_vo2_measurements_session_id"))

    op.drop_table("vo2_measurements")
    with op.batch_alter_table("personal_models", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_personal_models_subject_id"))

    op.drop_table("personal_models")
