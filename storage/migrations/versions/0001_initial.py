"""Initial episode index: datasets, episodes with tactile summary, annotators, labels, label events, jobs.

Revision ID: 0001
Revises:
Create Date: 2026-05-20

Enumerations are spelled out here (not imported from the models) so this revision stays what it was
when later revisions change the models.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

MODES = "'manual', 'reflex', 'policy', 'policy_arbiter'"
OUTCOMES = "'stable', 'loose', 'drop'"
EPISODE_STATUSES = "'active', 'deleted', 'missing'"
ROLES = "'annotator', 'reviewer', 'admin'"
LABEL_ACTIONS = "'create', 'update'"
JOB_KINDS = "'train', 'deploy', 'collect'"
JOB_STATUSES = "'queued', 'running', 'succeeded', 'failed', 'cancelled'"


def _ts(name: str, nullable: bool = False) -> sa.Column:
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def upgrade() -> None:
    op.create_table(
        "datasets",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(255), nullable=False),
        sa.Column("root_path", sa.String(4096), nullable=False),
        sa.Column("fps", sa.Float(), nullable=False),
        sa.Column("features", sa.JSON(), nullable=False),
        sa.Column("codebase_version", sa.String(32), nullable=False),
        _ts("created_at"),
        _ts("updated_at"),
        sa.CheckConstraint("fps > 0", name=op.f("ck_datasets_fps_positive")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_datasets")),
        sa.UniqueConstraint("root_path", name=op.f("uq_datasets_root_path")),
    )
    op.create_table(
        "annotators",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(255), nullable=False),
        sa.Column("role", sa.String(16), nullable=False),
        _ts("created_at"),
        sa.CheckConstraint(f"role IN ({ROLES})", name=op.f("ck_annotators_role_valid")),
        sa.CheckConstraint("name <> ''", name=op.f("ck_annotators_name_nonempty")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_annotators")),
        sa.UniqueConstraint("name", name=op.f("uq_annotators_name")),
    )
    op.create_table(
        "episodes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("dataset_id", sa.Integer(), nullable=False),
        sa.Column("episode_index", sa.Integer(), nullable=False),
        sa.Column("mode", sa.String(32), nullable=False),
        sa.Column("operator", sa.String(255), nullable=False),
        sa.Column("object", sa.String(255), nullable=False),
        sa.Column("condition", sa.String(255), nullable=False),
        sa.Column("seed", sa.Integer(), nullable=True),
        sa.Column("task", sa.Text(), nullable=False),
        sa.Column("length_frames", sa.Integer(), nullable=False),
        sa.Column("duration_s", sa.Float(), nullable=False),
        sa.Column("cq_frames", sa.Integer(), nullable=False),
        sa.Column("teacher_near_frames", sa.Integer(), nullable=False),
        sa.Column("cq_near_frames", sa.Integer(), nullable=False),
        sa.Column("longest_teacher_near_run", sa.Integer(), nullable=False),
        sa.Column("has_teacher_near_run_10", sa.Boolean(), nullable=False),
        sa.Column("suggested_outcome", sa.String(16), nullable=True),
        sa.Column("suggested_deformation", sa.Boolean(), nullable=True),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("dropped_frames", sa.Integer(), nullable=False),
        sa.Column("extra", sa.JSON(), nullable=False),
        _ts("created_at"),
        _ts("updated_at"),
        sa.CheckConstraint("episode_index >= 0", name=op.f("ck_episodes_episode_index_nonnegative")),
        sa.CheckConstraint(f"mode IN ({MODES})", name=op.f("ck_episodes_mode_valid")),
        sa.CheckConstraint(f"status IN ({EPISODE_STATUSES})", name=op.f("ck_episodes_status_valid")),
        sa.CheckConstraint(
            f"suggested_outcome IS NULL OR suggested_outcome IN ({OUTCOMES})",
            name=op.f("ck_episodes_suggested_outcome_valid"),
        ),
        sa.CheckConstraint(
            "length_frames >= 0 AND duration_s >= 0", name=op.f("ck_episodes_length_nonnegative")
        ),
        sa.CheckConstraint("dropped_frames >= 0", name=op.f("ck_episodes_dropped_frames_nonnegative")),
        sa.CheckConstraint(
            "cq_frames >= 0 AND cq_frames <= length_frames AND teacher_near_frames >= 0"
            " AND teacher_near_frames <= length_frames AND cq_near_frames >= 0"
            " AND cq_near_frames <= cq_frames AND cq_near_frames <= teacher_near_frames"
            " AND longest_teacher_near_run >= 0 AND longest_teacher_near_run <= cq_near_frames",
            name=op.f("ck_episodes_tactile_counts_consistent"),
        ),
        sa.ForeignKeyConstraint(
            ["dataset_id"], ["datasets.id"], name=op.f("fk_episodes_dataset_id_datasets"), ondelete="RESTRICT"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_episodes")),
        sa.UniqueConstraint("dataset_id", "episode_index", name=op.f("uq_episodes_dataset_id_episode_index")),
    )
    op.create_table(
        "labels",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("annotator_id", sa.Integer(), nullable=False),
        sa.Column("label", sa.String(16), nullable=False),
        sa.Column("deformation", sa.Boolean(), nullable=False),
        sa.Column("note", sa.Text(), nullable=False),
        sa.Column("revision", sa.Integer(), nullable=False),
        _ts("created_at"),
        _ts("updated_at"),
        sa.CheckConstraint(f"label IN ({OUTCOMES})", name=op.f("ck_labels_label_valid")),
        sa.CheckConstraint("revision >= 1", name=op.f("ck_labels_revision_positive")),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_labels_episode_id_episodes"), ondelete="RESTRICT"
        ),
        sa.ForeignKeyConstraint(
            ["annotator_id"], ["annotators.id"], name=op.f("fk_labels_annotator_id_annotators"),
            ondelete="RESTRICT",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_labels")),
        sa.UniqueConstraint("episode_id", "annotator_id", name=op.f("uq_labels_episode_id_annotator_id")),
    )
    op.create_index(op.f("ix_labels_annotator_id"), "labels", ["annotator_id"])
    op.create_table(
        "label_events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("annotator_id", sa.Integer(), nullable=False),
        sa.Column("revision", sa.Integer(), nullable=False),
        sa.Column("action", sa.String(16), nullable=False),
        sa.Column("label", sa.String(16), nullable=False),
        sa.Column("deformation", sa.Boolean(), nullable=False),
        sa.Column("note", sa.Text(), nullable=False),
        _ts("changed_at"),
        sa.CheckConstraint(f"action IN ({LABEL_ACTIONS})", name=op.f("ck_label_events_action_valid")),
        sa.CheckConstraint(f"label IN ({OUTCOMES})", name=op.f("ck_label_events_label_valid")),
        sa.CheckConstraint(
            "(revision = 1) = (action = 'create')", name=op.f("ck_label_events_create_is_first")
        ),
        sa.CheckConstraint("revision >= 1", name=op.f("ck_label_events_revision_positive")),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_label_events_episode_id_episodes"),
            ondelete="RESTRICT",
        ),
        sa.ForeignKeyConstraint(
            ["annotator_id"], ["annotators.id"], name=op.f("fk_label_events_annotator_id_annotators"),
            ondelete="RESTRICT",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_label_events")),
        sa.UniqueConstraint(
            "episode_id", "annotator_id", "revision",
            name=op.f("uq_label_events_episode_id_annotator_id_revision"),
        ),
    )
    op.create_index(op.f("ix_label_events_annotator_id"), "label_events", ["annotator_id"])
    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        _ts("created_at"),
        _ts("started_at", nullable=True),
        _ts("finished_at", nullable=True),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.CheckConstraint(f"kind IN ({JOB_KINDS})", name=op.f("ck_jobs_kind_valid")),
        sa.CheckConstraint(f"status IN ({JOB_STATUSES})", name=op.f("ck_jobs_status_valid")),
        sa.CheckConstraint("status <> 'failed' OR error IS NOT NULL", name=op.f("ck_jobs_failed_has_error")),
        sa.CheckConstraint(
            "finished_at IS NULL OR status IN ('succeeded', 'failed', 'cancelled')",
            name=op.f("ck_jobs_finished_is_terminal"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_jobs")),
    )
    op.create_index(op.f("ix_jobs_status"), "jobs", ["status"])


def downgrade() -> None:
    for table in ("jobs", "label_events", "labels", "episodes", "annotators", "datasets"):
        op.drop_table(table)
