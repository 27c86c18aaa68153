"""Label administration API (``/api/admin``, admin tokens only): consensus, adjudication, agreement,
screened datasets and label exports.

The routes parse, authorize and call ``storage.labeling.review``, which holds the logic: admins are
not blind (every label, the collection mode, the simulation's suggestion); consensus, adjudication
(locks the episode), lock/unlock, agreement, screening with its curated export, label exports.
Errors: unknown dataset/episode 404, a request the labels do not allow yet (pending, too few stable
episodes, destination exists) 409, malformed 422 — each with the reason.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Response
from fastapi import Path as PathParam
from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator

from server.api.labeling import admin, index_user, labeling_service, refused
from server.auth import Principal
from server.fields import Text
from storage.labeling import LabelingService, LabelRefused, review
from storage.labeling.review import ScreeningRequest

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


@router.get("/datasets")
def datasets(who: Admin, service: Service) -> dict[str, Any]:
    return review.datasets(service)


@router.get("/episodes")
def episodes(
    who: Admin, service: Service, dataset_id: DatasetQuery = None,
    status: Annotated[Literal["pending", "consensus", "needs_adjudication", "adjudicated"] | None,
                      Query(description="consensus status")] = None,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
    offset: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0,
) -> dict[str, Any]:
    """Every active episode with its labels, consensus status and decision (dataset, index order)."""
    return review.episodes(service, dataset_id=dataset_id, status=status, limit=limit, offset=offset)


@router.get("/episodes/{episode_id}")
def episode(episode_id: EpisodeId, who: Admin, service: Service) -> dict[str, Any]:
    """One episode: labels, consensus, the full label audit trail and every adjudication."""
    try:
        return review.episode_detail(service, episode_id)
    except LabelRefused as exc:
        raise refused(exc) from None


@router.post("/episodes/{episode_id}/adjudicate")
def adjudicate(episode_id: EpisodeId, body: AdjudicateBody, who: Admin, service: Service) -> dict[str, Any]:
    """Record the final label of a tied (or re-decide an adjudicated) episode; locks it."""
    me = index_user(service, who)
    try:
        return review.adjudicate(service, me, episode_id, body.label, reason=body.reason,
                                 deformation=body.deformation)
    except LabelRefused as exc:
        raise refused(exc) from None


@router.post("/episodes/{episode_id}/lock")
def lock(episode_id: EpisodeId, who: Admin, service: Service) -> dict[str, Any]:
    """Make a resolved outcome final: annotators can no longer change their labels."""
    me = index_user(service, who)
    try:
        return review.lock(service, me, episode_id)
    except LabelRefused as exc:
        raise refused(exc) from None


@router.post("/episodes/{episode_id}/unlock")
def unlock(episode_id: EpisodeId, who: Admin, service: Service) -> dict[str, Any]:
    me = index_user(service, who)
    try:
        return review.unlock(service, me, episode_id)
    except LabelRefused as exc:
        raise refused(exc) from None


@router.get("/agreement")
def agreement(who: Admin, service: Service, dataset_id: DatasetQuery = None) -> dict[str, Any]:
    """Fleiss' kappa per dataset and overall, raw agreement, class shares, per-annotator agreement."""
    return review.agreement(service, dataset_id)


def _screen(service: LabelingService, body: PoolBody, kind: Literal["visual", "contact"]) -> dict[str, Any]:
    try:
        return review.screen(service, ScreeningRequest(kind=kind, **body.model_dump()))
    except LabelRefused as exc:
        raise refused(exc) from None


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
    return review.selections(service)


def _export(service: LabelingService, dataset_id: int | None, fmt: Literal["csv", "json"]) -> Response:
    media = "text/csv; charset=utf-8" if fmt == "csv" else "application/json"
    return Response(review.export_labels(service, dataset_id, fmt), media_type=media,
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
