"""Annotator-facing labeling API: a blind per-annotator queue, episode videos and own labels.

Routes under ``/api/label`` accept **annotators only** (every label names the person who gave it):
no credential gets 401, operator and admin credentials get 403. Sign in with ``reflex-station users
add NAME --role annotator`` and that token (``Authorization: Bearer``, or the session cookie that
``/label``'s sign-in form obtains for it, which also signs in the ``<video>`` requests).

The routes parse, authorize and call ``storage.labeling.LabelingService``, which holds the logic
(blind views built from a whitelist, HMAC handles, the per-annotator queue order, the label quota
checked inside the write transaction; see its module docstring); videos come from
``storage.clips``: the dataset MP4 served as it is with HTTP Range, or a cut / transcoded clip, and
the response says where the episode starts and ends inside the file.
"""

from __future__ import annotations

import os
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field, StrictBool

from server.api.deps import principal
from server.auth import Principal, Role
from server.fields import Text
from storage.labeling import (
    LABEL_DEFINITIONS,
    LABELS,
    IndexUser,
    Labeler,
    LabelingConfig,
    LabelingService,
    LabelRefused,
)

HANDLE_PATTERN = r"^[0-9a-f]{16}$"
VIDEO_URL_TEMPLATE = "/api/label/episodes/{handle}/video/{camera}"

SHORTCUTS: list[dict[str, str]] = [
    {"keys": "Space", "action": "play / pause"},
    {"keys": "← / → or , / .", "action": "step one frame"},
    {"keys": "Shift+← / Shift+→", "action": "jump 10 frames"},
    {"keys": "Home / End", "action": "first / last frame"},
    {"keys": "[ / ]", "action": "slower / faster (0.25×–4×)"},
    {"keys": "R", "action": "loop on / off"},
    {"keys": "1 / S, 2 / L, 3 / D", "action": "stable, loose, drop"},
    {"keys": "F", "action": "deformation flag"},
    {"keys": "Enter", "action": "submit"},
    {"keys": "N or ↓", "action": "skip to the next episode"},
    {"keys": "Esc", "action": "leave the note field"},
]


# ------------------------------------------------------------------------------------- installation


def install(app: FastAPI, settings: Any) -> LabelingService:
    """Attach the labeling service to ``app`` (index opened on first use, closed at shutdown)."""
    from storage.index import default_url

    runtime = settings.runtime
    config = getattr(settings, "labeling", None) or LabelingConfig()
    service = LabelingService(runtime.index_url or default_url(Path(runtime.data_dir)),
                              Path(runtime.data_dir), config, video_url_template=VIDEO_URL_TEMPLATE)
    app.state.labeling = service
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: FastAPI) -> AsyncIterator[Any]:
        async with inner(a) as state:
            try:
                yield state
            finally:
                service.close()

    app.router.lifespan_context = lifespan

    web = Path(__file__).resolve().parent.parent.parent / "web"
    for route, page in (("/label", "label.html"), ("/admin", "admin.html")):
        app.add_api_route(route, _page(web / page), methods=["GET"], include_in_schema=False)
    return service


def _page(path: Path) -> Callable[[], FileResponse]:
    def serve() -> FileResponse:
        return FileResponse(path, headers={"Cache-Control": "no-cache"})

    return serve


def labeling_service(request: Request) -> LabelingService:
    service = getattr(request.app.state, "labeling", None)
    if service is None:
        raise HTTPException(503, "the labeling service is not installed on this server")
    return service


def _require_role(who: Principal, role: Role, what: str) -> Principal:
    if not who.has(role):
        raise HTTPException(403, f"user {who.name!r} has role {who.role.value!r}; {what} is for "
                                 f"{role.value}s only")
    return who


def annotator(who: Annotated[Principal, Depends(principal)]) -> Principal:
    return _require_role(who, Role.ANNOTATOR, "labeling")


def admin(who: Annotated[Principal, Depends(principal)]) -> Principal:
    return _require_role(who, Role.ADMIN, "label administration")


def refused(exc: LabelRefused) -> HTTPException:
    return HTTPException(exc.status, str(exc))



def index_user(service: LabelingService, who: Principal) -> IndexUser:
    """The index's row for a signed-in user (the service sees a ``Labeler``, not the principal)."""
    return service.user(Labeler(who.name, admin=who.has(Role.ADMIN)))



# ------------------------------------------------------------------------------------------- routes

router = APIRouter(prefix="/label", tags=["labeling"])
Service = Annotated[LabelingService, Depends(labeling_service)]
Annotator = Annotated[Principal, Depends(annotator)]
Handle = Annotated[str, PathParam(pattern=HANDLE_PATTERN, description="opaque episode handle")]


class LabelBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    label: Literal["stable", "loose", "drop"]
    deformation: StrictBool = False
    note: Text = Field("", max_length=2000)


@router.get("/me")
def me(who: Annotator, service: Service) -> dict[str, Any]:
    """Who is signed in, the labels per episode, the label definitions and the shortcuts."""
    index_user(service, who)
    return {"annotator": who.name, "role": who.role.value,
            "required_labels": service.config.required_labels, "labels": list(LABELS),
            "definitions": LABEL_DEFINITIONS, "shortcuts": SHORTCUTS}


@router.get("/queue")
def queue(who: Annotator, service: Service,
          limit: Annotated[int, Query(ge=0, le=1000)] = 50) -> dict[str, Any]:
    """How many episodes still need this annotator's label, and the next ``limit`` handles."""
    me_ = index_user(service, who)
    ids = service.queue_ids(me_)
    return {"remaining": len(ids), "handles": [service.handle(who.name, i) for i in ids[:limit]]}


@router.get("/next")
def next_episode(who: Annotator, service: Service, request: Request) -> dict[str, Any]:
    """The first episode of this annotator's queue (blind view), or ``{"done": true}``."""
    try:
        return service.next_view(index_user(service, who))
    except LabelRefused as exc:
        raise refused(exc) from None


@router.get("/mine")
def my_labels(who: Annotator, service: Service) -> dict[str, Any]:
    labels = service.mine(index_user(service, who))
    return {"count": len(labels), "own_labels": labels}


@router.get("/episodes/{handle}")
def get_episode(handle: Handle, who: Annotator, service: Service, request: Request) -> dict[str, Any]:
    me_ = index_user(service, who)
    try:
        return service.episode_view(me_, service.resolve(who.name, handle))
    except LabelRefused as exc:
        raise refused(exc) from None


@router.put("/episodes/{handle}/label")
def put_label(handle: Handle, body: LabelBody, who: Annotator, service: Service) -> dict[str, Any]:
    """Submit or change this annotator's label; the change is appended to the audit trail."""
    me_ = index_user(service, who)
    try:
        return service.submit(me_, service.resolve(who.name, handle), body.label, body.deformation,
                              body.note)
    except LabelRefused as exc:
        raise refused(exc) from None


@router.post("/episodes/{handle}/skip")
def skip(handle: Handle, who: Annotator, service: Service) -> dict[str, Any]:
    me_ = index_user(service, who)
    try:
        service.skip(me_, service.resolve(who.name, handle))
    except LabelRefused as exc:
        raise refused(exc) from None
    return {"skipped": handle}


@router.get("/episodes/{handle}/video/{camera}")
def video(handle: Handle, camera: Annotated[str, PathParam(max_length=64)], who: Annotator,
          service: Service) -> FileResponse:
    """The camera's MP4 (HTTP Range supported); the episode's bounds are in ``X-Episode-From/To-S``."""
    me_ = index_user(service, who)
    try:
        v = service.video(me_, service.resolve(who.name, handle), camera)
    except LabelRefused as exc:
        raise refused(exc) from None
    response = FileResponse(
        v.path, media_type="video/mp4",
        headers={"X-Episode-From-S": f"{v.from_s:.6f}", "X-Episode-To-S": f"{v.to_s:.6f}",
                 "Cache-Control": "private, max-age=3600"},
        stat_result=os.stat(v.path),
    )
    # The file's modification time is its recording time: not for a blind annotator. A fixed value
    # (not none: Starlette's If-Range check reads the header) keeps range requests working; the ETag
    # still tells file versions apart.
    response.headers["last-modified"] = "Thu, 01 Jan 1970 00:00:00 GMT"
    return response
