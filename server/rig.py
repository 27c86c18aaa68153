"""One station scene: devices, calibrated tactile pipeline, controller and control loop (moved from
``server/runtime.py``)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from controller.hardware.interfaces import DeviceError
from controller.loop import ControlLoop, LoopConfig
from controller.reflex import ReflexController, ReflexThresholds
from controller.sim.scenario import sample_scenario
from controller.sim.station import RealtimeDriver, SimStation, StationHardware
from controller.tactile import (
    DualTactilePipeline,
    SensorWorker,
    TactileConfig,
    TactileProcessor,
    calibrate,
)
from controller.teleop import Teleoperation, gripper_pct_for, leader_for
from controller.types import ControlMode, Frame, GripperCommand, GripperState, OperatorIntent
from server.runtime_config import RuntimeConfig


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
            LoopConfig(period_s=cfg.reflex.period_s, realtime=False, spin_s=0.0, log_path=None),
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
