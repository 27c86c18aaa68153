"""Label administration API (``/api/admin``, admin tokens only): consensus, adjudication, agreement,
screened datasets and label exports.

Admins are not blind: they see every label, the collection mode and the simulation's suggestion.
Consensus follows ``storage.consensus`` with the server's ``required_labels`` (pending, consensus,
needs_adjudication, adjudicated); an adjudication records the admin's final label with a reason and
locks the episode; a resolved episode can be locked (labels frozen) and unlocked. Screening runs
``storage.screening`` on a pool of one dataset and exports the selection as a new LeRobot v3.0
dataset under ``<data dir>/datasets/<output_name>`` (``storage.curate``), recording the rule and the
source episodes in its ``meta/curated_selection.json`` and in the index (``curated_selections``).
Errors: unknown dataset/episode 404, a request the labels do not allow yet (pending, too few stable
episodes, destination exists) 409, malformed 422 — each with the reason.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Response
from fastapi import Path as PathParam
from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator

from server.api.labeling import LabelingService, admin, labeling_service
from server.auth import Principal
from server.fields import Text

router = APIRouter(prefix="/admin", tags=["label administration"])
Admin = Annotated[Principal, Depends(admin)]
Service = Annotated[LabelingService, Depends(labeling_service)]
EpisodeId = Annotated[int, PathParam(ge=1, le=2**63 - 1)]
DatasetQuery = Annotated[int | None, Query(ge=1, le=2**63 - 1)]
_OUTPUT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
MODES = Literal["manual", "reflex", "policy", "policy_arbiter"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)  # no true -> 1, no "3" -> 3


class AdjudicateBody(Strict):
    label: Literal["stable", "loose", "drop"]
    deformation: StrictBool = False
    reason: Text = Field(min_length=1, max_length=2000)

    @field_validator("reason")
    @classmethod
    def _reason(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("an adjudication needs a reason")
        return v.strip()


class PoolBody(Strict):
    dataset_id: int = Field(ge=1, le=2**63 - 1)
    episode_indices: list[Annotated[int, Field(ge=0, le=2**31 - 1)]] | None = Field(None, max_length=100_000)
    mode: MODES | None = None
    n: int = Field(30, ge=1, le=100_000)
    export: StrictBool = True
    include_interrupted: StrictBool = Field(False, description="also episodes recovered from a crash")
    output_name: str | None = Field(None, max_length=128,
                                    description="new dataset under <data dir>/datasets/")

    @field_validator("output_name")
    @classmethod
    def _name(cls, v: str | None) -> str | None:
        if v is not None and (not _OUTPUT_NAME.match(v) or v in (".", "..")):
            raise ValueError("use 1-128 letters, digits, '_', '.', '-' (no '/')")
        return v


class VisualBody(PoolBody):
    method: Literal["seeded", "first"] = "seeded"
    seed: int = Field(0, ge=0, le=2**63 - 1)
    require_resolved: StrictBool = True


class ContactBody(PoolBody):
    pass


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


@router.get("/datasets")
def datasets(who: Admin, service: Service) -> dict[str, Any]:
    from sqlalchemy import func, select

    from storage.index.models import Dataset, Episode

    with service.index.session() as session:
        rows = session.execute(
            select(Dataset, func.count(Episode.id)).outerjoin(Episode, Episode.dataset_id == Dataset.id)
            .group_by(Dataset.id).order_by(Dataset.id)).all()
        return {"datasets": [{"id": d.id, "name": d.name, "root": d.root_path, "fps": d.fps,
                              "episodes": int(n)} for d, n in rows]}


@router.get("/episodes")
def episodes(
    who: Admin, service: Service, dataset_id: DatasetQuery = None,
    status: Annotated[Literal["pending", "consensus", "needs_adjudication", "adjudicated"] | None,
                      Query(description="consensus status")] = None,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
    offset: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0,
) -> dict[str, Any]:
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
        raise HTTPException(404, f"no episode with id {episode_id}")
    return episode


def _detail(service: LabelingService, episode_id: int) -> dict[str, Any]:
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


@router.get("/episodes/{episode_id}")
def episode(episode_id: EpisodeId, who: Admin, service: Service) -> dict[str, Any]:
    """One episode: labels, consensus, the full label audit trail and every adjudication."""
    return _detail(service, episode_id)


@router.post("/episodes/{episode_id}/adjudicate")
def adjudicate(episode_id: EpisodeId, body: AdjudicateBody, who: Admin, service: Service) -> dict[str, Any]:
    """Record the final label of a tied (or re-decide an adjudicated) episode; locks it."""
    from storage.index.repo import IndexRequestError
    from storage.outcomes import adjudicate as record

    me = service.user(who)

    def work(session: Any) -> None:
        _one(session, episode_id)
        record(session, episode_id, me.id, body.label, reason=body.reason, deformation=body.deformation,
               rule=service.rule, now=service.utcnow())

    try:
        service.index.run(work)
    except IndexRequestError as exc:
        raise HTTPException(409, str(exc)) from None
    return _detail(service, episode_id)


@router.post("/episodes/{episode_id}/lock")
def lock(episode_id: EpisodeId, who: Admin, service: Service) -> dict[str, Any]:
    """Make a resolved outcome final: annotators can no longer change their labels."""
    from storage.index.repo import IndexRequestError
    from storage.outcomes import lock_consensus

    me = service.user(who)

    def work(session: Any) -> None:
        _one(session, episode_id)
        lock_consensus(session, episode_id, me.id, rule=service.rule, now=service.utcnow())

    try:
        service.index.run(work)
    except IndexRequestError as exc:
        raise HTTPException(409, str(exc)) from None
    return _detail(service, episode_id)


@router.post("/episodes/{episode_id}/unlock")
def unlock(episode_id: EpisodeId, who: Admin, service: Service) -> dict[str, Any]:
    from storage.outcomes import unlock_consensus

    me = service.user(who)

    def work(session: Any) -> bool:
        _one(session, episode_id)
        return unlock_consensus(session, episode_id, me.id)

    if not service.index.run(work):
        raise HTTPException(409, f"episode {episode_id} is not locked")
    return _detail(service, episode_id)


@router.get("/agreement")
def agreement(who: Admin, service: Service, dataset_id: DatasetQuery = None) -> dict[str, Any]:
    """Fleiss' kappa per dataset and overall, raw agreement, class shares, per-annotator agreement."""
    from storage.agreement import agreement_by_dataset
    from storage.outcomes import load_episode_labels

    with service.index.session() as session:
        loaded = load_episode_labels(session, dataset_id=dataset_id)
    return {"consensus_rule": service.rule.to_json(), **agreement_by_dataset(loaded, service.rule).to_json()}


def _screen(service: LabelingService, body: PoolBody, kind: str) -> dict[str, Any]:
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

    with service.index.session() as session:
        dataset = session.get(Dataset, body.dataset_id)
        if dataset is None:
            raise HTTPException(404, f"no dataset with id {body.dataset_id}")
        source_root, source_name = Path(dataset.root_path), dataset.name
        try:
            pool = load_pool(session, dataset_id=body.dataset_id, episode_indices=body.episode_indices,
                             mode=body.mode, rule=service.rule,
                             include_interrupted=body.include_interrupted)
            if kind == "visual":
                assert isinstance(body, VisualBody)
                selection = visual_screening(
                    pool, VisualScreening(n=body.n, method=body.method, seed=body.seed,
                                          require_resolved=body.require_resolved), service.rule)
            else:
                selection = contact_screening(pool, ContactScreening(n=body.n))
        except ScreeningError as exc:
            raise HTTPException(409, str(exc)) from None

    now = service.utcnow()
    rule = {**selection.rule, "source_dataset": source_name, "source_dataset_id": body.dataset_id,
            "pool_filter": {"episode_indices": body.episode_indices, "mode": body.mode,
                            "include_interrupted": body.include_interrupted},
            "source_episode_indices": [e.episode_index for e in selection.source],
            "selected_source_episode_indices": selection.selected_episode_indices}
    dest: Path | None = None
    export: dict[str, Any] | None = None
    if body.export:
        name = body.output_name or f"{source_name}-{kind}-n{body.n}-{now.strftime('%Y%m%dT%H%M%SZ')}"
        dest = Path(service.data_dir).resolve() / "datasets" / name
        try:
            result = export_selection(source_root, selection.selected_episode_indices, dest, rule, now=now)
        except DatasetError as exc:
            raise HTTPException(409, f"export failed: {exc}") from None
        export = {"root": str(result.root), "name": name, "episodes": len(result.source_episode_indices),
                  "frames": result.frames}

    def work(session: Any) -> int:
        row = record_selection(session, kind, rule, selection.source_episode_ids,
                               selection.selected_episode_ids,
                               output_root=None if dest is None else str(dest), now=now)
        return row.id

    selection_id = service.index.run(work)
    return {"selection_id": selection_id, **selection.to_json(), "rule": rule, "export": export}


@router.post("/screening/visual")
def screening_visual(body: VisualBody, who: Admin, service: Service) -> dict[str, Any]:
    """Keep consensus-stable episodes without deformation, select ``n`` (seeded or first-n), export."""
    return _screen(service, body, "visual")


@router.post("/screening/contact")
def screening_contact(body: ContactBody, who: Admin, service: Service) -> dict[str, Any]:
    """Rank the pool by teacher-referenced CQ-near occupancy, keep the top ``n``, export."""
    return _screen(service, body, "contact")


@router.get("/selections")
def selections(who: Admin, service: Service) -> dict[str, Any]:
    from sqlalchemy import select

    from storage.index.adjudication import CuratedSelection

    with service.index.session() as session:
        rows = session.execute(select(CuratedSelection).order_by(CuratedSelection.id)).scalars().all()
        return {"selections": [{"id": r.id, "kind": r.kind, "rule": r.rule,
                                "source_episode_ids": r.source_episode_ids,
                                "selected_episode_ids": r.selected_episode_ids,
                                "output_root": r.output_root, "created_at": _iso(r.created_at)}
                               for r in rows]}


def _export(service: LabelingService, dataset_id: int | None, fmt: str) -> Response:
    from storage.labels_export import export_rows, to_csv, to_json

    with service.index.session() as session:
        rows = export_rows(session, dataset_id=dataset_id, rule=service.rule)
    if fmt == "csv":
        body, media = to_csv(rows), "text/csv; charset=utf-8"
    else:
        body, media = to_json(rows, rule=service.rule, exported_at=service.utcnow()), "application/json"
    return Response(body, media_type=media,
                    headers={"Content-Disposition": f'attachment; filename="labels.{fmt}"'})


@router.get("/labels.csv", response_class=Response,
            responses={200: {"content": {"text/csv": {"schema": {"type": "string"}}},
                             "description": "CSV, formula-like cells neutralized"}})
def labels_csv(who: Admin, service: Service, dataset_id: DatasetQuery = None) -> Response:
    """Every current label with its episode's consensus (episode, annotator, label, time, consensus)."""
    return _export(service, dataset_id, "csv")


@router.get("/labels.json")
def labels_json(who: Admin, service: Service, dataset_id: DatasetQuery = None) -> Response:
    return _export(service, dataset_id, "json")
