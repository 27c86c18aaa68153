"""Experiment reports (``/reports/{job id}/``): the HTML report an ``experiment`` job wrote, served
with the files it links to (each trial's videos) from the job's run directory.

Operators and admins only (``staff``): a report names collection modes, policies and outcomes, which
labeling must stay blind to. The page lives at ``/reports/{id}/`` (with the slash) so the report's
relative links — written for the standalone file in the output folder — resolve under it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, RedirectResponse

from server.api.deps import staff
from server.api.jobs import Service
from server.auth import Principal
from server.experiment_job import OUT, REPORT
from server.jobs.service import JobRefused, JobService

router = APIRouter(prefix="/reports", tags=["reports"])
Staff = Annotated[Principal, Depends(staff)]
JobId = Annotated[int, PathParam(ge=1, le=2**63 - 1)]


def _experiment_file(service: JobService, job_id: int, relative: str) -> FileResponse:
    try:
        job = service.get(job_id)
        if job["kind"] != "experiment":
            raise HTTPException(404, f"job {job_id} is a {job['kind']!r} job, not an experiment: "
                                     "it has no report")
        if relative == REPORT and not (Path(job["run_dir"]) / OUT / REPORT).is_file():
            raise HTTPException(404, f"experiment job {job_id} has not written its report yet "
                                     "(it is written by the plan's last step)")
        found = service.file(job_id, f"{OUT}/{relative}")
    except JobRefused as exc:
        raise HTTPException(exc.status, str(exc)) from None
    headers = {"Cache-Control": "no-cache"} if relative == REPORT else None
    return FileResponse(found, headers=headers)


@router.get("/{job_id}", include_in_schema=False)
def report_redirect(job_id: JobId, who: Staff) -> RedirectResponse:
    return RedirectResponse(f"/reports/{job_id}/", status_code=307)


@router.get("/{job_id}/")
def report(job_id: JobId, who: Staff, service: Service) -> FileResponse:
    """The experiment's HTML report (tables, statistics, the F_n,min plot, links to every trial)."""
    return _experiment_file(service, job_id, REPORT)


@router.get("/{job_id}/{path:path}")
def report_file(job_id: JobId, path: str, who: Staff, service: Service) -> FileResponse:
    """A file the report links to (a trial's video), inside the experiment's output folder only."""
    return _experiment_file(service, job_id, path)
