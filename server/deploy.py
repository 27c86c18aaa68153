"""Policy rollouts on the live station: the service behind ``/api/deploy`` (``server.api.deploy``).

A rollout swaps a ``controller.deploy.DeployController`` into the running control loop (through the
rig's ``ControllerSwitch``, between two ticks) and runs the policy in a ``PolicyThread`` at its
schedule's rate on the station clock. The arm follows the policy's targets (the teleop thread stops
sending the leader's); the gripper follows the policy (policy-only) or the arbiter + reflex. The
loop never waits for the policy: it reads the newest action and turns a raised or stalled policy
into a never-tighter hold (``DeployPhase.FAULT``).

Safety: a rollout needs an armed station; disarm and emergency stop win at once inside the loop
(the ``enabled`` provider reads the runtime's state every tick) and the watcher then ends the rollout.
Stopping hands the loop back to the station's reflex controller, re-seeded at the measured opening,
and puts the virtual leader where the follower is (as arming does), so the arm does not jump; in
reflex mode the open leader then releases the gripper.

Each rollout is recorded (unless ``record`` is false) as an episode with collection mode ``policy``
or ``policy_arbiter`` and the checkpoint id in its metadata, so it joins the blind labeling queue.

Checkpoints offered: trained runs found under the data directory (a ``checkpoints/latest`` file,
the trainer's layout) and, as the open-loop baseline, ``replay:`` of each dataset's episodes. Only
listed checkpoints can be started: a client never names an arbitrary path.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from controller.arbiter import ArbiterConfig, RuntimeMode
from controller.deploy import DeployConfig, DeployController
from controller.policy_runtime import PolicyRunner, PolicyThread, observation, schedule_for
from controller.teleop import gripper_pct_for, leader_for
from server.runtime import RuntimeConflict

log = logging.getLogger("reflex_station.deploy")

MAX_LISTED_RUNS = 200
WATCH_PERIOD_S = 0.1


class DeployError(ValueError):
    """A rollout request that is malformed (HTTP 400); conflicts raise ``RuntimeConflict`` (409)."""


class UnknownCheckpoint(DeployError):
    """The checkpoint id is not one the station offers (HTTP 404)."""


@dataclass(frozen=True, slots=True)
class RolloutRequest:
    checkpoint: str
    arbiter: bool = True
    schedule: str = "act"
    record: bool = True
    task: str = "pick up the cup and place it on the target"
    g_close_mm: float | None = None
    g_open_mm: float | None = None


@dataclass
class _Rollout:
    request: RolloutRequest
    checkpoint_id: str
    controller: DeployController
    thread: PolicyThread
    rig: Any
    started_wall_s: float
    episode_index: int | None


class DeployService:
    """Starts, watches and stops one policy rollout at a time on a ``StationRuntime``."""

    def __init__(self, runtime: Any, loader: Any = None) -> None:
        self._rt = runtime
        self._loader = loader
        self._lock = threading.Lock()
        self._rollout: _Rollout | None = None
        self._last: dict[str, Any] | None = None
        self._stop_watch = threading.Event()
        self._watch = threading.Thread(target=self._watch_main, name="deploy-watch", daemon=True)
        self._watch.start()

    # --- checkpoints --------------------------------------------------------------------------------

    def checkpoints(self) -> list[dict[str, Any]]:
        data_dir = Path(self._rt.config.data_dir)
        out: list[dict[str, Any]] = []
        for latest in sorted(data_dir.glob("**/checkpoints/latest"))[:MAX_LISTED_RUNS]:
            run = latest.parent.parent
            out.append({"id": str(run.relative_to(data_dir)), "kind": "trained", "checkpoint": str(run)})
        for config in sorted(data_dir.glob("**/pretrained_model/config.json"))[:MAX_LISTED_RUNS]:
            model = config.parent
            out.append({"id": f"lerobot:{model.relative_to(data_dir)}", "kind": "lerobot",
                        "checkpoint": f"lerobot:{model}"})
        datasets = data_dir / "datasets"
        if datasets.is_dir():
            from storage.errors import DatasetError
            from storage.reader import DatasetReader

            for root in sorted(p for p in datasets.iterdir() if p.is_dir()):
                try:
                    episodes = DatasetReader(root).active_episode_indices()
                except DatasetError:
                    continue
                for e in episodes[:50]:
                    out.append(
                        {
                            "id": f"replay:{root.name}#{e}",
                            "kind": "replay",
                            "checkpoint": f"replay:{root}#{e}",
                        }
                    )
        return out

    def _resolve(self, checkpoint_id: str) -> str:
        for entry in self.checkpoints():
            if entry["id"] == checkpoint_id:
                return entry["checkpoint"]
        raise UnknownCheckpoint(
            f"unknown checkpoint {checkpoint_id!r} (GET /api/deploy/checkpoints lists them)"
        )

    # --- rollout ------------------------------------------------------------------------------------

    def start(self, request: RolloutRequest, operator: str = "") -> dict[str, Any]:
        try:
            schedule = schedule_for(request.schedule)
        except ValueError as exc:
            raise DeployError(str(exc)) from None
        changes = {"g_close_mm": request.g_close_mm, "g_open_mm": request.g_open_mm}
        arbiter = replace(ArbiterConfig(), **{k: v for k, v in changes.items() if v is not None})
        try:
            arbiter.validate()
        except ValueError as exc:
            raise DeployError(str(exc)) from None
        with self._lock:
            if self._rollout is not None:
                raise RuntimeConflict(f"a rollout of {self._rollout.checkpoint_id} is already running")
            self._check_station()
            source = self._resolve(request.checkpoint)
            from policy.deploy.checkpoints import CheckpointError, load_checkpoint

            try:
                policy = (self._loader or load_checkpoint)(source, schedule.period_s)
            except CheckpointError as exc:
                raise DeployError(str(exc)) from None
            rt = self._rt
            with rt._lock:  # one state change: nothing else may arm, reset or record meanwhile
                self._check_station()
                rig = rt._rig
                st = rig.station
                cfg = rt.config
                limits = cfg.station.gripper_limits
                mode = RuntimeMode.POLICY_ARBITER if request.arbiter else RuntimeMode.POLICY_ONLY
                runner = PolicyRunner(policy, schedule)
                keys = tuple(policy.spec.camera_keys)
                cams = {"front": st.front_camera, "wrist": st.wrist_camera}

                def observe(t_rollout_s: float) -> dict:
                    frames = {k.rsplit(".", 1)[-1]: cams[k.rsplit(".", 1)[-1]].latest_frame() for k in keys}
                    return observation(st.follower.read_state().as_vector(), frames, keys, t_rollout_s)

                rate = cfg.sim_rate
                thread = PolicyThread(runner, observe, clock=st.clock, sleep=lambda s: time.sleep(s / rate))
                opening = st.follower.read_state().gripper_opening_mm
                controller = DeployController(
                    DeployConfig(
                        mode=mode,
                        arbiter=arbiter,
                        gripper_min_mm=limits.opening_min_mm,
                        gripper_max_mm=limits.opening_max_mm,
                        effort_nm=cfg.reflex.effort_nm,
                    ),
                    cfg.reflex,
                    rig.thresholds,
                    feed=thread.feed,
                    enabled=self._enabled,
                    initial_opening_mm=opening if math.isfinite(opening) else 70.0,
                )
                checkpoint_id = str(policy.spec.checkpoint_id)
                episode_index = None
                if request.record:
                    episode_index = rt._start_recording_locked(
                        request.task,
                        f"policy:{checkpoint_id}",
                        {
                            "checkpoint_id": checkpoint_id,
                            "schedule": request.schedule,
                            "arbiter": request.arbiter,
                            "started_by": operator,
                        },
                        "policy_arbiter" if request.arbiter else "policy",
                    )
                rt._scene_used = True
                rig.switch.use(controller)
                thread.start()
                self._rollout = _Rollout(
                    request, checkpoint_id, controller, thread, rig, time.time(), episode_index
                )
        return self.status()

    def _check_station(self) -> None:
        rt = self._rt
        if rt._rig is None:
            raise RuntimeConflict("the station is not running")
        if rt._estopped:
            raise RuntimeConflict("the station is emergency-stopped; re-arm it first")
        if not rt._armed:
            raise RuntimeConflict("arm the station first")
        if rt._scripted is not None:
            raise RuntimeConflict("the scripted operator is running")
        if rt._recording is not None:
            raise RuntimeConflict("a recording is open; stop or discard it first")

    def _enabled(self) -> bool:
        rt = self._rt
        return bool(rt._armed and not rt._estopped)

    def stop(self, reason: str = "stopped by the operator", save: bool = True) -> dict[str, Any]:
        with self._lock:
            rollout = self._rollout
            if rollout is None:
                raise RuntimeConflict("no rollout is running")
            self._finish(rollout, reason, save)
        return self.status()

    def _finish(self, rollout: _Rollout, reason: str, save: bool) -> None:
        rollout.thread.stop(timeout_s=10.0)
        close = getattr(rollout.thread.runner.policy, "close", None)
        if callable(close):  # a policy server process
            try:
                close()
            except Exception as exc:
                log.error("closing the policy failed: %s", exc)
        rt = self._rt
        summary: dict[str, Any] | None = None
        saved = None
        with rt._lock:
            rig = rollout.rig
            st = rig.station
            state = st.follower.read_state()
            # Back to the station's reflex controller, from where the fingers are; the leader goes
            # where the follower is so nothing jumps when the operator's teleoperation resumes.
            rig.controller.reset(state.gripper_opening_mm)
            rig.switch.use(None)
            if st.simulated("leader"):  # a real leader stays where the operator holds it
                st.leader.set_pose(
                    leader_for(rt.config.station.teleop, state.joints_rad),
                    gripper_pct_for(rt.config.station.teleop, state.gripper_opening_mm),
                )
            if (
                rt._recording is not None
                and rollout.episode_index is not None
                and rt._recording["episode_index"] == rollout.episode_index
            ):
                if save and rt._recording["frames"] > 0:
                    saved = rt._begin_save_locked()  # waited for below, without the runtime lock
                else:
                    rt._discard_locked()
        if saved is not None:
            try:
                summary = saved.result()
            except Exception as exc:  # reported in the status, never a hang
                log.error("saving the rollout episode failed: %s", exc)
                rt._errors.append(f"saving the rollout episode failed: {exc}")
        memory = rollout.controller.memory
        stats = rollout.thread.stats()
        self._last = {
            "checkpoint_id": rollout.checkpoint_id,
            "reason": reason,
            "phase": memory.phase.value,
            "fault": memory.fault,
            "actions": stats.actions,
            "queries": stats.queries,
            "episode": summary,
            "duration_s": round(time.time() - rollout.started_wall_s, 3),
        }
        self._rollout = None

    def status(self) -> dict[str, Any]:
        rollout = self._rollout
        if rollout is None:
            return {"active": False, "last": self._last}
        stats = rollout.thread.stats()
        out = rollout.controller.last
        memory = rollout.controller.memory
        req = rollout.request
        return _finite(
            {
                "active": True,
                "checkpoint_id": rollout.checkpoint_id,
                "mode": "policy_arbiter" if req.arbiter else "policy",
                "schedule": req.schedule,
                "rate_target_hz": schedule_for(req.schedule).rate_hz,
                "episode_index": rollout.episode_index,
                "phase": memory.phase.value,
                "fault": memory.fault,
                "policy": {
                    "rate_hz": stats.rate_hz,
                    "actions": stats.actions,
                    "queries": stats.queries,
                    "last_inference_ms": 1e3 * stats.last_inference_s,
                    "mean_inference_ms": 1e3 * stats.mean_inference_s,
                    "error": stats.error,
                },
                "arbiter": {
                    "authority": memory.authority,
                    "branch": memory.branch or None,
                    "reflex_active": memory.arbiter.reflex_active,
                    "suppressed": memory.arbiter.suppressed,
                    "open_count": memory.arbiter.open_count,
                    "reflex_state": None if out is None else out.state,
                },
                "gripper_command_mm": memory.command_mm,
                "policy_gripper_mm": memory.policy_gripper_mm,
                "refused": {"gripper": memory.refused, "arm": rollout.rig.arm_refused},
                "elapsed_s": time.time() - rollout.started_wall_s,
                "last": self._last,
            }
        )

    # --- watcher ------------------------------------------------------------------------------------

    def _watch_main(self) -> None:
        while not self._stop_watch.wait(WATCH_PERIOD_S):
            try:
                self._watch_once()
            except Exception:  # keep watching; the console shows the runtime's errors
                log.exception("deploy watcher failed")

    def _watch_once(self) -> None:
        with self._lock:
            rollout = self._rollout
            if rollout is None:
                return
            rt = self._rt
            if rt._rig is not rollout.rig or rt._rig is None:
                self._finish(rollout, "the scene was rebuilt", save=False)
            elif rt._estopped:
                self._finish(rollout, "emergency stop", save=True)
            elif not rt._armed:
                self._finish(rollout, "disarmed", save=True)

    def close(self) -> None:
        """Stop the watcher and any rollout (before the runtime stops)."""
        self._stop_watch.set()
        self._watch.join(2.0)
        with self._lock:
            if self._rollout is not None:
                self._finish(self._rollout, "server stopping", save=True)


def _finite(value: Any) -> Any:
    """JSON-safe: NaN/inf → None, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value
