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

Split by job: ``server.runtime_config`` (configuration and errors), ``server.rig`` (one scene's
devices, tactile pipeline, controller and loop), ``server.recording`` (recording and the episode
index, a mixin of ``StationRuntime``); this module keeps the lifecycle, observation, session, scene
and the teleop thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from controller.assembly import DEVICE_NAMES, CaptureFactories
from controller.config_loader import validate_tree
from controller.hardware.interfaces import DeviceError
from controller.loop import StepRecord
from controller.ring import Subscription
from controller.sim.cup import CUPS
from controller.sim.episode import operator_view
from controller.sim.operators import ScriptedOperator
from controller.sim.outcome import judge_outcome
from controller.sim.seeds import Stream, episode_rng
from controller.sim.station import StationHardware
from controller.sim.world import CupMode
from controller.teleop import gripper_pct_for, leader_for
from controller.types import ControlMode, Frame
from server.recording import RecordingMixin
from server.rig import _Rig, check_leader_matches, recorded_image_shapes
from server.runtime_config import OnStop, RecordingInfo, RuntimeConfig, RuntimeConflict

log = logging.getLogger("reflex_station.runtime")

STREAM_NAMES = ("front", "wrist", "tactile_left", "tactile_right", "tactile_diff")
"""Image streams the runtime offers (``tactile_diff``: both sensors' |d| against their baselines)."""

__all__ = [
    "STREAM_NAMES",
    "OnStop",
    "RecordingInfo",
    "RuntimeConfig",
    "RuntimeConflict",
    "StationRuntime",
]


class StationRuntime(RecordingMixin):
    """The station as the server sees it; every public method is thread-safe."""

    def __init__(
        self,
        config: RuntimeConfig | None = None,
        *,
        wall_clock: Callable[[], float] = time.time,
        writer_factory: Callable[[Path], Any] | None = None,
        capture_factories: CaptureFactories | None = None,
    ) -> None:
        """``capture_factories``: camera capture replacements by device name (tests, ``doctor``)."""
        self.config = config or RuntimeConfig()
        validate_tree(self.config)
        self._capture_factories = capture_factories
        self._wall = wall_clock
        self._writer_factory = writer_factory
        self._lock = threading.RLock()
        self._rig: _Rig | None = None
        self._generation = 0
        self._mode = ControlMode.REFLEX
        self._armed_flag = False
        self._estopped = False
        # The emergency stop never waits for ``_lock`` (a tick holds it across serial reads and a
        # save); this small lock only orders the stop against arming, and is never held for I/O
        # other than the follower's own stop command.
        self._estop_lock = threading.Lock()
        self._estops = 0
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
        self._clock_samples: deque[tuple[float, float]] = deque(maxlen=240)
        """(wall monotonic s, simulated s) per teleop tick, for the simulator's real-time factor."""
        self._saving: dict[str, Any] | None = None
        self._save_thread: threading.Thread | None = None  # the episode being saved (recording.py)
        self._last_session: dict[str, Any] | None = None

    # --- lifecycle ----------------------------------------------------------------------------------

    @property
    def _armed(self) -> bool:
        return self._armed_flag

    @_armed.setter
    def _armed(self, armed: bool) -> None:
        # Disarmed, the reflex's gripper commands are held too (GripperGuard.frozen): only an armed,
        # authenticated operator's station moves anything.
        self._armed_flag = armed
        rig = self._rig
        if rig is not None:
            rig.gripper.frozen = not armed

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
            # Cached from the start: a status call while a state change holds the lock (an arm
            # blocked on the follower) answers from the cache, so it never waits for that change.
            self._last_session = self._snapshot()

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
        self._join_save()  # a scripted episode's save may still be running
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

        image, tactile = recorded_image_shapes(self.config.station)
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
        self._clock_samples.clear()
        if self._hardware is None:
            self._hardware = StationHardware(self.config.station)
        log_path = None
        if self._writer_factory is None:  # the loop's step log, copied beside each saved episode
            from storage.steplogs import session_log_path

            log_path = session_log_path(self.dataset_root, self._generation)
            log_path.parent.mkdir(parents=True, exist_ok=True)
        return _Rig(self.config, seed, object_name, disturbance, self._mode, self._note_tick, self._hardware,
                    self._capture_factories, log_path)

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
        """Small, cheap snapshot for every telemetry sample and ``/api/status``.

        While a long state change holds the lock (saving an episode takes seconds), the last snapshot
        is returned with the ``saving`` note, so telemetry keeps flowing and the console shows it.
        """
        if not self._lock.acquire(timeout=0.05):
            cached, saving = self._last_session, self._saving
            if cached is not None:
                out = dict(cached, saving=saving, busy=True)
                if saving is not None:
                    out["recording"] = None
                rig = self._rig
                if rig is not None and isinstance(cached.get("devices"), dict):
                    # Faults are latched outside the lock (DeviceFaults is thread-safe): an unplug
                    # must reach the console even while a tick holds the lock on a timing-out read.
                    active = rig.station.faults.active()
                    out["devices"] = {name: dict(entry, fault=active.get(name)) if name in DEVICE_NAMES
                                      else entry for name, entry in cached["devices"].items()}
                return out
            self._lock.acquire()
        try:
            out = self._snapshot()
            self._last_session = out
            return out
        finally:
            self._lock.release()

    def real_time_factor(self, window_s: float = 5.0) -> float | None:
        """Simulated seconds per wall second over the last ``window_s`` (None: not enough samples)."""
        samples = list(self._clock_samples)
        if len(samples) < 2:
            return None
        wall1, sim1 = samples[-1]
        first = next(((w, t) for w, t in samples if wall1 - w <= window_s), samples[0])
        if wall1 - first[0] < 0.5:
            return None
        return (sim1 - first[1]) / (wall1 - first[0])

    def _safety(self, rig: _Rig | None) -> dict[str, Any]:
        """ARMED / DISARMED / E-STOP / FAULT for the console's header, with the reason for a fault."""
        if self._estopped:
            return {"state": "estop", "reason": "emergency stop latched: Arm (re-arm) clears it"}
        reason = None
        if rig is None:
            reason = "the station is not running"
        elif rig.loop.error is not None:
            reason = f"control loop stopped: {rig.loop.error!r}"
        elif not rig.loop.running:
            reason = "control loop not running"
        elif rig.driver is not None and rig.driver.error is not None:
            reason = f"simulator stopped: {rig.driver.error!r}"
        elif rig.station.faults.active():
            reason = f"device fault: {rig.station.faults.summary()}"
        elif not rig.station.follower.connected:
            reason = "follower disconnected"
        else:
            latest = rig.loop.latest()
            if latest is not None and latest.state == "fault":
                faults = [e for e in latest.events if e.startswith("fault")]
                reason = "reflex fault (" + (", ".join(faults) or "latched") + "): Arm (re-arm) clears it"
        if reason is not None:
            return {"state": "fault", "reason": reason}
        return {"state": "armed" if self._armed else "disarmed", "reason": None}

    def _snapshot(self) -> dict[str, Any]:
        with self._lock:  # reentrant: session_state holds it already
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
                    "cup_mode": None if rig.station.world is None else rig.station.world.mode.value,
                },
                "episodes_saved": self._episodes_saved,
                "last_episode": self._last_episode,
                "recording": None,
                "errors": list(self._errors),
                "safety": self._safety(rig),
                "saving": self._saving,
                "busy": False,
                "sim": {
                    "real_time_factor": self.real_time_factor(),
                    "window_s": 5.0,
                    "t_s": None if rig is None else rig.station.now_s,
                },
            }
            if rec is not None:
                out["recording"] = {
                    "episode_index": rec["episode_index"],
                    "task": rec["task"],
                    "mode": rec["mode"],
                    "elapsed_s": self._wall() - rec["started_wall_s"],
                    "wall_elapsed_s": self._wall() - rec["started_wall_s"],
                    "sim_elapsed_s": None if rig is None else rig.station.now_s - rec["started_sim_s"],
                    "recorded_s": rec["frames"] / self.config.teleop_hz,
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
        devices: dict[str, Any] = st.status()
        for side, worker in (("tactile_left", rig.pipeline.left), ("tactile_right", rig.pipeline.right)):
            devices[side].update(
                processed=worker.processed_count, errors=worker.error_count, worker_running=worker.running
            )
        if rig.driver is None:
            return devices
        devices["sim_world"] = {
            "fault": None,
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
        if rig.station.world is None:  # every device real: the follower's joints, no scene
            state = rig.station.follower.read_state()
            return {"joints_rad": list(state.joints_rad), "opening_mm": state.gripper_opening_mm,
                    "tcp_m": None, "cup_bottom_m": None, "cup_axis": None, "cup_mode": None,
                    "dent_visible": None, "cup": None, "place_target_m": None}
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
            faults = st.faults.active()
            if faults:
                raise RuntimeConflict(
                    f"device fault: {st.faults.summary()}; fix it and reconnect before arming"
                )
            state = st.follower.read_state()
            if st.simulated("leader"):
                # Start the leader where the follower is so the arm does not jump on enable.
                st.leader.set_pose(
                    leader_for(self.config.station.teleop, state.joints_rad),
                    gripper_pct_for(self.config.station.teleop, state.gripper_opening_mm),
                )
            else:
                check_leader_matches(rig.teleop, st.leader.read_state(), state)
            estops_before = self._estops
            st.follower.enable()
            with self._estop_lock:
                if self._estops != estops_before:  # a stop came in while arming: it wins
                    st.follower.emergency_stop()
                    raise RuntimeConflict("an emergency stop arrived while arming; the stop stays latched")
                rig.request_rearm()
                self._armed = True
                self._estopped = False

    def disarm(self) -> None:
        with self._lock:
            self._rig_or_conflict()
            if self._scripted is not None:
                self._stop_scripted("disarmed")
            self._armed = False

    def _refuse_if_estopped(self, action: str) -> None:
        if self._estopped:
            raise RuntimeConflict(
                f"cannot {action}: the emergency stop is latched; press Arm (re-arm) to clear it first"
            )

    def emergency_stop(self) -> None:
        """Latched stop of all motion; always accepted, at once. ``arm()`` resumes.

        It does not take the runtime lock: a teleop tick holds that across the devices' reads (a
        timing-out serial read during an unplug) and a save, and a stop must not queue behind them.
        A scripted run is stopped here if the lock is free, else by the next tick."""
        rig = self._rig
        if rig is None:  # none, or a scene reset is building the next one: stop that one
            with self._lock:
                self._latch_stop(self._rig_or_conflict())
        else:
            self._latch_stop(rig)
        if self._lock.acquire(blocking=False):
            try:
                if self._scripted is not None:
                    self._stop_scripted("emergency stop")
            finally:
                self._lock.release()

    def _latch_stop(self, rig: _Rig) -> None:
        with self._estop_lock:
            self._estops += 1
            self._armed = False
            self._estopped = True
            rig.station.follower.emergency_stop()

    def reconnect(self, device: str | None = None) -> dict[str, str]:
        """Reopen ``device`` (default: every faulted one) and clear its fault; the arm stays
        disarmed (arming re-arms the reflex). Returns the faults still active."""
        with self._lock:
            rig = self._rig_or_conflict()
            st = rig.station
            names = [device] if device is not None else list(st.faults.active())
            unknown = [n for n in names if n not in DEVICE_NAMES]
            if unknown:
                raise ValueError(f"unknown device {unknown[0]!r} (known: {', '.join(DEVICE_NAMES)})")
            if self._scripted is not None:
                self._stop_scripted("reconnecting devices")
            self._armed = False
            failed: list[str] = []
            for name in names:
                try:
                    st.reconnect(name)
                except DeviceError as exc:
                    failed.append(str(exc))
            if failed:
                raise RuntimeConflict("reconnect failed: " + "; ".join(failed))
            return st.faults.active()

    def press_gripper(self, close: bool, steps: int) -> None:
        with self._lock:
            rig = self._rig_or_conflict()
            if self._mode is not ControlMode.MANUAL:
                raise RuntimeConflict(
                    "gripper buttons work in manual mode only (the reflex owns the gripper)"
                )
            self._refuse_if_estopped("use the gripper buttons")
            if not self._armed:
                raise RuntimeConflict("the robot is not armed")
            if self._scripted is not None:
                raise RuntimeConflict("the scripted operator is using the buttons")
            if close and rig.station.faults.active():
                raise RuntimeConflict(f"device fault: {rig.station.faults.summary()}; the gripper stays")
            if close:
                rig.teleop.buttons.press_close(steps)
            else:
                rig.teleop.buttons.press_open(steps)

    def set_leader(self, joints_rad: list[float], gripper_pct: float) -> None:
        with self._lock:
            rig = self._rig_or_conflict()
            self._refuse_if_estopped("move the leader")
            if self._scripted is not None:
                raise RuntimeConflict("the scripted operator is driving the leader")
            if not rig.station.simulated("leader"):
                raise RuntimeConflict("the leader is the real SO101; it cannot be set from the console")
            if len(joints_rad) != 5:
                raise ValueError("joints_rad needs 5 values (the SO101 arm joints)")
            rig.station.leader.set_pose(joints_rad, gripper_pct)

    # --- scene --------------------------------------------------------------------------------------

    def reset_scene(
        self, seed: int | None = None, object_name: str | None = None, disturbance: bool | None = None
    ) -> None:
        with self._lock:
            rig = self._rig_or_conflict()
            self._refuse_if_estopped("reset the scene")
            if self._recording is not None:
                raise RuntimeConflict("stop or discard the recording before resetting the scene")
            if self._scripted is not None:
                raise RuntimeConflict("the scripted operator is running")
            if rig.switch.deploying:
                raise RuntimeConflict("a policy rollout is running; stop it first")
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
        if self._estopped:  # a new scene never clears a latched stop; only arm() does
            rig.station.follower.emergency_stop()
        rig.start()
        self._rig = rig
        self._armed = False

    def run_scripted(self, record: bool, task: str, operator: str = "scripted") -> None:
        """Run the scripted operator for one episode in the current mode (fresh scene if used)."""
        with self._lock:
            rig = self._rig_or_conflict()
            self._refuse_if_estopped("run the scripted operator")
            if self._scripted is not None:
                raise RuntimeConflict("the scripted operator is already running")
            if rig.switch.deploying:
                raise RuntimeConflict("a policy rollout is running; stop it first")
            if record and self._recording is not None:
                raise RuntimeConflict("a recording is already open; stop it, or run without record")
            if rig.station.world is None or not rig.station.simulated("leader"):
                raise RuntimeConflict("the scripted operator needs the simulated leader and scene")
            if self._scene_used or rig.station.world.mode is not CupMode.ON_TABLE:
                if self._recording is not None:
                    raise RuntimeConflict("the scene was used; stop the recording and reset the scene")
                self._reset_locked(rig.seed + 1, rig.object_name, rig.disturbance)
                rig = self._rig
                assert rig is not None
            if not self._armed:
                self.arm()  # never after an e-stop: refused above, only an explicit arm() clears it
            state = rig.station.follower.read_state()
            # The hand's path from the scene's stream (the same in both modes), the human's noise
            # from its own (controller.sim.seeds).
            self._scripted = ScriptedOperator(
                rig.scenario,
                self._mode,
                self.config.station.teleop,
                self.config.station.joint_limits,
                tuple(state.joints_rad),
                episode_rng(rig.seed, Stream.OPERATOR_PATH, self._scripted_runs),
                self.config.operator,
                human_rng=episode_rng(rig.seed, Stream.OPERATOR_NOISE, self._scripted_runs),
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
        rig = self._rig
        if rig is None:
            return
        st = rig.station
        # The devices are read outside the runtime lock: a CAN or serial read can block until its
        # timeout (on every tick during an unplug), and requests must not queue behind it. Each
        # driver serializes its own bus. A simulated leader is read under the lock, after the
        # scripted operator has set it.
        follower = st.follower
        try:
            state = follower.read_state()
        except DeviceError as exc:
            st.faults.report(follower.name, exc.reason)
            return
        leader = None
        if not st.simulated("leader"):
            try:
                leader = st.leader.read_state()
            except DeviceError as exc:  # serial unplug: latch the fault; the loop faults next tick
                st.faults.report(st.leader.name, exc.reason)
                return
        with self._lock:
            if self._rig is not rig:  # the scene was rebuilt meanwhile: these readings are stale
                return
            if self._estopped and self._scripted is not None:  # a stop that found the lock busy
                self._stop_scripted("emergency stop")
            self._clock_samples.append((time.monotonic(), st.now_s))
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
            if leader is None:
                try:
                    leader = st.leader.read_state()
                except DeviceError as exc:
                    st.faults.report(st.leader.name, exc.reason)
                    return
            target = rig.teleop.target(leader)
            if self._armed and state.enabled and not state.estopped and not rig.switch.deploying:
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
            saved = self._begin_save_locked()  # on its own thread: this tick goes on

            def report(done: Any) -> None:
                if done.exception() is not None:
                    self._errors.append(f"saving the scripted episode failed: {done.exception()}")

            saved.add_done_callback(report)
        self._scripted_record = False
