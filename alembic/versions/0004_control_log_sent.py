"""Whether a control tick's cue went out at all (``control_log.sent``).

``delivered`` says whether the cue reached the subject as a command (false: advisory, or
not sent). A cue can also be held back altogether: the session stopped while the cue
waited for its row to be stored, or a shutdown came before the row was. A session that
continues is rate limited from the last cue that went out, so the log keeps the two
apart. Rows from before this revision have NULL (they were all sent).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-14 05:20:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Upgrade schema."""
    with op.batch_alter_table("control_log") as batch:
        batch.add_column(sa.Column("sent", sa.Boolean(), nullable=True))


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table("control_log") as batch:
        batch.drop_column("sent")
