"""Label administration over the index: consensus, adjudication, locks, agreement, screening, exports.

Admins are not blind: they see every label, the collection mode and the simulation's suggestion.
Consensus follows ``storage.consensus`` with the service's ``required_labels`` (pending, consensus,
needs_adjudication, adjudicated); an adjudication records the admin's final label with a reason and
locks the episode; a resolved episode can be locked (labels frozen) and unlocked. Screening runs
``storage.screening`` on a pool of one dataset and exports the selection as a new LeRobot v3.0
dataset under ``<data dir>/datasets/<output_name>`` (``storage.curate``), recording the rule and the
source episodes in its ``meta/curated_selection.json`` and in the index (``curated_selections``).
Refusals are ``LabelRefused``: unknown dataset/episode 404, a request the labels do not allow yet
(pending, too few stable episodes, destination exists) 409 — each with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from storage.labeling.service import IndexUser, LabelingService, LabelRefused

ScreeningKind = Literal["visual", "contact"]
ExportFormat = Literal["csv", "json"]


@dataclass(frozen=True, slots=True)
class ScreeningRequest:
    """One screening run over a pool of one dataset (``method``, ``seed``, ``require_resolved``:
    visual screening only); ``output_name`` defaults to ``<dataset>-<kind>-n<n>-<UTC time>``."""

    kind: ScreeningKind
    dataset_id: int
    n: int = 30
    episode_indices: list[int] | None = None
    mode: str | None = None
    export: bool = True
    include_interrupted: bool = False
    output_name: str | None = None
    method: Literal["seeded", "first"] = "seeded"
    seed: int = 0
    require_resolved: bool = True


def _iso(at: Any) -> str | None:
    return None if at is None else at.isoformat().replace("+00:00", "Z")


def _episode_row(ep: Any, dataset: str) -> dict[str, Any]:
    return {
        "id": ep.id, "dataset_id": ep.dataset_id, "dataset": dataset, "episode_index": ep.episode_index,
        "status": ep.status, "mode": ep.mode, "task": ep.task, "operator": ep.operator,
        "object": ep.object, "condition": ep.condition, "seed": ep.seed,
        "length_frames": ep.length_frames, "duration_s": ep.duration_s,
        "suggested_outcome": ep.suggested_outcome, "suggested_deformation": ep.suggested_deformation,
        "interrupted": ep.interrupted, "cq_frames": ep.cq_frames, "cq_near_frames": ep.cq_near_frames,
        "cq_near_occupancy": ep.cq_near_frames / ep.cq_frames if ep.cq_frames else None,
    }


def _labels_json(labels: Any, locked: bool, consensus: Any, decision: Any) -> dict[str, Any]:
    return {
        "labels": [{"annotator": v.annotator, "label": v.label.value, "deformation": v.deformation}
                   for v in labels],
        "locked": locked,
        "consensus": consensus.to_json(),
        "decision": None if decision is None else {
            "admin": decision.admin, "label": decision.label.value, "deformation": decision.deformation,
            "reason": decision.reason, "decided_at": _iso(decision.decided_at)},
    }


def datasets(service: LabelingService) -> dict[str, Any]:
    """Every indexed dataset with its episode count and ``kind``: ``dataset``, or a dataset's
    ``trash`` or ``purge_archive`` row (their episodes are not in the dataset on disk)."""
    from sqlalchemy import func, select

    from storage.index.compaction import dataset_row_kind
    from storage.index.models import Dataset, Episode

    with service.index.session() as session:
        rows = session.execute(
            select(Dataset, func.count(Episode.id)).outerjoin(Episode, Episode.dataset_id == Dataset.id)
            .group_by(Dataset.id).order_by(Dataset.id)).all()
        return {"datasets": [{"id": d.id, "name": d.name, "root": d.root_path, "fps": d.fps,
                              "episodes": int(n), "kind": dataset_row_kind(d.root_path)}
                             for d, n in rows]}


def episodes(service: LabelingService, *, dataset_id: int | None = None, status: str | None = None,
             limit: int = 1000, offset: int = 0) -> dict[str, Any]:
    """Every active episode with its labels, consensus status and decision (dataset, index order)."""
    from sqlalchemy import select

    from storage.consensus import status_counts
    from storage.index.models import Dataset, Episode
    from storage.outcomes import load_episode_labels

    rule = service.rule
    with service.index.session() as session:
        loaded = load_episode_labels(session, dataset_id=dataset_id)
        consensus = {e.episode_id: e.consensus(rule) for e in loaded}
        wanted = [e for e in loaded if status is None or consensus[e.episode_id].status.value == status]
        page = wanted[offset:offset + limit]
        rows = {ep.id: (ep, name) for ep, name in session.execute(
            select(Episode, Dataset.name).join(Dataset, Dataset.id == Episode.dataset_id)
            .where(Episode.id.in_([e.episode_id for e in page])))} if page else {}
        out = []
        for e in page:
            ep, name = rows[e.episode_id]
            out.append({**_episode_row(ep, name),
                        **_labels_json(e.votes, e.locked, consensus[e.episode_id], e.decision)})
    return {"total": len(wanted), "offset": offset, "statuses": status_counts(consensus.values()),
            "consensus_rule": rule.to_json(), "episodes": out}


def _one(session: Any, episode_id: int) -> Any:
    from storage.index.models import Episode

    episode = session.get(Episode, episode_id)
    if episode is None:
        raise LabelRefused(404, f"no episode with id {episode_id}")
    return episode


def episode_detail(service: LabelingService, episode_id: int) -> dict[str, Any]:
    """One episode: labels, consensus, the full label audit trail and every adjudication."""
    from sqlalchemy import select

    from storage.index.adjudication import Adjudication
    from storage.index.models import Annotator, Dataset, EpisodeStatus, LabelEvent
    from storage.outcomes import load_episode_labels

    with service.index.session() as session:
        ep = _one(session, episode_id)
        name = session.get(Dataset, ep.dataset_id).name
        (labels,) = load_episode_labels(session, episode_ids=[episode_id], statuses=tuple(EpisodeStatus))
        history = session.execute(
            select(LabelEvent, Annotator.name).join(Annotator, Annotator.id == LabelEvent.annotator_id)
            .where(LabelEvent.episode_id == episode_id)
            .order_by(LabelEvent.changed_at, LabelEvent.id)).all()
        decisions = session.execute(
            select(Adjudication, Annotator.name).join(Annotator, Annotator.id == Adjudication.admin_id)
            .where(Adjudication.episode_id == episode_id)
            .order_by(Adjudication.decided_at, Adjudication.id)).all()
        return {
            **_episode_row(ep, name),
            **_labels_json(labels.votes, labels.locked, labels.consensus(service.rule), labels.decision),
            "history": [{"annotator": who, "revision": ev.revision, "action": ev.action, "label": ev.label,
                         "deformation": ev.deformation, "note": ev.note, "changed_at": _iso(ev.changed_at)}
                        for ev, who in history],
            "adjudications": [{"admin": who, "label": a.label, "deformation": a.deformation,
                               "reason": a.reason, "decided_at": _iso(a.decided_at)} for a, who in decisions],
        }


def adjudicate(service: LabelingService, me: IndexUser, episode_id: int, label: str, *, reason: str,
               deformation: bool = False) -> dict[str, Any]:
    """Record the final label of a tied (or re-decide an adjudicated) episode; locks it."""
    from storage.index.repo import IndexRequestError
    from storage.outcomes import adjudicate as record

    def work(session: Any) -> None:
        _one(session, episode_id)
        record(session, episode_id, me.id, label, reason=reason, deformation=deformation,
               rule=service.rule, now=service.utcnow())

    try:
        service.index.run(work)
    except IndexRequestError as exc:
        raise LabelRefused(409, str(exc)) from None
    return episode_detail(service, episode_id)


def lock(service: LabelingService, me: IndexUser, episode_id: int) -> dict[str, Any]:
    """Make a resolved outcome final: annotators can no longer change their labels."""
    from storage.index.repo import IndexRequestError
    from storage.outcomes import lock_consensus

    def work(session: Any) -> None:
        _one(session, episode_id)
        lock_consensus(session, episode_id, me.id, rule=service.rule, now=service.utcnow())

    try:
        service.index.run(work)
    except IndexRequestError as exc:
        raise LabelRefused(409, str(exc)) from None
    return episode_detail(service, episode_id)


def unlock(service: LabelingService, me: IndexUser, episode_id: int) -> dict[str, Any]:
    """Let annotators change the labels of a locked episode again."""
    from storage.outcomes import unlock_consensus

    def work(session: Any) -> bool:
        _one(session, episode_id)
        return unlock_consensus(session, episode_id, me.id)

    if not service.index.run(work):
        raise LabelRefused(409, f"episode {episode_id} is not locked")
    return episode_detail(service, episode_id)


def agreement(service: LabelingService, dataset_id: int | None = None) -> dict[str, Any]:
    """Fleiss' kappa per dataset and overall, raw agreement, class shares, per-annotator agreement."""
    from storage.agreement import agreement_by_dataset
    from storage.outcomes import load_episode_labels

    with service.index.session() as session:
        loaded = load_episode_labels(session, dataset_id=dataset_id)
    return {"consensus_rule": service.rule.to_json(), **agreement_by_dataset(loaded, service.rule).to_json()}


def screen(service: LabelingService, request: ScreeningRequest) -> dict[str, Any]:
    """Select from the pool (visual: consensus-stable without deformation, seeded or first ``n``;
    contact: top ``n`` by teacher-referenced CQ-near occupancy), export it and record the selection."""
    from storage.curate import export_selection
    from storage.errors import DatasetError
    from storage.index.models import Dataset
    from storage.outcomes import record_selection
    from storage.screening import (
        ContactScreening,
        ScreeningError,
        VisualScreening,
        contact_screening,
        load_pool,
        visual_screening,
    )

    kind = request.kind
    with service.index.session() as session:
        dataset = session.get(Dataset, request.dataset_id)
        if dataset is None:
            raise LabelRefused(404, f"no dataset with id {request.dataset_id}")
        source_root, source_name = Path(dataset.root_path), dataset.name
        try:
            pool = load_pool(session, dataset_id=request.dataset_id, episode_indices=request.episode_indices,
                             mode=request.mode, rule=service.rule,
                             include_interrupted=request.include_interrupted)
            if kind == "visual":
                selection = visual_screening(
                    pool, VisualScreening(n=request.n, method=request.method, seed=request.seed,
                                          require_resolved=request.require_resolved), service.rule)
            else:
                selection = contact_screening(pool, ContactScreening(n=request.n))
        except ScreeningError as exc:
            raise LabelRefused(409, str(exc)) from None

    now = service.utcnow()
    rule = {**selection.rule, "source_dataset": source_name, "source_dataset_id": request.dataset_id,
            "pool_filter": {"episode_indices": request.episode_indices, "mode": request.mode,
                            "include_interrupted": request.include_interrupted},
            "source_episode_indices": [e.episode_index for e in selection.source],
            "selected_source_episode_indices": selection.selected_episode_indices}
    dest: Path | None = None
    export: dict[str, Any] | None = None
    if request.export:
        name = request.output_name or f"{source_name}-{kind}-n{request.n}-{now.strftime('%Y%m%dT%H%M%SZ')}"
        dest = Path(service.data_dir).resolve() / "datasets" / name
        try:
            result = export_selection(source_root, selection.selected_episode_indices, dest, rule, now=now)
        except DatasetError as exc:
            raise LabelRefused(409, f"export failed: {exc}") from None
        export = {"root": str(result.root), "name": name, "episodes": len(result.source_episode_indices),
                  "frames": result.frames}

    def work(session: Any) -> int:
        row = record_selection(session, kind, rule, selection.source_episode_ids,
                               selection.selected_episode_ids,
                               output_root=None if dest is None else str(dest), now=now)
        return row.id

    selection_id = service.index.run(work)
    return {"selection_id": selection_id, **selection.to_json(), "rule": rule, "export": export}


def selections(service: LabelingService) -> dict[str, Any]:
    """Every recorded screening selection, oldest first."""
    from sqlalchemy import select

    from storage.index.adjudication import CuratedSelection

    with service.index.session() as session:
        rows = session.execute(select(CuratedSelection).order_by(CuratedSelection.id)).scalars().all()
        return {"selections": [{"id": r.id, "kind": r.kind, "rule": r.rule,
                                "source_episode_ids": r.source_episode_ids,
                                "selected_episode_ids": r.selected_episode_ids,
                                "output_root": r.output_root, "created_at": _iso(r.created_at)}
                               for r in rows]}


def export_labels(service: LabelingService, dataset_id: int | None, fmt: ExportFormat) -> str:
    """Every current label with its episode's consensus, as CSV (formula-like cells neutralized) or JSON."""
    from storage.labels_export import export_rows, to_csv, to_json

    with service.index.session() as session:
        rows = export_rows(session, dataset_id=dataset_id, rule=service.rule)
    if fmt == "csv":
        return to_csv(rows)
    return to_json(rows, rule=service.rule, exported_at=service.utcnow())
