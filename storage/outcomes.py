"""Consensus operations on the episode index: load labels as plain data, adjudicate, lock, record selections.

The consensus rule itself is pure (``storage.consensus``); this module loads plain data from the index
and writes the admin's decisions (tables in ``storage.index.adjudication``, revision 0003). Functions
work inside the caller's transaction (``IndexDB.run`` retries a whole unit of work on lock errors).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Collection, Mapping, Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from storage.consensus import (
    DEFAULT_RULE,
    Consensus,
    ConsensusRule,
    ConsensusStatus,
    Decision,
    EpisodeLabels,
    Vote,
    consensus_of,
)
from storage.index.adjudication import Adjudication, ConsensusLock, CuratedSelection, SelectionKind
from storage.index.models import Annotator, AnnotatorRole, Dataset, Episode, EpisodeStatus, Label, Outcome
from storage.index.repo import IndexRequestError, coerce_enum, utc_now


class ConsensusLockedError(IndexRequestError):
    """The episode's outcome is locked; its labels can no longer change."""


# ---------------------------------------------------------------------------------------- loading


def _latest_decisions(session: Session, episode_ids: Collection[int] | None) -> dict[int, Decision]:
    stmt = (select(Adjudication, Annotator.name).join(Annotator, Annotator.id == Adjudication.admin_id)
            .order_by(Adjudication.decided_at, Adjudication.id))
    if episode_ids is not None:
        stmt = stmt.where(Adjudication.episode_id.in_(list(episode_ids)))
    latest: dict[int, Decision] = {}
    for row, admin in session.execute(stmt):
        latest[row.episode_id] = Decision(admin, Outcome(row.label), row.deformation, row.reason,
                                          row.decided_at)
    return latest


def _locked(session: Session, episode_ids: Collection[int] | None) -> set[int]:
    stmt = select(ConsensusLock.episode_id)
    if episode_ids is not None:
        stmt = stmt.where(ConsensusLock.episode_id.in_(list(episode_ids)))
    return set(session.execute(stmt).scalars())


def load_episode_labels(
    session: Session,
    *,
    dataset_id: int | None = None,
    episode_ids: Collection[int] | None = None,
    statuses: Collection[EpisodeStatus | str] = (EpisodeStatus.ACTIVE,),
) -> list[EpisodeLabels]:
    """Plain-data labels of the selected episodes (by dataset id, then episode index)."""
    stmt = (select(Episode.id, Episode.dataset_id, Dataset.name, Episode.episode_index)
            .join(Dataset, Dataset.id == Episode.dataset_id)
            .where(Episode.status.in_([coerce_enum(EpisodeStatus, s, "episode status").value
                                       for s in statuses]))
            .order_by(Episode.dataset_id, Episode.episode_index))
    if dataset_id is not None:
        stmt = stmt.where(Episode.dataset_id == dataset_id)
    if episode_ids is not None:
        stmt = stmt.where(Episode.id.in_(list(episode_ids)))
    episodes = session.execute(stmt).all()
    ids = [row.id for row in episodes]
    # A whole-table read is cheaper than a giant IN list when every episode is wanted.
    scope = None if dataset_id is None and episode_ids is None else ids

    votes: dict[int, list[Vote]] = defaultdict(list)
    label_stmt = (select(Label.episode_id, Annotator.name, Label.label, Label.deformation)
                  .join(Annotator, Annotator.id == Label.annotator_id).order_by(Annotator.name))
    if scope is not None:
        label_stmt = label_stmt.where(Label.episode_id.in_(scope))
    for episode_id, annotator, label, deformation in session.execute(label_stmt):
        votes[episode_id].append(Vote(annotator, Outcome(label), deformation))
    decisions = _latest_decisions(session, scope)
    locked = _locked(session, scope)
    return [
        EpisodeLabels(row.id, row.dataset_id, row.name, row.episode_index, tuple(votes.get(row.id, ())),
                      decisions.get(row.id), row.id in locked)
        for row in episodes
    ]


def episode_consensus(
    session: Session,
    *,
    dataset_id: int | None = None,
    episode_ids: Collection[int] | None = None,
    rule: ConsensusRule = DEFAULT_RULE,
) -> dict[int, Consensus]:
    """Consensus of each selected active episode, keyed by episode id."""
    return {e.episode_id: e.consensus(rule)
            for e in load_episode_labels(session, dataset_id=dataset_id, episode_ids=episode_ids)}


def is_locked(session: Session, episode_id: int) -> bool:
    return session.get(ConsensusLock, episode_id) is not None


def adjudications_of(session: Session, episode_id: int) -> list[Adjudication]:
    """Every decision on the episode, oldest first (the last one counts)."""
    return list(session.execute(
        select(Adjudication).where(Adjudication.episode_id == episode_id)
        .order_by(Adjudication.decided_at, Adjudication.id)).scalars())


# ---------------------------------------------------------------------------------------- writing


def _admin(session: Session, admin_id: int) -> Annotator:
    admin = session.get(Annotator, admin_id)
    if admin is None:
        raise IndexRequestError(f"no annotator with id {admin_id}")
    if admin.role != AnnotatorRole.ADMIN.value:
        raise IndexRequestError(f"{admin.name} is {admin.role}; only an admin can adjudicate or lock")
    return admin


def _insert_ignore(session: Session, table: Any, values: Mapping[str, Any], key: str) -> None:
    """INSERT ... ON CONFLICT DO NOTHING, so two admins locking at once cannot fail on the key."""
    name = session.get_bind().dialect.name
    if name == "sqlite":
        stmt: Any = sqlite.insert(table)
    elif name == "postgresql":
        stmt = postgresql.insert(table)
    else:
        raise IndexRequestError(f"consensus locks support SQLite and PostgreSQL, not {name}")
    session.execute(stmt.values(**values).on_conflict_do_nothing(index_elements=[key]))


def _one(session: Session, episode_id: int) -> EpisodeLabels:
    if session.get(Episode, episode_id) is None:
        raise IndexRequestError(f"no episode with id {episode_id}")
    (episode,) = load_episode_labels(session, episode_ids=[episode_id], statuses=tuple(EpisodeStatus))
    return episode


def adjudicate(
    session: Session,
    episode_id: int,
    admin_id: int,
    label: Outcome | str,
    *,
    reason: str,
    deformation: bool = False,
    rule: ConsensusRule = DEFAULT_RULE,
    now: datetime | None = None,
) -> Adjudication:
    """Record an admin's final outcome for an episode without a majority, and lock the episode.

    Allowed when the votes are complete but tied (needs adjudication) or when the episode was
    already adjudicated (a correction, kept beside the earlier decision). Refused for pending
    episodes (more labels may still settle it) and for episodes the votes already decided.
    """
    value = coerce_enum(Outcome, label, "label").value
    if not reason.strip():
        raise IndexRequestError("an adjudication needs a reason")
    _admin(session, admin_id)
    episode = _one(session, episode_id)
    status = episode.consensus(rule).status
    if status is ConsensusStatus.PENDING:
        raise IndexRequestError(
            f"episode {episode_id} has {len(episode.votes)} of {rule.required_labels} labels; "
            "it cannot be adjudicated before it is fully labeled")
    if status is ConsensusStatus.CONSENSUS:
        majority = consensus_of(episode.votes, rule).label
        raise IndexRequestError(
            f"episode {episode_id} already has a consensus ({majority}); only ties are adjudicated")
    at = now or utc_now()
    row = Adjudication(episode_id=episode_id, admin_id=admin_id, label=value, deformation=bool(deformation),
                       reason=reason.strip(), decided_at=at)
    session.add(row)
    _insert_ignore(session, ConsensusLock, {"episode_id": episode_id, "locked_by": admin_id, "locked_at": at},
                   "episode_id")
    session.flush()
    return row


def lock_consensus(
    session: Session,
    episode_id: int,
    admin_id: int,
    *,
    rule: ConsensusRule = DEFAULT_RULE,
    now: datetime | None = None,
) -> Consensus:
    """Make a resolved episode's outcome final (labels can no longer change); returns the outcome."""
    _admin(session, admin_id)
    consensus = _one(session, episode_id).consensus(rule)
    if not consensus.resolved:
        raise IndexRequestError(
            f"episode {episode_id} is {consensus.status.value}; only a consensus or adjudicated outcome "
            "can be locked")
    _insert_ignore(session, ConsensusLock,
                   {"episode_id": episode_id, "locked_by": admin_id, "locked_at": now or utc_now()},
                   "episode_id")
    session.flush()
    return consensus


def unlock_consensus(session: Session, episode_id: int, admin_id: int) -> bool:
    """Reopen an episode's labels for changes; False when it was not locked."""
    _admin(session, admin_id)
    return bool(session.execute(
        delete(ConsensusLock).where(ConsensusLock.episode_id == episode_id)).rowcount)


def ensure_unlocked(session: Session, episode_id: int) -> None:
    """Raise ``ConsensusLockedError`` when the episode is locked (call before ``set_label``)."""
    if is_locked(session, episode_id):
        raise ConsensusLockedError(f"episode {episode_id}'s outcome is locked; its labels cannot change")


def record_selection(
    session: Session,
    kind: SelectionKind | str,
    rule: Mapping[str, Any],
    source_episode_ids: Sequence[int],
    selected_episode_ids: Sequence[int],
    *,
    output_root: str | None = None,
    now: datetime | None = None,
) -> CuratedSelection:
    """Keep a screened selection (and where it was exported) in the index."""
    missing = set(selected_episode_ids) - set(source_episode_ids)
    if missing:
        raise IndexRequestError(f"selected episodes {sorted(missing)} are not in the source pool")
    known = set(session.execute(select(Episode.id).where(Episode.id.in_(list(source_episode_ids)))).scalars())
    unknown = set(source_episode_ids) - known
    if unknown:
        raise IndexRequestError(f"no episodes with ids {sorted(unknown)}")
    row = CuratedSelection(
        kind=coerce_enum(SelectionKind, kind, "selection kind").value, rule=dict(rule),
        source_episode_ids=[int(i) for i in source_episode_ids],
        selected_episode_ids=[int(i) for i in selected_episode_ids],
        output_root=output_root, created_at=now or utc_now())
    session.add(row)
    session.flush()
    return row
