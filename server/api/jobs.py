"""Jobs API (``/api/jobs``): launch, list, watch, cancel and resume training, export and evaluation
jobs (the service is ``server.jobs.service.JobService``).

Admins and operators only (``staff``): annotators get 403 on every route, since a job names
datasets, variants and results that labeling must stay blind to. Errors: bad parameters 422 with
FastAPI's ``detail`` list (``loc`` names the field, e.g. ``["body", "params", "steps"]``), unknown
job 404, a request the job's state does not allow 409 — each with the reason.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

from server.api.deps import staff
from server.auth import Principal
from server.jobs.kinds import ParamErrors
from server.jobs.service import ENDED, JobRefused, JobsConfig, JobService

router = APIRouter(prefix="/jobs", tags=["jobs"])
Staff = Annotated[Principal, Depends(staff)]
JobId = Annotated[int, PathParam(ge=1, le=2**63 - 1)]
STATES = Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted"]


def job_service(request: Request) -> JobService:
    service = getattr(request.app.state, "jobs", None)
    if service is None:
        raise HTTPException(503, "the jobs service is not installed on this server")
    return service


Service = Annotated[JobService, Depends(job_service)]


class SubmitBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: str = Field(min_length=1, max_length=16, description="train, lerobot-train, export, ...")
    params: dict[str, Any] = Field(
        default_factory=dict, description="the kind's parameters (GET /api/jobs/kinds)"
    )
    backend: Literal["local", "ray"] | None = Field(None, description="default: the server's --jobs-backend")


def _refused(exc: JobRefused) -> HTTPException:
    return HTTPException(exc.status, str(exc))


@router.get("/kinds")
def kinds(who: Staff, service: Service) -> dict[str, Any]:
    """The job kinds this server runs, each with its parameters' JSON schema, and the backends."""
    return {**service.info(), "kind_specs": service.kinds_json()}


@router.get("/sources")
def sources(who: Staff, service: Service) -> dict[str, Any]:
    """What a job can train on or export: indexed datasets and screened selections."""
    return service.sources()


@router.get("")
def list_jobs(
    who: Staff,
    service: Service,
    state: STATES | None = None,
    kind: Annotated[str | None, Query(max_length=16)] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> dict[str, Any]:
    """Jobs, newest first."""
    return service.list(state=state, kind=kind, limit=limit, offset=offset)


@router.post("", status_code=201)
def submit(body: SubmitBody, who: Staff, service: Service) -> Any:
    """Validate the parameters and queue the job; 422 names each bad field."""
    try:
        return service.submit(body.kind, body.params, launched_by=who.name, backend=body.backend)
    except ParamErrors as exc:
        return JSONResponse({"detail": exc.to_json()}, status_code=422)
    except JobRefused as exc:
        raise _refused(exc) from None


@router.get("/{job_id}")
def get_job(job_id: JobId, who: Staff, service: Service) -> dict[str, Any]:
    try:
        return service.get(job_id)
    except JobRefused as exc:
        raise _refused(exc) from None


@router.post("/{job_id}/cancel")
def cancel(job_id: JobId, who: Staff, service: Service) -> dict[str, Any]:
    """Cancel a queued or interrupted job, or end a running job's whole process tree."""
    try:
        return service.cancel(job_id)
    except JobRefused as exc:
        raise _refused(exc) from None


@router.post("/{job_id}/resume")
def resume(job_id: JobId, who: Staff, service: Service) -> dict[str, Any]:
    """Queue an interrupted, failed or cancelled job again (from its last checkpoint if resumable)."""
    try:
        return service.resume(job_id)
    except JobRefused as exc:
        raise _refused(exc) from None


@router.get("/{job_id}/log")
def job_log(
    job_id: JobId,
    who: Staff,
    service: Service,
    tail_bytes: Annotated[int, Query(ge=1, le=4_000_000)] = 64_000,
) -> dict[str, Any]:
    """The end of the job's log (stdout and stderr of every attempt)."""
    try:
        text, size = service.log_tail(job_id, tail_bytes)
    except JobRefused as exc:
        raise _refused(exc) from None
    return {"job_id": job_id, "size_bytes": size, "truncated": size > len(text.encode()), "text": text}


@router.get("/{job_id}/progress")
def job_progress(
    job_id: JobId, who: Staff, service: Service, limit: Annotated[int, Query(ge=10, le=100_000)] = 5000
) -> dict[str, Any]:
    """Every progress record so far (thinned to ``limit``): the loss curve."""
    try:
        return {"job_id": job_id, "points": service.progress_points(job_id, limit)}
    except JobRefused as exc:
        raise _refused(exc) from None


@router.get("/{job_id}/events")
async def job_events(job_id: JobId, who: Staff, service: Service, request: Request) -> StreamingResponse:
    """Server-sent events: ``job`` (the job, whenever it changes) until it ends, then ``end``."""
    try:
        first = await run_in_threadpool(service.get, job_id)
    except JobRefused as exc:
        raise _refused(exc) from None

    async def stream() -> AsyncIterator[str]:
        last: dict[str, Any] | None = None
        version, idle_s = -1, 0.0
        view = first
        while True:
            if view != last:
                yield f"event: job\ndata: {json.dumps(view)}\n\n"
                last, idle_s = view, 0.0
            if view["state"] in ENDED:
                yield "event: end\ndata: {}\n\n"
                return
            if idle_s >= 15:
                yield ": keep-alive\n\n"
                idle_s = 0.0
            await asyncio.sleep(0.25)
            idle_s += 0.25
            if await request.is_disconnected():
                return
            if service.version != version:
                version = service.version
                view = await run_in_threadpool(service.get, job_id)

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


@router.get("/{job_id}/files/{path:path}")
def job_file(job_id: JobId, path: str, who: Staff, service: Service) -> FileResponse:
    """A file of the job's run directory (checkpoint weights, summary, progress)."""
    try:
        found = service.file(job_id, path)
    except JobRefused as exc:
        raise _refused(exc) from None
    return FileResponse(found, filename=found.name)


def install(app: FastAPI, settings: Any) -> JobService:
    """Attach the jobs service (started at startup or on first use, closed at shutdown) and /jobs."""
    from storage.index import default_url

    runtime = settings.runtime
    config = getattr(settings, "jobs", None) or JobsConfig()
    url = runtime.index_url or default_url(Path(runtime.data_dir))
    service = JobService(url, Path(runtime.data_dir), config)
    app.state.jobs = service
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: FastAPI) -> AsyncIterator[Any]:
        jobs = a.state.jobs  # (a test may have put a service with more kinds there)
        jobs.start()  # interrupts what a dead server left running, before any request
        async with inner(a) as state:
            try:
                yield state
            finally:
                jobs.close()

    app.router.lifespan_context = lifespan
    page = Path(__file__).resolve().parent.parent.parent / "web" / "jobs.html"
    app.add_api_route("/jobs", _page(page), methods=["GET"], include_in_schema=False)
    return service


def _page(path: Path) -> Callable[[], FileResponse]:
    def serve() -> FileResponse:
        return FileResponse(path, headers={"Cache-Control": "no-cache"})

    return serve
