"""ORM models of the episode index (SQLAlchemy 2.x typed declarative).

The schema is owned by the Alembic revisions in ``storage/migrations/versions``; these models must
match the head revision (a test compares them). Integrity lives in the database, not only here:
foreign keys with ON DELETE RESTRICT (an episode with labels, a dataset with episodes, an annotator
with labels can never be deleted, so labels are never dropped by a cascade), CHECK constraints on
every enumerated column, UNIQUE(episode, annotator) on labels and NOT NULL wherever a value is
always known. Enumerations are stored as plain strings with CHECKs so SQLite and PostgreSQL share
one schema.
"""

from __future__ import annotations

from datetime import UTC, datetime
from enum import Enum, StrEnum
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    false,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

# Deterministic constraint names: Alembic batch migrations on SQLite need names to find constraints.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class CollectionMode(StrEnum):
    MANUAL = "manual"
    REFLEX = "reflex"
    POLICY = "policy"
    POLICY_ARBITER = "policy_arbiter"


class Outcome(StrEnum):
    """Whole-episode outcome (paper: stable / loose / drop)."""

    STABLE = "stable"
    LOOSE = "loose"
    DROP = "drop"


class EpisodeStatus(StrEnum):
    ACTIVE = "active"
    DELETED = "deleted"  # in the dataset's trash, or a delete still pending (restorable; storage.trash)
    MISSING = "missing"  # no longer on disk at the last reindex; its labels are kept


class AnnotatorRole(StrEnum):
    ANNOTATOR = "annotator"
    REVIEWER = "reviewer"
    ADMIN = "admin"


class LabelAction(StrEnum):
    CREATE = "create"
    UPDATE = "update"


class JobKind(StrEnum):
    """Kinds known today. The jobs service's registry (``server/jobs``) is the real list: the index
    accepts any lower-case kind name of 1-16 characters, so a new kind needs no migration."""

    TRAIN = "train"
    LEROBOT_TRAIN = "lerobot-train"
    EXPORT = "export"
    EVALUATE = "evaluate"
    EXPERIMENT = "experiment"
    DEPLOY = "deploy"
    COLLECT = "collect"


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"
    INTERRUPTED = "interrupted"  # was running when the server died; may be resumed


class JobBackend(StrEnum):
    LOCAL = "local"
    RAY = "ray"


JOB_KIND_NAME_CHECK = ("length(kind) BETWEEN 1 AND 16 AND lower(kind) = kind AND kind NOT LIKE '% %'"
                       " AND substr(kind, 1, 1) BETWEEN 'a' AND 'z'")
JOB_KIND_NAME = r"^[a-z][a-z0-9-]{0,15}$"


def in_check(column: str, enum: type[Enum]) -> str:
    values = ", ".join(f"'{member.value}'" for member in enum)
    return f"{column} IN ({values})"


class UTCDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC timestamps on every backend (SQLite has no timezone type)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to the index; pass timezone-aware (UTC) times")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {datetime: UTCDateTime(), dict[str, Any]: JSON()}


class Dataset(Base):
    __tablename__ = "datasets"
    __table_args__ = (CheckConstraint("fps > 0", name="fps_positive"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(255))
    root_path: Mapped[str] = mapped_column(String(4096), unique=True)
    fps: Mapped[float] = mapped_column(Float)
    features: Mapped[dict[str, Any]]
    codebase_version: Mapped[str] = mapped_column(String(32))
    compaction_id: Mapped[str | None] = mapped_column(String(64))
    """The last purge of the dataset (``storage.compact``) the index has applied (issue #16)."""
    created_at: Mapped[datetime]
    updated_at: Mapped[datetime]

    episodes: Mapped[list[Episode]] = relationship(back_populates="dataset", passive_deletes="all")


class Episode(Base):
    __tablename__ = "episodes"
    __table_args__ = (
        UniqueConstraint("dataset_id", "episode_index"),
        CheckConstraint("episode_index >= 0", name="episode_index_nonnegative"),
        CheckConstraint(in_check("mode", CollectionMode), name="mode_valid"),
        CheckConstraint(in_check("status", EpisodeStatus), name="status_valid"),
        CheckConstraint(
            f"suggested_outcome IS NULL OR {in_check('suggested_outcome', Outcome)}",
            name="suggested_outcome_valid",
        ),
        CheckConstraint("length_frames >= 0 AND duration_s >= 0", name="length_nonnegative"),
        CheckConstraint("dropped_frames >= 0", name="dropped_frames_nonnegative"),
        CheckConstraint(
            "cq_frames >= 0 AND cq_frames <= length_frames AND teacher_near_frames >= 0"
            " AND teacher_near_frames <= length_frames AND cq_near_frames >= 0"
            " AND cq_near_frames <= cq_frames AND cq_near_frames <= teacher_near_frames"
            " AND longest_teacher_near_run >= 0 AND longest_teacher_near_run <= cq_near_frames",
            name="tactile_counts_consistent",
        ),
        CheckConstraint(
            "cq_onset_3s_near_occupancy IS NULL"
            " OR (cq_onset_3s_near_occupancy >= 0 AND cq_onset_3s_near_occupancy <= 1)",
            name="onset_occupancy_fraction",
        ),
        Index("ix_episodes_dataset_status", "dataset_id", "status"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id", ondelete="RESTRICT"))
    episode_index: Mapped[int] = mapped_column(Integer)
    mode: Mapped[str] = mapped_column(String(32))
    operator: Mapped[str] = mapped_column(String(255), default="")
    object: Mapped[str] = mapped_column(String(255), default="")
    condition: Mapped[str] = mapped_column(String(255), default="")
    seed: Mapped[int | None]
    task: Mapped[str] = mapped_column(Text)
    length_frames: Mapped[int]
    duration_s: Mapped[float] = mapped_column(Float)
    cq_frames: Mapped[int]
    teacher_near_frames: Mapped[int]
    cq_near_frames: Mapped[int]
    longest_teacher_near_run: Mapped[int]
    has_teacher_near_run_10: Mapped[bool] = mapped_column(Boolean)
    cq_onset_3s_near_occupancy: Mapped[float | None] = mapped_column(Float)
    suggested_outcome: Mapped[str | None] = mapped_column(String(16))
    suggested_deformation: Mapped[bool | None] = mapped_column(Boolean)
    status: Mapped[str] = mapped_column(String(16), default=EpisodeStatus.ACTIVE.value)
    dropped_frames: Mapped[int] = mapped_column(default=0)
    interrupted: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    """Recovered from a crash or kill (a partial episode): out of screening and training by default."""
    extra: Mapped[dict[str, Any]]  # remaining per-episode metadata (software version, station config)
    created_at: Mapped[datetime]
    updated_at: Mapped[datetime]

    dataset: Mapped[Dataset] = relationship(back_populates="episodes")
    labels: Mapped[list[Label]] = relationship(back_populates="episode", passive_deletes="all")


class Annotator(Base):
    __tablename__ = "annotators"
    __table_args__ = (
        CheckConstraint(in_check("role", AnnotatorRole), name="role_valid"),
        CheckConstraint("name <> ''", name="name_nonempty"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(255), unique=True)
    role: Mapped[str] = mapped_column(String(16), default=AnnotatorRole.ANNOTATOR.value)
    created_at: Mapped[datetime]


class Label(Base):
    """The current label of one episode by one annotator; every change is also kept in LabelEvent."""

    __tablename__ = "labels"
    __table_args__ = (
        UniqueConstraint("episode_id", "annotator_id"),
        CheckConstraint(in_check("label", Outcome), name="label_valid"),
        CheckConstraint("revision >= 1", name="revision_positive"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="RESTRICT"))
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="RESTRICT"), index=True)
    label: Mapped[str] = mapped_column(String(16))
    deformation: Mapped[bool] = mapped_column(Boolean, default=False)
    note: Mapped[str] = mapped_column(Text, default="")
    revision: Mapped[int] = mapped_column(default=1)  # 1 on creation, +1 per change
    created_at: Mapped[datetime]
    updated_at: Mapped[datetime]

    episode: Mapped[Episode] = relationship(back_populates="labels")
    annotator: Mapped[Annotator] = relationship()


class LabelEvent(Base):
    """Audit trail: the state of a label after each change (append-only, one row per revision).

    Written in the same transaction as the label change, so the two cannot disagree.
    """

    __tablename__ = "label_events"
    __table_args__ = (
        UniqueConstraint("episode_id", "annotator_id", "revision"),
        CheckConstraint(in_check("action", LabelAction), name="action_valid"),
        CheckConstraint(in_check("label", Outcome), name="label_valid"),
        CheckConstraint("(revision = 1) = (action = 'create')", name="create_is_first"),
        CheckConstraint("revision >= 1", name="revision_positive"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="RESTRICT"))
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="RESTRICT"), index=True)
    revision: Mapped[int]
    action: Mapped[str] = mapped_column(String(16))
    label: Mapped[str] = mapped_column(String(16))
    deformation: Mapped[bool] = mapped_column(Boolean)
    note: Mapped[str] = mapped_column(Text)
    changed_at: Mapped[datetime]


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (
        CheckConstraint(JOB_KIND_NAME_CHECK, name="kind_valid"),
        CheckConstraint(in_check("status", JobStatus), name="status_valid"),
        CheckConstraint("status <> 'failed' OR error IS NOT NULL", name="failed_has_error"),
        CheckConstraint(
            "finished_at IS NULL OR status IN ('succeeded', 'failed', 'cancelled', 'interrupted')",
            name="finished_is_terminal",
        ),
        CheckConstraint(in_check("backend", JobBackend), name="backend_valid"),
        CheckConstraint("attempt >= 1", name="attempt_positive"),
        Index("ix_jobs_status", "status"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.QUEUED.value)
    params: Mapped[dict[str, Any]]
    created_at: Mapped[datetime]
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True))
    error: Mapped[str | None] = mapped_column(Text)
    backend: Mapped[str] = mapped_column(String(16), default=JobBackend.LOCAL.value, server_default="local")
    launched_by: Mapped[str] = mapped_column(String(255), default="", server_default="")
    run_dir: Mapped[str | None] = mapped_column(String(4096))  # the job's own directory (log, progress)
    progress: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True))  # latest record
    artifacts: Mapped[list[Any] | None] = mapped_column(JSON(none_as_null=True))
    external_id: Mapped[str | None] = mapped_column(String(255))  # local "pid:start" or Ray submission id
    attempt: Mapped[int] = mapped_column(default=1, server_default="1")  # +1 per resume
