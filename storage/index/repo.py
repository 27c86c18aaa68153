"""Repository functions over the index: annotators, labels with their audit trail, jobs.

Each function works inside the caller's transaction (``IndexDB.run`` retries a whole unit of work on
transient lock errors). Label writes are a single ``INSERT ... ON CONFLICT (episode, annotator) DO
UPDATE`` with ``revision = revision + 1``, so concurrent annotators can never create a second label
for the same pair nor lose an update: every write gets its own revision and its own audit row.
Labels are corrected, never deleted: there is no delete, and the audit keeps every revision.
Values are checked here for readable errors; the database CHECKs stay the backstop.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import Enum
from typing import Any, TypeVar

from sqlalchemy import select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from storage.index.models import (
    JOB_KIND_NAME,
    Annotator,
    AnnotatorRole,
    Episode,
    EpisodeStatus,
    Job,
    JobBackend,
    JobKind,
    JobStatus,
    Label,
    LabelAction,
    LabelEvent,
    Outcome,
)

E = TypeVar("E", bound=Enum)


class IndexRequestError(ValueError):
    """A request the index refuses for a domain reason (unknown episode, bad value, bad transition)."""


def utc_now() -> datetime:
    return datetime.now(UTC)


def coerce_enum(enum: type[E], value: E | str, what: str) -> E:
    try:
        return enum(value)
    except ValueError:
        allowed = ", ".join(member.value for member in enum)
        raise IndexRequestError(f"{what} must be one of {allowed}; got {value!r}") from None


def _dialect_insert(session: Session, table: Any) -> Any:
    name = session.get_bind().dialect.name
    if name == "sqlite":
        return sqlite.insert(table)
    if name == "postgresql":
        return postgresql.insert(table)
    raise IndexRequestError(f"label upserts support SQLite and PostgreSQL, not {name}")


# ---------------------------------------------------------------------------------------- annotators


def ensure_annotator(
    session: Session,
    name: str,
    role: AnnotatorRole | str = AnnotatorRole.ANNOTATOR,
    *,
    now: datetime | None = None,
) -> Annotator:
    """The annotator called ``name``, created if new (race-free: INSERT ... ON CONFLICT DO NOTHING)."""
    name = name.strip()
    if not name:
        raise IndexRequestError("annotator name must not be empty")
    role_value = coerce_enum(AnnotatorRole, role, "annotator role").value
    stmt = _dialect_insert(session, Annotator).values(name=name, role=role_value, created_at=now or utc_now())
    session.execute(stmt.on_conflict_do_nothing(index_elements=["name"]))
    return session.execute(select(Annotator).where(Annotator.name == name)).scalar_one()


# -------------------------------------------------------------------------------------------- labels


@dataclass(frozen=True, slots=True)
class LabelWrite:
    label_id: int
    revision: int  # 1 when the label was created by this write

    @property
    def created(self) -> bool:
        return self.revision == 1


def _labelable_episode(session: Session, episode_id: int) -> Episode:
    episode = session.get(Episode, episode_id)
    if episode is None:
        raise IndexRequestError(f"no episode with id {episode_id}")
    if episode.status != EpisodeStatus.ACTIVE.value:
        raise IndexRequestError(
            f"episode {episode_id} is {episode.status}; only active episodes can be labeled"
        )
    return episode


def set_label(
    session: Session,
    episode_id: int,
    annotator_id: int,
    label: Outcome | str,
    *,
    deformation: bool = False,
    note: str = "",
    now: datetime | None = None,
) -> LabelWrite:
    """Create or replace this annotator's label of the episode, and append the change to the audit."""
    value = coerce_enum(Outcome, label, "label").value
    _labelable_episode(session, episode_id)
    if session.get(Annotator, annotator_id) is None:
        raise IndexRequestError(f"no annotator with id {annotator_id}")
    at = now or utc_now()
    insert = _dialect_insert(session, Label).values(
        episode_id=episode_id, annotator_id=annotator_id, label=value, deformation=bool(deformation),
        note=note, revision=1, created_at=at, updated_at=at,
    )
    stmt = insert.on_conflict_do_update(
        index_elements=["episode_id", "annotator_id"],
        set_={
            "label": insert.excluded.label,
            "deformation": insert.excluded.deformation,
            "note": insert.excluded.note,
            "updated_at": insert.excluded.updated_at,
            "revision": Label.revision + 1,
        },
    ).returning(Label.id, Label.revision)
    label_id, revision = session.execute(stmt).one()
    _record_event(session, episode_id, annotator_id, revision, value, bool(deformation), note, at)
    # The Core upsert bypassed the identity map; make a cached Label re-read its row.
    session.get(Label, label_id, populate_existing=True)
    return LabelWrite(label_id, revision)


def _record_event(
    session: Session, episode_id: int, annotator_id: int, revision: int, label: str, deformation: bool,
    note: str, at: datetime,
) -> None:
    action = LabelAction.CREATE if revision == 1 else LabelAction.UPDATE
    session.add(LabelEvent(
        episode_id=episode_id, annotator_id=annotator_id, revision=revision, action=action.value,
        label=label, deformation=deformation, note=note, changed_at=at,
    ))
    session.flush()


def labels_of_episode(session: Session, episode_id: int) -> list[Label]:
    return list(session.execute(
        select(Label).where(Label.episode_id == episode_id).order_by(Label.annotator_id)
    ).scalars())


def label_history(session: Session, episode_id: int) -> list[LabelEvent]:
    return list(session.execute(
        select(LabelEvent).where(LabelEvent.episode_id == episode_id)
        .order_by(LabelEvent.annotator_id, LabelEvent.revision)
    ).scalars())


# ---------------------------------------------------------------------------------------------- jobs

_TRANSITIONS = {
    JobStatus.QUEUED: {JobStatus.RUNNING, JobStatus.CANCELLED, JobStatus.FAILED},  # failed: would not start
    JobStatus.RUNNING: {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED, JobStatus.INTERRUPTED},
    # A resume re-queues the job (the next attempt continues from its last checkpoint).
    JobStatus.INTERRUPTED: {JobStatus.QUEUED, JobStatus.CANCELLED},
    JobStatus.FAILED: {JobStatus.QUEUED},
    JobStatus.CANCELLED: {JobStatus.QUEUED},
}


def create_job(
    session: Session, kind: JobKind | str, params: Mapping[str, Any], *, now: datetime | None = None,
    backend: JobBackend | str = JobBackend.LOCAL, launched_by: str = "",
) -> Job:
    name = kind.value if isinstance(kind, JobKind) else str(kind)
    if not re.match(JOB_KIND_NAME, name):
        raise IndexRequestError(f"invalid job kind {name!r}: 1-16 of a-z, 0-9, '-', starting with a letter "
                                f"(known: {', '.join(k.value for k in JobKind)})")
    job = Job(kind=name, status=JobStatus.QUEUED.value,
              params=dict(params), created_at=now or utc_now(),
              backend=coerce_enum(JobBackend, backend, "job backend").value, launched_by=launched_by,
              attempt=1)
    session.add(job)
    session.flush()
    return job


def transition_job(
    session: Session,
    job_id: int,
    status: JobStatus | str,
    *,
    result: Mapping[str, Any] | None = None,
    error: str | None = None,
    now: datetime | None = None,
) -> Job:
    """Move a job along queued -> running -> succeeded/failed/cancelled/interrupted; an interrupted,
    failed or cancelled job may be re-queued (a resume: attempt + 1). No other moves."""
    target = coerce_enum(JobStatus, status, "job status")
    job = session.get(Job, job_id, with_for_update=True)
    if job is None:
        raise IndexRequestError(f"no job with id {job_id}")
    current = JobStatus(job.status)
    if target not in _TRANSITIONS.get(current, set()):
        raise IndexRequestError(f"job {job_id} cannot go from {current.value} to {target.value}")
    if target is JobStatus.FAILED and not error:
        raise IndexRequestError("a failed job needs an error message")
    at = now or utc_now()
    job.status = target.value
    if target is JobStatus.RUNNING:
        job.started_at = at
    elif target is JobStatus.QUEUED:
        job.attempt += 1
        job.started_at = job.finished_at = job.result = job.error = None
    else:
        job.finished_at = at
        job.result = dict(result) if result is not None else None
        job.error = error
    session.flush()
    return job
