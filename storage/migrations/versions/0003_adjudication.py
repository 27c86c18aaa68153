"""Outcomes: adjudications (admin's final label and reason), consensus locks, curated selections.

Revision ID: 0003
Revises: 0002
Create Date: 2026-05-21

Only new tables, so existing rows are untouched. Enumerations are spelled out here (not imported
from the models) so this revision stays what it was when later revisions change the models.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OUTCOMES = "'stable', 'loose', 'drop'"
SELECTION_KINDS = "'visual', 'contact'"


def _ts(name: str, nullable: bool = False) -> sa.Column:
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def upgrade() -> None:
    op.create_table(
        "adjudications",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("admin_id", sa.Integer(), nullable=False),
        sa.Column("label", sa.String(16), nullable=False),
        sa.Column("deformation", sa.Boolean(), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        _ts("decided_at"),
        sa.CheckConstraint(f"label IN ({OUTCOMES})", name=op.f("ck_adjudications_label_valid")),
        sa.CheckConstraint("trim(reason) <> ''", name=op.f("ck_adjudications_reason_nonempty")),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_adjudications_episode_id_episodes"),
            ondelete="RESTRICT",
        ),
        sa.ForeignKeyConstraint(
            ["admin_id"], ["annotators.id"], name=op.f("fk_adjudications_admin_id_annotators"),
            ondelete="RESTRICT",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_adjudications")),
    )
    op.create_index(op.f("ix_adjudications_episode_id"), "adjudications", ["episode_id"])
    op.create_table(
        "consensus_locks",
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("locked_by", sa.Integer(), nullable=False),
        _ts("locked_at"),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_consensus_locks_episode_id_episodes"),
            ondelete="RESTRICT",
        ),
        sa.ForeignKeyConstraint(
            ["locked_by"], ["annotators.id"], name=op.f("fk_consensus_locks_locked_by_annotators"),
            ondelete="RESTRICT",
        ),
        sa.PrimaryKeyConstraint("episode_id", name=op.f("pk_consensus_locks")),
    )
    op.create_table(
        "curated_selections",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("rule", sa.JSON(), nullable=False),
        sa.Column("source_episode_ids", sa.JSON(), nullable=False),
        sa.Column("selected_episode_ids", sa.JSON(), nullable=False),
        sa.Column("output_root", sa.String(4096), nullable=True),
        _ts("created_at"),
        sa.CheckConstraint(f"kind IN ({SELECTION_KINDS})", name=op.f("ck_curated_selections_kind_valid")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_curated_selections")),
    )


def downgrade() -> None:
    op.drop_table("curated_selections")
    op.drop_table("consensus_locks")
    op.drop_index(op.f("ix_adjudications_episode_id"), table_name="adjudications")
    op.drop_table("adjudications")
