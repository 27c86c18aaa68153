"""The live station: devices, tactile pipeline, 25 Hz control loop, teleoperation and the recorder.

``StationRuntime`` owns everything that moves the robot; the web server only calls its methods and
reads what it publishes. Threads (none of them does web I/O):

* ``sim-world`` (simulated station only): ``RealtimeDriver`` advances the world with the wall clock;
* ``tactile-left`` / ``tactile-right``: ``SensorWorker``s turn every tactile frame into metrics;
* ``reflex-loop``: the ``ControlLoop`` at 25 Hz on the station clock (the loop thread only reads
  latest values and commands the gripper; it never waits on a consumer);
* ``station-teleop`` at the dataset rate (30 Hz): the scripted operator or the browser's virtual
  leader moves the leader, teleoperation maps it onto the follower arm, and while recording one
  dataset frame is handed to the writer (``add_frame`` never blocks; a refusal is counted).

State changes (mode, arm, e-stop, recording, scene) are serialized by one lock and refused with
``RuntimeConflict`` (HTTP 409) when they do not fit the current state, with the reason.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from controller.config_loader import require, to_mapping, validate_tree
from controller.hardware.interfaces import DeviceError, FollowerState
from controller.loop import ControlLoop, LoopConfig, StepRecord
from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds
from controller.ring import Subscription
from controller.sim.cup import CUPS
from controller.sim.episode import operator_view
from controller.sim.operators import OperatorConfig, ScriptedOperator
from controller.sim.outcome import judge_outcome
from controller.sim.scenario import sample_scenario
from controller.sim.station import RealtimeDriver, SimStation, StationHardware
from controller.sim.world import CupMode
from controller.station_config import StationConfig
from controller.tactile import (
    DualTactilePipeline,
    SensorWorker,
    TactileConfig,
    TactileProcessor,
    calibrate,
)
from controller.teleop import Teleoperation, gripper_pct_for, leader_for
from controller.types import ControlMode, Frame, GripperCommand, GripperState, OperatorIntent, TactileMetrics

log = logging.getLogger("reflex_station.runtime")

STREAM_NAMES = ("front", "wrist", "tactile_left", "tactile_right", "tactile_diff")
"""Image streams the runtime offers (``tactile_diff``: both sensors' |d| against their baselines)."""


class RuntimeConflict(RuntimeError):
    """The request does not fit the station's current state (HTTP 409); the message says why."""


class OnStop(StrEnum):
    SAVE = "save"
    DISCARD = "discard"


@dataclass(frozen=True, slots=True)
class RuntimeConfig:
    """How the server runs the station.

    ``data_dir`` holds the dataset (``datasets/<dataset_name>``), the index (``index.sqlite``) and the
    user file; ``on_stop`` decides what happens to an episode still recording when the server stops;
    ``teleop_hz`` is the operator/teleop/recording rate (the dataset fps); ``sim_rate`` scales
    simulated against wall time (1.0 = real time).
    """

    data_dir: Path = Path("station-data")
    station: StationConfig = field(default_factory=StationConfig)
    reflex: ReflexConfig = field(default_factory=ReflexConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    dataset_name: str = "station"
    on_stop: OnStop = OnStop.SAVE
    teleop_hz: int = 30
    sim_rate: float = 1.0
    settle_after_s: float = 0.6
    """Scripted runs: wait this long after the operator finishes before auto-saving (cup lands)."""
    index_url: str | None = None
    """Episode index URL (default ``sqlite:///<data_dir>/index.sqlite``)."""

    def validate(self) -> None:
        require(1 <= self.teleop_hz <= 120, "teleop_hz", "must be 1..120 Hz")
        require(0.1 <= self.sim_rate <= 4.0, "sim_rate", "must be 0.1..4")
        require(
            bool(self.dataset_name.strip()) and "/" not in self.dataset_name,
            "dataset_name",
            "must be a non-empty name without '/'",
        )
        require(self.settle_after_s >= 0, "settle_after_s", "must be >= 0")


@dataclass(frozen=True, slots=True)
class RecordingInfo:
    episode_index: int
    task: str
    mode: str
    started_wall_s: float
    frames: int
    refused: int
    skipped: int
    """Frames not offered because a camera had no frame yet."""


class _Rig:
    """One simulated scene with its calibrated tactile pipeline, controller and control loop."""

    def __init__(
        self,
        cfg: RuntimeConfig,
        seed: int,
        object_name: str,
        disturbance: bool,
        mode: ControlMode,
        on_tick: Callable[[], None],
        hardware: StationHardware,
        log_path: Path | None = None,
    ) -> None:
        """``hardware``: the simulated sensors, shared by every scene of the session (building them
        costs about a second; a scene reset should not)."""
        self.seed, self.object_name, self.disturbance = seed, object_name, disturbance
        self.scenario = sample_scenario(seed, object_name, disturbance)
        self.station = SimStation(cfg.station, self.scenario, seed=seed, hardware=hardware)
        st = self.station
        for mount in ("front", "wrist"):  # now, not on the first video frame (maybe mid-grasp)
            st.hardware.scene(mount, self.scenario.cup)
        st.connect_all()
        st.follower.enable()
        st.follower.command_gripper(cfg.station.gripper_limits.opening_max_mm, cfg.reflex.effort_nm)
        left_cal, right_cal = self._calibrate(cfg.tactile)
        self.thresholds = ReflexThresholds.from_noise(cfg.reflex, left_cal.noise, right_cal.noise)
        self.processors = (TactileProcessor(left_cal, cfg.tactile), TactileProcessor(right_cal, cfg.tactile))
        # A separate processor instance per worker: TactileProcessor keeps per-stream flow state.
        self.pipeline = DualTactilePipeline(
            SensorWorker(st.tactile_left, TactileProcessor(left_cal, cfg.tactile), "left",
                         catch_up_processor=TactileProcessor(left_cal, cfg.tactile)),
            SensorWorker(st.tactile_right, TactileProcessor(right_cal, cfg.tactile), "right",
                         catch_up_processor=TactileProcessor(right_cal, cfg.tactile)),
        )
        initial = st.follower.read_state()
        self.teleop = Teleoperation(cfg.station.teleop, cfg.station.joint_limits, mode, initial)
        self.controller = ReflexController(
            cfg.reflex, self.thresholds, initial_opening_mm=initial.gripper_opening_mm
        )
        self.driver = RealtimeDriver(st, rate=cfg.sim_rate)
        rate = cfg.sim_rate
        self.actuation_refused = 0
        self._rearm = False
        self._on_tick = on_tick
        self.loop = ControlLoop(
            LoopConfig(period_s=cfg.reflex.period_s, realtime=False, spin_s=0.0, log_path=log_path),
            self.controller,
            # Half the staleness horizon: a frame period (33 ms) plus a worker delay of up to ~7 ms
            # passes; beyond that the loop processes the waiting frame itself (acquisition module).
            tactile=self.pipeline.fresh_provider(st.clock, 0.5 * cfg.reflex.stale_after_s),
            intent=self._intent,
            gripper=self._gripper,
            actuate=self._actuate,
            clock=st.clock,
            sleep=lambda s: time.sleep(s / rate),
        )  # the loop sleeps station seconds; the driver scales
        # The virtual leader starts where the follower is, so arming never makes the arm jump.
        st.leader.set_pose(
            leader_for(cfg.station.teleop, initial.joints_rad),
            gripper_pct_for(cfg.station.teleop, initial.gripper_opening_mm),
        )

    def _calibrate(self, tactile: TactileConfig):
        # Before the wall-clock driver starts: step the world faster than real time with the fingers
        # open, collecting distinct frames exactly as the headless runner does.
        st, needed = self.station, tactile.calibration_frames
        frames: dict[str, list[Frame]] = {"left": [], "right": []}
        sensors = {"left": st.tactile_left, "right": st.tactile_right}
        t = st.now_s
        while min(len(v) for v in frames.values()) < needed:
            t += 1.0 / 60.0
            if t > 10.0:
                raise DeviceError("tactile", "calibration: not enough tactile frames within 10 s")
            st.advance_to(t)
            for side, sensor in sensors.items():
                last = frames[side][-1].seq if frames[side] else -1
                frames[side].extend(sensor.frames_after(last))
        return (
            calibrate(frames["left"][:needed], tactile, "left"),
            calibrate(frames["right"][:needed], tactile, "right"),
        )

    # --- control-loop providers (loop thread: no I/O, no waiting) --------------------------------------

    def _intent(self) -> OperatorIntent:
        intent = self.teleop.intent()
        if self._rearm:
            self._rearm = False
            intent = dataclasses.replace(intent, rearm=True)
        return intent

    def _gripper(self) -> GripperState:
        s = self.station.follower.read_state()
        return GripperState(s.gripper_opening_mm, s.gripper_effort_nm, s.t_s)

    def _actuate(self, cmd: GripperCommand) -> None:
        self._on_tick()
        try:
            self.station.follower.command_gripper(cmd.position_mm, cmd.effort_nm)
        except DeviceError:
            # Disarmed or e-stopped: the follower refuses; the loop must keep running (and show it).
            self.actuation_refused += 1

    def request_rearm(self) -> None:
        self._rearm = True

    def start(self) -> None:
        self.driver.start()
        self.pipeline.start()
        self.loop.start()

    def stop(self) -> None:
        try:
            self.loop.stop()
        finally:
            self.pipeline.stop()
            self.driver.stop()


class StationRuntime:
    """The station as the server sees it; every public method is thread-safe."""

    def __init__(
        self,
        config: RuntimeConfig | None = None,
        *,
        wall_clock: Callable[[], float] = time.time,
        writer_factory: Callable[[Path], Any] | None = None,
    ) -> None:
        self.config = config or RuntimeConfig()
        validate_tree(self.config)
        if not self.config.station.devices.all_sim:
            raise DeviceError(
                "station",
                "this build drives the simulated station only; set every [devices] backend to 'sim'",
            )
        self._wall = wall_clock
        self._writer_factory = writer_factory
        self._lock = threading.RLock()
        self._rig: _Rig | None = None
        self._generation = 0
        self._mode = ControlMode.REFLEX
        self._armed = False
        self._estopped = False
        self._scripted: ScriptedOperator | None = None
        self._scripted_record = False
        self._scripted_done_at: float | None = None
        self._scripted_runs = 0
        self._last_scripted: dict[str, Any] | None = None
        self._scene_used = False
        self._writer: Any = None
        self._index: Any = None
        self._recording: dict[str, Any] | None = None
        self._pending_frame: dict[str, Any] | None = None
        self._episodes_saved = 0
        self._last_episode: dict[str, Any] | None = None
        self._errors: deque[str] = deque(maxlen=20)
        self._tick_wall: deque[tuple[int, float]] = deque(maxlen=256)
        self._tick_count = 0
        self._teleop_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._started = False
        self._diff_cache: tuple[int, Frame] | None = None
        self._hardware: StationHardware | None = None

    # --- lifecycle ----------------------------------------------------------------------------------

    @property
    def dataset_root(self) -> Path:
        return Path(self.config.data_dir) / "datasets" / self.config.dataset_name

    def start(self) -> None:
        with self._lock:
            if self._started:
                return
            cv2.setNumThreads(1)  # see controller.tactile.acquisition: nested OpenCV threads only contend
            Path(self.config.data_dir).mkdir(parents=True, exist_ok=True)
            self._open_storage()
            sim = self.config.station.sim
            self._rig = self._build_rig(sim.seed, sim.object, sim.disturbance)
            self._rig.start()
            self._stop.clear()
            self._teleop_thread = threading.Thread(
                target=self._teleop_main, name="station-teleop", daemon=True
            )
            self._teleop_thread.start()
            self._started = True

    def stop(self) -> None:
        """Save or discard the open episode (``on_stop``), open the gripper, close devices and storage."""
        with self._lock:
            if not self._started:
                return
            self._started = False
            self._stop.set()
        if self._teleop_thread is not None:
            self._teleop_thread.join(5.0)
        with self._lock:
            if self._recording is not None:
                try:
                    if self.config.on_stop is OnStop.SAVE and self._recording["frames"] > 0:
                        self._save_locked()
                    else:
                        self._discard_locked()
                except Exception as exc:  # shutting down: report, never hang
                    log.error("could not finish the open episode at shutdown: %s", exc)
            self._scripted = None
            rig, self._rig = self._rig, None
        if rig is not None:
            self._release_and_close(rig)
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._index is not None:
            self._index.close()
            self._index = None

    def _release_and_close(self, rig: _Rig) -> None:
        st = rig.station
        try:
            if not st.follower.connected:
                return
            state = st.follower.read_state()
            if state.enabled and not state.estopped:
                # Hand the gripper back open at the reflex's effort limit; the loop is stopped first so
                # nothing re-closes it.
                rig.loop.stop()
                st.follower.command_gripper(self.config.reflex.open_position_mm, self.config.reflex.effort_nm)
                deadline = time.monotonic() + 1.0
                while (
                    time.monotonic() < deadline
                    and st.follower.read_state().gripper_opening_mm
                    < self.config.reflex.open_position_mm - 2.0
                ):
                    time.sleep(0.02)
        except Exception as exc:
            log.error("gripper release at shutdown failed: %s", exc)
        finally:
            rig.stop()
            st.close_all()

    def _open_storage(self) -> None:
        from storage.features import reflex_state_names, station_features
        from storage.index import default_url, open_index
        from storage.writer import DatasetWriter

        sim = self.config.station.sim
        image = (sim.front_camera.height, sim.front_camera.width, 3)
        tactile = (sim.tactile_left.renderer.height, sim.tactile_left.renderer.width, 3)
        if self._writer_factory is not None:
            self._writer = self._writer_factory(self.dataset_root)
        else:
            from storage.recovery import recover_dataset

            self.dataset_root.parent.mkdir(parents=True, exist_ok=True)
            recover_dataset(self.dataset_root)  # an episode a crash or kill left in staging
            self._writer = DatasetWriter(
                self.dataset_root,
                station_features(True, image, tactile),
                fps=self.config.teleop_hz,
                enums={"reflex.state": list(reflex_state_names())},
            )
        self._index = open_index(self.config.index_url or default_url(Path(self.config.data_dir)))
        if self._writer_factory is None:
            from storage.recovery import sync_index

            sync_index(self._index, self.dataset_root)  # saved (or recovered) but never indexed

    def _build_rig(self, seed: int, object_name: str, disturbance: bool) -> _Rig:
        self._generation += 1
        self._scene_used = False
        self._diff_cache = None
        if self._hardware is None:
            self._hardware = StationHardware(self.config.station)
        log_path = None
        if self._writer_factory is None:  # the loop's step log, copied beside each saved episode
            from storage.steplogs import session_log_path

            log_path = session_log_path(self.dataset_root, self._generation)
            log_path.parent.mkdir(parents=True, exist_ok=True)
        return _Rig(self.config, seed, object_name, disturbance, self._mode, self._note_tick, self._hardware,
                    log_path)

    def _note_tick(self) -> None:
        # Called on the loop thread inside each tick: one deque append, no I/O.
        self._tick_wall.append((self._tick_count, self._wall()))
        self._tick_count += 1

    # --- observation --------------------------------------------------------------------------------

    @property
    def generation(self) -> int:
        """Changes whenever the scene (and so the control loop) is rebuilt."""
        return self._generation

    def _rig_or_conflict(self) -> _Rig:
        rig = self._rig
        if rig is None:
            raise RuntimeConflict("the station is not running")
        return rig

    def subscribe(self) -> tuple[int, Subscription[StepRecord]]:
        with self._lock:
            rig = self._rig_or_conflict()
            return self._generation, rig.loop.subscribe()

    def tick_wall_time(self, generation: int, step: int) -> float | None:
        """Wall-clock time (``time.time()``) at which tick ``step`` of the current loop ran."""
        if generation != self._generation:
            return None
        offset = self._tick_count - (self._rig.loop.steps if self._rig is not None else 0)
        for n, wall in reversed(self._tick_wall):
            if n == step + offset:
                return wall
        return None

    def loop_history(self, last: int) -> list[StepRecord]:
        rig = self._rig
        return [] if rig is None else rig.loop.history(last)

    @property
    def thresholds(self) -> dict[str, float]:
        r = self.config.reflex
        return {
            "onset_fn": r.onset_fn,
            "band_low": r.hold_band_low,
            "band_target": r.hold_target_fn,
            "band_high": r.hold_band_high,
            "relief_fn": r.relief_fn,
            "protect_fn": r.protect_fn,
        }

    def session_state(self) -> dict[str, Any]:
        """Small, cheap snapshot for every telemetry sample and ``/api/status``."""
        with self._lock:
            rig = self._rig
            rec = self._recording
            writer_status = None
            if rec is not None and self._writer is not None:
                writer_status = self._writer.recording_status()
            scripted = self._scripted
            out: dict[str, Any] = {
                "running": rig is not None and self._started,
                "mode": self._mode.value,
                "armed": self._armed,
                "estopped": self._estopped,
                "scripted": None
                if scripted is None
                else {"phase": scripted.phase.value, "record": self._scripted_record},
                "last_scripted": self._last_scripted,
                "scene": None
                if rig is None
                else {
                    "seed": rig.seed,
                    "object": rig.object_name,
                    "disturbance": rig.disturbance,
                    "used": self._scene_used,
                    "cup_mode": rig.station.world.mode.value,
                },
                "episodes_saved": self._episodes_saved,
                "last_episode": self._last_episode,
                "recording": None,
                "errors": list(self._errors),
            }
            if rec is not None:
                out["recording"] = {
                    "episode_index": rec["episode_index"],
                    "task": rec["task"],
                    "mode": rec["mode"],
                    "elapsed_s": self._wall() - rec["started_wall_s"],
                    "frames": rec["frames"],
                    "refused": writer_status.refused_frames if writer_status is not None else 0,
                    "skipped": rec["skipped"],
                }
            if rig is not None:
                stats = rig.loop.stats
                out["loop"] = {
                    "running": rig.loop.running,
                    "overruns": stats.overruns,
                    "ticks": stats.ticks,
                    "error": None if rig.loop.error is None else repr(rig.loop.error),
                    "actuation_refused": rig.actuation_refused,
                }
                out["devices"] = self._devices(rig)
            return out

    def _devices(self, rig: _Rig) -> dict[str, Any]:
        st = rig.station
        devices: dict[str, Any] = {}
        for dev in (st.follower, st.leader, *st.streams):
            devices[dev.name] = {"connected": dev.connected, "backend": "sim"}
        for side, worker in (("tactile_left", rig.pipeline.left), ("tactile_right", rig.pipeline.right)):
            devices[side].update(
                processed=worker.processed_count, errors=worker.error_count, worker_running=worker.running
            )
        devices["sim_world"] = {
            "connected": rig.driver.running,
            "backend": "sim",
            "dropped_s": round(rig.driver.dropped_s, 3),
            "error": None if rig.driver.error is None else repr(rig.driver.error),
        }
        return devices

    def leader_pose(self) -> dict[str, Any]:
        rig = self._rig_or_conflict()
        s = rig.station.leader.read_state()
        return {"joints_rad": list(s.joints_rad), "gripper_pct": s.gripper_pct}

    def arm_pose(self) -> dict[str, Any]:
        rig = self._rig_or_conflict()
        snap = rig.station.world.snapshot()
        return {
            "joints_rad": list(snap.joints_rad),
            "opening_mm": snap.opening_mm,
            "tcp_m": list(snap.tcp_m),
            "cup_bottom_m": list(snap.cup_bottom_m),
            "cup_axis": list(snap.cup_axis),
            "cup_mode": snap.cup_mode.value,
            "dent_visible": snap.dent_visible,
            "cup": {
                "height_m": rig.scenario.cup.height_m,
                "top_diameter_m": rig.scenario.cup.top_diameter_m,
                "bottom_diameter_m": rig.scenario.cup.bottom_diameter_m,
            },
            "place_target_m": list(snap.place_target_m),
        }

    def latest_frame(self, name: str) -> Frame | None:
        """Newest image of stream ``name`` (``STREAM_NAMES``); read by the encoder threads."""
        rig = self._rig
        if rig is None:
            return None
        st = rig.station
        try:
            if name == "front":
                return st.front_camera.latest_frame()
            if name == "wrist":
                return st.wrist_camera.latest_frame()
            if name == "tactile_left":
                return st.tactile_left.latest_frame()
            if name == "tactile_right":
                return st.tactile_right.latest_frame()
            if name == "tactile_diff":
                return self._difference_frame(rig)
        except DeviceError:
            return None
        raise KeyError(name)

    def _difference_frame(self, rig: _Rig) -> Frame | None:
        left, right = rig.station.tactile_left.latest_frame(), rig.station.tactile_right.latest_frame()
        if left is None or right is None:
            return None
        # Rebuilt once per left frame (30 fps), not on every frame of either side (60 fps): the view
        # updates at a sensor's rate and the encoder does half the work.
        key = left.seq
        cached = self._diff_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        # |d| against each sensor's calibrated baseline, amplified so a light touch is visible.
        views = []
        for proc, frame in zip(rig.processors, (left, right), strict=True):
            diff = proc.difference(frame.image)
            views.append(cv2.applyColorMap(cv2.convertScaleAbs(diff, alpha=4.0), cv2.COLORMAP_INFERNO))
        # Side by side (left | right) and letterboxed to 4:3, so scaling to 640x480 keeps the aspect.
        pair = np.hstack(views)
        pad = max(0, (pair.shape[1] * 3 // 4 - pair.shape[0]) // 2)
        image = cv2.copyMakeBorder(pair, pad, pad, 0, 0, cv2.BORDER_CONSTANT, value=(0, 0, 0))
        out = Frame(image=image, seq=left.seq, t_host_s=max(left.t_host_s, right.t_host_s))
        self._diff_cache = (key, out)
        return out

    # --- session ------------------------------------------------------------------------------------

    def set_mode(self, mode: ControlMode) -> None:
        with self._lock:
            rig = self._rig_or_conflict()
            if self._recording is not None:
                raise RuntimeConflict(
                    "cannot switch the mode while recording: an episode has one collection mode"
                )
            if self._scripted is not None:
                raise RuntimeConflict("cannot switch the mode while the scripted operator runs")
            self._mode = mode
            rig.teleop.set_mode(mode)

    def arm(self) -> None:
        """Enable the follower (also after an e-stop) and let the leader drive it."""
        with self._lock:
            rig = self._rig_or_conflict()
            st = rig.station
            state = st.follower.read_state()
            # Start the leader where the follower is so the arm does not jump on enable.
            st.leader.set_pose(
                leader_for(self.config.station.teleop, state.joints_rad),
                gripper_pct_for(self.config.station.teleop, state.gripper_opening_mm),
            )
            st.follower.enable()
            rig.request_rearm()
            self._armed = True
            self._estopped = False

    def disarm(self) -> None:
        with self._lock:
            self._rig_or_conflict()
            if self._scripted is not None:
                self._stop_scripted("disarmed")
            self._armed = False

    def emergency_stop(self) -> None:
        """Latched stop of all motion; always accepted. ``arm()`` resumes."""
        with self._lock:
            rig = self._rig_or_conflict()
            if self._scripted is not None:
                self._stop_scripted("emergency stop")
            self._armed = False
            self._estopped = True
            rig.station.follower.emergency_stop()

    def press_gripper(self, close: bool, steps: int) -> None:
        with self._lock:
            rig = self._rig_or_conflict()
            if self._mode is not ControlMode.MANUAL:
                raise RuntimeConflict(
                    "gripper buttons work in manual mode only (the reflex owns the gripper)"
                )
            if not self._armed:
                raise RuntimeConflict("the robot is not armed")
            if self._scripted is not None:
                raise RuntimeConflict("the scripted operator is using the buttons")
            if close:
                rig.teleop.buttons.press_close(steps)
            else:
                rig.teleop.buttons.press_open(steps)

    def set_leader(self, joints_rad: list[float], gripper_pct: float) -> None:
        with self._lock:
            rig = self._rig_or_conflict()
            if self._scripted is not None:
                raise RuntimeConflict("the scripted operator is driving the leader")
            if len(joints_rad) != 5:
                raise ValueError("joints_rad needs 5 values (the SO101 arm joints)")
            rig.station.leader.set_pose(joints_rad, gripper_pct)

    # --- scene --------------------------------------------------------------------------------------

    def reset_scene(
        self, seed: int | None = None, object_name: str | None = None, disturbance: bool | None = None
    ) -> None:
        with self._lock:
            rig = self._rig_or_conflict()
            if self._recording is not None:
                raise RuntimeConflict("stop or discard the recording before resetting the scene")
            if self._scripted is not None:
                raise RuntimeConflict("the scripted operator is running")
            if object_name is not None and object_name not in CUPS:
                raise ValueError(f"unknown object {object_name!r} (known: {', '.join(sorted(CUPS))})")
            self._reset_locked(
                rig.seed + 1 if seed is None else seed,
                rig.object_name if object_name is None else object_name,
                rig.disturbance if disturbance is None else disturbance,
            )

    def _reset_locked(self, seed: int, object_name: str, disturbance: bool) -> None:
        old = self._rig
        self._rig = None
        if old is not None:
            old.stop()
            old.station.close_all()
        rig = self._build_rig(seed, object_name, disturbance)
        rig.start()
        self._rig = rig
        self._armed = False
        self._estopped = False

    def run_scripted(self, record: bool, task: str, operator: str = "scripted") -> None:
        """Run the scripted operator for one episode in the current mode (fresh scene if used)."""
        with self._lock:
            rig = self._rig_or_conflict()
            if self._scripted is not None:
                raise RuntimeConflict("the scripted operator is already running")
            if record and self._recording is not None:
                raise RuntimeConflict("a recording is already open; stop it, or run without record")
            if self._scene_used or rig.station.world.mode is not CupMode.ON_TABLE:
                if self._recording is not None:
                    raise RuntimeConflict("the scene was used; stop the recording and reset the scene")
                self._reset_locked(rig.seed + 1, rig.object_name, rig.disturbance)
                rig = self._rig
                assert rig is not None
            self.arm()
            state = rig.station.follower.read_state()
            rng = np.random.default_rng(
                [rig.seed, 0x0FE7, 1 if self._mode is ControlMode.MANUAL else 0, self._scripted_runs]
            )
            self._scripted = ScriptedOperator(
                rig.scenario,
                self._mode,
                self.config.station.teleop,
                self.config.station.joint_limits,
                tuple(state.joints_rad),
                rng,
                self.config.operator,
            )
            self._scripted_runs += 1
            self._scripted_record = record
            self._scripted_done_at = None
            self._scene_used = True
            if record:
                self._start_recording_locked(task, operator, {"scripted": True})

    def _stop_scripted(self, reason: str) -> None:
        op = self._scripted
        self._scripted = None
        if op is not None:
            self._last_scripted = {"finished": False, "reason": reason, "phase": op.phase.value}
        if self._scripted_record and self._recording is not None:
            self._discard_locked()
        self._scripted_record = False

    # --- recording ----------------------------------------------------------------------------------

    def start_recording(self, task: str, operator: str = "", extra: dict[str, Any] | None = None) -> int:
        with self._lock:
            self._rig_or_conflict()
            if self._recording is not None:
                raise RuntimeConflict(f"episode {self._recording['episode_index']} is already recording")
            return self._start_recording_locked(task, operator, extra or {})

    def _start_recording_locked(self, task: str, operator: str, extra: dict[str, Any]) -> int:
        from storage.metadata import CollectionMode, EpisodeMetadata

        rig = self._rig
        assert rig is not None
        if not task.strip():
            raise ValueError("task must not be empty")
        condition = "disturbance" if rig.disturbance else "nominal"
        meta = EpisodeMetadata(
            collection_mode=CollectionMode(self._mode.value),
            operator=operator,
            object_name=rig.object_name,
            condition=condition,
            seed=rig.seed,
            station_config=to_mapping(self.config.station),
            extra=dict(extra),
        )
        index = self._writer.start_episode(task, meta)
        self._recording = {
            "episode_index": index,
            "task": task,
            "mode": self._mode.value,
            "started_wall_s": self._wall(),
            "frames": 0,
            "skipped": 0,
            "fn_min": [],
            "operator": operator,
            "object": rig.object_name,
            "condition": condition,
            "seed": rig.seed,
        }
        self._pending_frame = None
        return index

    def stop_recording(self) -> dict[str, Any]:
        """Stop and save the open episode; returns its summary."""
        with self._lock:
            if self._recording is None:
                raise RuntimeConflict("nothing is being recorded")
            if self._scripted is not None and self._scripted_record:
                self._scripted = None
                self._last_scripted = {"finished": False, "reason": "stopped by the operator"}
                self._scripted_record = False
            if self._recording["frames"] == 0:
                self._discard_locked()
                raise RuntimeConflict("the episode had no frames yet and was discarded")
            return self._save_locked()

    def discard_recording(self) -> None:
        with self._lock:
            if self._recording is None:
                raise RuntimeConflict("nothing is being recorded")
            if self._scripted is not None and self._scripted_record:
                self._stop_scripted("recording discarded")
                return
            self._discard_locked()

    def _discard_locked(self) -> None:
        self._recording = None
        self._pending_frame = None
        self._writer.discard_episode()

    def _save_locked(self) -> dict[str, Any]:
        rec = self._recording
        assert rec is not None
        if self._pending_frame is not None:
            self._offer(self._pending_frame)
            self._pending_frame = None
        self._recording = None
        rig = self._rig
        suggested: dict[str, Any] = {}
        if rig is not None:
            outcome = judge_outcome(rig.station.world)
            suggested = {
                "suggested_outcome": outcome.label.value,
                "suggested_deformation": outcome.deformed,
                "outcome_reasons": list(outcome.reasons),
            }
        log_src = rig.loop.log_path if rig is not None else None
        step_log = None
        if log_src is not None:
            from storage.steplogs import episode_log_name

            step_log = episode_log_name(rec["episode_index"])
        report = self._writer.save_episode(
            extra_metadata=None if step_log is None else {"step_log": step_log})
        if log_src is not None and step_log is not None:
            try:
                from storage.steplogs import copy_complete_rows

                copy_complete_rows(log_src, self.dataset_root / step_log)
            except OSError as exc:  # the episode is saved; only its timing log is missing
                self._errors.append(f"step log of episode {rec['episode_index']} not kept: {exc}")
        summary = {
            "episode_index": rec["episode_index"],
            "task": rec["task"],
            "mode": rec["mode"],
            "frames": report.length,
            "duration_s": report.duration_s,
            "dropped_frames": report.refused_frames,
            "camera_frames_skipped": report.dropped_camera_frames,
            "skipped_frames": rec["skipped"],
            **suggested,
        }
        try:
            self._index_episode(rec, summary)
        except Exception as exc:  # the episode is durable on disk; `reindex` can repair the index
            self._errors.append(f"indexing episode {rec['episode_index']} failed: {exc}")
            log.error("indexing episode %s failed: %s", rec["episode_index"], exc)
        self._episodes_saved += 1
        self._last_episode = summary
        return summary

    def _index_episode(self, rec: dict[str, Any], summary: dict[str, Any]) -> None:
        from storage.episode_recorder import index_saved_episode

        meta = {key: rec[key] for key in ("mode", "operator", "object", "condition", "seed")}
        if "suggested_outcome" in summary:
            meta["suggested_outcome"] = summary["suggested_outcome"]
            meta["suggested_deformation"] = summary["suggested_deformation"]
        index_saved_episode(self._index, self.dataset_root, rec["episode_index"], summary["frames"],
                            rec["task"], meta, rec["fn_min"], summary["dropped_frames"])

    def episodes(self) -> list[dict[str, Any]]:
        from sqlalchemy import select

        from storage.index.models import Dataset, Episode

        with self._index.session() as session:
            rows = session.execute(
                select(Episode, Dataset.name)
                .join(Dataset)
                .order_by(Episode.created_at.desc(), Episode.id.desc())
            ).all()
            return [_episode_dict(ep, name) for ep, name in rows]

    def episode(self, episode_id: int) -> dict[str, Any] | None:
        from sqlalchemy import select

        from storage.index.models import Dataset, Episode

        with self._index.session() as session:
            row = session.execute(
                select(Episode, Dataset.name).join(Dataset).where(Episode.id == episode_id)
            ).first()
            if row is None:
                return None
            ep, name = row
            out = _episode_dict(ep, name)
            out["extra"] = dict(ep.extra or {})
            out["labels"] = [
                {"annotator_id": lb.annotator_id, "label": lb.label, "deformation": lb.deformation}
                for lb in ep.labels
            ]
            return out

    # --- the 30 Hz operator / teleop / recording thread ---------------------------------------------

    def _teleop_main(self) -> None:
        period = 1.0 / self.config.teleop_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._teleop_tick()
            except Exception as exc:  # never let the thread die silently; show it in the console
                self._errors.append(f"teleop: {type(exc).__name__}: {exc}")
                log.exception("teleop tick failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell far behind: skip ahead instead of bursting
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    def _teleop_tick(self) -> None:
        with self._lock:
            rig = self._rig
            if rig is None:
                return
            st = rig.station
            follower = st.follower
            state = follower.read_state()
            record = rig.loop.latest()
            op = self._scripted
            if op is not None:
                view = operator_view(st, state, record)
                joints, pct = op.update(view, rig.teleop.buttons)
                if op.place_started:
                    st.world.start_disturbance()
                st.leader.set_pose(joints, pct)
                if op.done:
                    if self._scripted_done_at is None:
                        self._scripted_done_at = st.now_s
                    elif st.now_s - self._scripted_done_at >= self.config.settle_after_s:
                        self._finish_scripted()
            leader = st.leader.read_state()
            target = rig.teleop.target(leader)
            if self._armed and state.enabled and not state.estopped:
                try:
                    follower.command_joints(target.joints_rad)
                except DeviceError as exc:
                    self._errors.append(str(exc))
            if self._recording is not None:
                self._record_frame(rig, state, leader, record, target.leader_gripper_mm)

    def _finish_scripted(self) -> None:
        op = self._scripted
        self._scripted = None
        outcome = judge_outcome(self._rig.station.world) if self._rig is not None else None
        self._last_scripted = {
            "finished": True,
            "phase": op.phase.value if op else "done",
            "outcome": None if outcome is None else outcome.label.value,
        }
        if self._scripted_record and self._recording is not None:
            try:
                self._save_locked()
            except Exception as exc:
                self._errors.append(f"saving the scripted episode failed: {exc}")
        self._scripted_record = False

    def _record_frame(
        self, rig: _Rig, state: FollowerState, leader, record: StepRecord | None, leader_gripper_mm: float
    ) -> None:
        from storage.features import station_frame

        rec = self._recording
        assert rec is not None
        st = rig.station
        cams = {
            "front": st.front_camera.latest_frame(),
            "wrist": st.wrist_camera.latest_frame(),
            "tactile_left": st.tactile_left.latest_frame(),
            "tactile_right": st.tactile_right.latest_frame(),
        }
        if record is None or any(f is None for f in cams.values()):
            rec["skipped"] += 1
            return
        metrics: TactileMetrics = record.metrics
        if not metrics.valid:
            rec["skipped"] += 1
            return
        leader_cmd = [math.degrees(v) for v in leader.joints_rad] + [leader_gripper_mm]
        vector = state.as_vector()
        frame = station_frame(
            state=vector,
            action=vector,
            leader_command=leader_cmd,
            metrics=metrics,
            reflex_state=record.state,
            cameras=cams,
            t_s=st.now_s,
        )
        if self._pending_frame is not None:
            # The action is realized: the follower state one frame later (as the headless runner).
            self._pending_frame["action"] = np.asarray(vector, dtype=np.float32)
            self._offer(self._pending_frame)
        self._pending_frame = frame

    def _offer(self, frame: dict[str, Any]) -> None:
        rec = self._recording
        result = self._writer.add_frame(frame)
        if rec is not None and result.accepted:
            rec["frames"] += 1
            rec["fn_min"].append(float(frame["tactile.fn_min"][0]))


def _episode_dict(ep: Any, dataset_name: str) -> dict[str, Any]:
    return {
        "id": ep.id,
        "dataset": dataset_name,
        "episode_index": ep.episode_index,
        "mode": ep.mode,
        "operator": ep.operator,
        "object": ep.object,
        "condition": ep.condition,
        "seed": ep.seed,
        "task": ep.task,
        "length_frames": ep.length_frames,
        "duration_s": ep.duration_s,
        "suggested_outcome": ep.suggested_outcome,
        "status": ep.status,
        "dropped_frames": ep.dropped_frames,
        "cq_frames": ep.cq_frames,
        "teacher_near_frames": ep.teacher_near_frames,
        "created_at": ep.created_at.isoformat() if ep.created_at else None,
    }
