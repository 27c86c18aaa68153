"""Episodes: ``interrupted`` flag for an episode recovered from a crash or kill (issue #16).

Revision ID: 0004_i16
Revises: 0003
Create Date: 2026-12-17

A partial episode that ``fsck --repair`` (or the station's start-up recovery) finished is kept but
flagged, so screening and training leave it out unless asked. Existing rows get false; the next
reindex sets the flag from the dataset (its sidecar record says ``recovered``).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004_i16"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("episodes") as batch:
        batch.add_column(sa.Column("interrupted", sa.Boolean(), nullable=False, server_default=sa.false()))


def downgrade() -> None:
    with op.batch_alter_table("episodes") as batch:
        batch.drop_column("interrupted")
