"""Status, session (mode, arm, disarm, e-stop), gripper buttons, recording and the simulated scene."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends
from pydantic import BaseModel, ConfigDict, Field, field_validator

from controller.sim.cup import CUPS
from controller.types import ControlMode
from server.api.deps import operator, runtime, staff
from server.auth import Principal
from server.fields import Text

router = APIRouter()
Operator = Annotated[Principal, Depends(operator)]
Staff = Annotated[Principal, Depends(staff)]
Runtime = Annotated[Any, Depends(runtime)]


class Strict(BaseModel):
    # strict: JSON true is no step count and "3" no number; extra fields are refused.
    model_config = ConfigDict(extra="forbid", strict=True)


class ModeBody(Strict):
    mode: Annotated[ControlMode, Field(strict=False)]  # from its JSON string value


class GripperBody(Strict):
    steps: int = Field(1, ge=1, le=10, description="button presses (each a fixed step)")


class RecordBody(Strict):
    task: Text = Field(min_length=1, max_length=500)
    operator: Text = Field("", max_length=255)
    metadata: dict[
        Annotated[Text, Field(min_length=1, max_length=100)],
        Annotated[Text, Field(max_length=1000)] | Annotated[int, Field(ge=-(2**63), le=2**63 - 1)]
        | float | bool,
    ] = Field(default_factory=dict, max_length=50)

    @field_validator("task")
    @classmethod
    def _task(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("task must not be blank")
        return v.strip()

    @field_validator("metadata")
    @classmethod
    def _meta(cls, v: dict[str, Any]) -> dict[str, Any]:
        if len(v) > 50:
            raise ValueError("at most 50 metadata entries")
        for key, value in v.items():
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"metadata {key!r} must be finite")
        return v


class ResetBody(Strict):
    seed: int | None = Field(None, ge=0, le=2**31 - 1)
    object: Text | None = Field(None, max_length=64)
    disturbance: bool | None = None

    @field_validator("object")
    @classmethod
    def _object(cls, v: str | None) -> str | None:
        if v is not None and v not in CUPS:
            raise ValueError(f"unknown object {v!r} (known: {', '.join(sorted(CUPS))})")
        return v


class ScriptedBody(Strict):
    record: bool = True
    task: Text = Field("pick up the cup and place it on the target", min_length=1, max_length=500)


class LeaderBody(Strict):
    joints_rad: list[Annotated[float, Field(ge=-math.pi, le=math.pi)]] = Field(
        min_length=5, max_length=5, description="SO101 arm joints (rad)")
    gripper_pct: float = Field(ge=0.0, le=100.0, description="leader gripper, 0 closed .. 100 open")

    @field_validator("joints_rad")
    @classmethod
    def _joints(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) and abs(x) <= math.pi for x in v):
            raise ValueError("every joint must be finite and within ±π rad")
        return v


def _ok(rt: Any, **extra: Any) -> dict[str, Any]:
    return {"ok": True, **extra, "session": rt.session_state()}


@router.get("/health")
def health(rt: Runtime) -> dict[str, Any]:
    """Liveness: whether the runtime and its control loop run (no auth needed)."""
    s = rt.session_state()
    loop = s.get("loop") or {}
    healthy = bool(s["running"] and loop.get("running"))
    return {"ok": healthy, "running": s["running"], "loop_running": bool(loop.get("running"))}


@router.get("/status")
def status(who: Staff, rt: Runtime) -> dict[str, Any]:
    return {
        "user": {"name": who.name, "role": who.role.value, "roles": sorted(r.value for r in who.roles)},
        "thresholds": rt.thresholds,
        "objects": sorted(CUPS),
        **rt.session_state(),
    }


@router.post("/session/mode")
def set_mode(body: ModeBody, who: Operator, rt: Runtime) -> dict[str, Any]:
    rt.set_mode(body.mode)
    return _ok(rt)


@router.post("/session/arm")
def arm(who: Operator, rt: Runtime) -> dict[str, Any]:
    rt.arm()
    return _ok(rt)


@router.post("/session/disarm")
def disarm(who: Operator, rt: Runtime) -> dict[str, Any]:
    rt.disarm()
    return _ok(rt)


@router.post("/session/estop")
def estop(who: Operator, rt: Runtime) -> dict[str, Any]:
    rt.emergency_stop()
    return _ok(rt)


class ReconnectBody(Strict):
    device: str | None = Field(None, description="device name; default every faulted device")


@router.post("/session/reconnect")
def reconnect(who: Operator, rt: Runtime, body: ReconnectBody | None = None) -> dict[str, Any]:
    """Reopen faulted devices (one click in the console); the station stays disarmed."""
    faults = rt.reconnect((body or ReconnectBody()).device)
    return _ok(rt, faults=faults)


@router.post("/gripper/{direction}")
def gripper(
    direction: Literal["close", "open"], who: Operator, rt: Runtime, body: GripperBody | None = None
) -> dict[str, Any]:
    rt.press_gripper(direction == "close", (body or GripperBody()).steps)
    return _ok(rt)


@router.post("/recording/start")
def record_start(body: RecordBody, who: Operator, rt: Runtime) -> dict[str, Any]:
    index = rt.start_recording(body.task, body.operator or who.name, dict(body.metadata))
    return _ok(rt, episode_index=index)


@router.post("/recording/stop")
def record_stop(who: Operator, rt: Runtime) -> dict[str, Any]:
    return _ok(rt, episode=rt.stop_recording())


@router.post("/recording/discard")
def record_discard(who: Operator, rt: Runtime) -> dict[str, Any]:
    rt.discard_recording()
    return _ok(rt)


@router.post("/sim/reset")
def sim_reset(who: Operator, rt: Runtime, body: ResetBody | None = None) -> dict[str, Any]:
    body = body or ResetBody()
    rt.reset_scene(body.seed, body.object, body.disturbance)
    return _ok(rt)


@router.post("/sim/scripted")
def sim_scripted(who: Operator, rt: Runtime, body: ScriptedBody | None = None) -> dict[str, Any]:
    body = body or ScriptedBody()
    rt.run_scripted(body.record, body.task.strip() or ScriptedBody().task, operator=f"scripted ({who.name})")
    return _ok(rt)


@router.get("/sim/leader")
def get_leader(who: Staff, rt: Runtime) -> dict[str, Any]:
    return rt.leader_pose()


@router.put("/sim/leader")
def put_leader(body: LeaderBody, who: Operator, rt: Runtime) -> dict[str, Any]:
    rt.set_leader(body.joints_rad, body.gripper_pct)
    return {"ok": True, **rt.leader_pose()}


@router.get("/sim/pose")
def pose(who: Staff, rt: Runtime) -> dict[str, Any]:
    """Arm joints, cup pose and place target (the 3D view's input)."""
    return rt.arm_pose()
