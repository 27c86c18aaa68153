"""Datasets: ``compaction_id``, the last purge of the dataset the index has applied (issue #16).

Revision ID: 0006_i16
Revises: 0005_i11
Create Date: 2026-12-17

A purge (``storage.compact``) renumbers a dataset's episodes on disk; the index replays it
(``storage.index.compaction``) and records here which purge it reached, so a purge the index missed
is applied exactly once. Existing rows get NULL: no purge applied (none existed before this revision).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006_i16"
down_revision: str | Sequence[str] | None = "0005_i11"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("datasets") as batch:
        batch.add_column(sa.Column("compaction_id", sa.String(64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("datasets") as batch:
        batch.drop_column("compaction_id")
