"""Policy rollouts on the live station: a thin router over ``server.deploy.DeployService``."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field, field_validator

from server.api.deps import operator, staff
from server.auth import Principal
from server.deploy import DeployService, RolloutRequest, UnknownCheckpoint

router = APIRouter()
Operator = Annotated[Principal, Depends(operator)]
Staff = Annotated[Principal, Depends(staff)]


def _service(request: Request) -> DeployService:
    service = getattr(request.app.state, "deploy", None)
    if service is None:
        raise HTTPException(503, "the deploy service is not running")
    return service


Service = Annotated[DeployService, Depends(_service)]


class StartBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    checkpoint: str = Field(min_length=1, max_length=1000, description="an id from /api/deploy/checkpoints")
    arbiter: bool = Field(True, description="true: policy + arbiter (the reflex keeps the gripper)")
    schedule: Literal["act", "pi05"] = "act"
    record: bool = True
    task: str = Field("pick up the cup and place it on the target", min_length=1, max_length=500)
    g_close_mm: float | None = Field(None, ge=0.0, le=70.0)
    g_open_mm: float | None = Field(None, ge=0.0, le=70.0)

    @field_validator("task")
    @classmethod
    def _task(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("task must not be blank")
        return v.strip()

    @field_validator("g_close_mm", "g_open_mm")
    @classmethod
    def _finite(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError("must be finite")
        return v


@router.get("/deploy/checkpoints")
def checkpoints(who: Staff, service: Service) -> dict[str, Any]:
    return {"checkpoints": service.checkpoints()}


@router.get("/deploy/status")
def status(who: Staff, service: Service) -> dict[str, Any]:
    return service.status()


@router.post("/deploy/start")
def start(body: StartBody, who: Operator, service: Service) -> dict[str, Any]:
    request = RolloutRequest(**body.model_dump())
    try:
        return service.start(request, operator=who.name)
    except UnknownCheckpoint as exc:
        raise HTTPException(404, str(exc)) from None


@router.post("/deploy/stop")
def stop(who: Operator, service: Service) -> dict[str, Any]:
    return service.stop(f"stopped by {who.name}")
