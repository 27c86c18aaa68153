"""Episodes: CQ-onset 3 s near/CQ occupancy column (Experiment-2 summary) and a (dataset, status) index.

Revision ID: 0002
Revises: 0001
Create Date: 2026-05-20

Existing episodes get NULL occupancy (unknown until the next reindex recomputes it from the
dataset); the CHECK needs a table rebuild on SQLite, which batch mode does while keeping every row
and id, so labels keep pointing at their episodes.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("episodes") as batch:
        batch.add_column(sa.Column("cq_onset_3s_near_occupancy", sa.Float(), nullable=True))
        batch.create_check_constraint(
            op.f("ck_episodes_onset_occupancy_fraction"),
            "cq_onset_3s_near_occupancy IS NULL"
            " OR (cq_onset_3s_near_occupancy >= 0 AND cq_onset_3s_near_occupancy <= 1)",
        )
    op.create_index(op.f("ix_episodes_dataset_status"), "episodes", ["dataset_id", "status"])


def downgrade() -> None:
    op.drop_index(op.f("ix_episodes_dataset_status"), table_name="episodes")
    with op.batch_alter_table("episodes") as batch:
        batch.drop_constraint(op.f("ck_episodes_onset_occupancy_fraction"), type_="check")
        batch.drop_column("cq_onset_3s_near_occupancy")
