"""One station scene: devices, calibrated tactile pipeline, controller and control loop, built
through ``controller.assembly`` (the same wiring as the headless episode runner)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path

from controller.assembly import (
    CaptureFactories,
    GripperGuard,
    build_control,
    build_devices,
    calibrate_tactile,
    guarded_tactile,
    open_station,
)
from controller.deploy import ControllerSwitch
from controller.hardware.interfaces import PIPER_JOINT_NAMES, DeviceError, FollowerState, LeaderState
from controller.loop import ControlLoop, LoopConfig
from controller.sim.scenario import sample_scenario
from controller.sim.station import RealtimeDriver, StationHardware
from controller.station_config import Backend, StationConfig
from controller.tactile import DualTactilePipeline, SensorWorker, TactileProcessor
from controller.tactile.calibration import CalibrationError
from controller.teleop import gripper_pct_for, leader_for
from controller.types import ControlMode, GripperCommand, OperatorIntent
from server.runtime_config import RuntimeConfig, RuntimeConflict


class _Rig:
    """One station scene (simulated, real or mixed devices, ``controller.assembly``) with its
    calibrated tactile pipeline, controller and control loop."""

    def __init__(
        self,
        cfg: RuntimeConfig,
        seed: int,
        object_name: str,
        disturbance: bool,
        mode: ControlMode,
        on_tick: Callable[[], None],
        hardware: StationHardware,
        capture_factories: CaptureFactories | None = None,
        log_path: Path | None = None,
    ) -> None:
        """``hardware``: the simulated sensors, shared by every scene of the session (building them
        costs about a second; a scene reset should not). ``capture_factories``: camera capture
        replacements (tests)."""
        self.seed, self.object_name, self.disturbance = seed, object_name, disturbance
        self.scenario = sample_scenario(seed, object_name, disturbance)
        self.station = build_devices(cfg.station, scenario=self.scenario, seed=seed, hardware=hardware,
                                     capture_factories=capture_factories)
        st = self.station
        if st.sim is not None:
            for mount in ("front", "wrist"):  # now, not on the first video frame (maybe mid-grasp)
                st.sim.hardware.scene(mount, self.scenario.cup)
        open_station(st, cfg.station, cfg.reflex)
        try:
            calibration = calibrate_tactile(st, cfg.tactile)
        except CalibrationError as exc:
            st.close_all()
            raise DeviceError("tactile", f"calibration: {exc}") from exc
        left_cal, right_cal = calibration.left, calibration.right
        self.processors = (TactileProcessor(left_cal, cfg.tactile), TactileProcessor(right_cal, cfg.tactile))
        # A separate processor instance per worker: TactileProcessor keeps per-stream flow state.
        self.pipeline = DualTactilePipeline(
            SensorWorker(st.tactile_left, TactileProcessor(left_cal, cfg.tactile), "left",
                         catch_up_processor=TactileProcessor(left_cal, cfg.tactile)),
            SensorWorker(st.tactile_right, TactileProcessor(right_cal, cfg.tactile), "right",
                         catch_up_processor=TactileProcessor(right_cal, cfg.tactile)),
        )
        initial = st.follower.read_state()
        control = build_control(cfg.station, cfg.reflex, calibration, mode, initial)
        self.thresholds, self.teleop, self.controller = control.thresholds, control.teleop, control.controller
        # A policy rollout (server.deploy) swaps its controller in here between ticks.
        self.switch = ControllerSwitch(self.controller)
        self.arm_refused = 0
        # A simulated part advances with the wall clock; real devices need no driver.
        self.driver = RealtimeDriver(st.sim, rate=cfg.sim_rate) if st.sim is not None else None
        rate = cfg.sim_rate if st.sim is not None else 1.0
        self.gripper = GripperGuard(st, initial)
        self.gripper.frozen = True  # a scene starts disarmed; StationRuntime lifts this on arm
        self._rearm = False
        self._on_tick = on_tick
        fresh = self.pipeline.fresh_provider(st.clock, 0.5 * cfg.reflex.stale_after_s)
        self.loop = ControlLoop(
            LoopConfig(period_s=cfg.reflex.period_s, realtime=False, spin_s=0.0, log_path=log_path),
            self.switch,
            # Half the staleness horizon: a frame period (33 ms) plus a worker delay of up to ~7 ms
            # passes; beyond that the loop processes the waiting frame itself (acquisition module).
            tactile=guarded_tactile(fresh, st),
            intent=self._intent,
            gripper=self.gripper.read,
            actuate=self._actuate,
            clock=st.clock,
            sleep=lambda s: time.sleep(s / rate),
            actuate_arm=self._actuate_arm,
        )  # the loop sleeps station seconds; the driver scales
        if st.simulated("leader"):
            # The virtual leader starts where the follower is, so arming never makes the arm jump.
            st.leader.set_pose(
                leader_for(cfg.station.teleop, initial.joints_rad),
                gripper_pct_for(cfg.station.teleop, initial.gripper_opening_mm),
            )

    @property
    def actuation_refused(self) -> int:
        return self.gripper.refused

    # --- control-loop providers (loop thread: no I/O, no waiting) --------------------------------------

    def _intent(self) -> OperatorIntent:
        intent = self.teleop.intent()
        if self._rearm:
            self._rearm = False
            intent = dataclasses.replace(intent, rearm=True)
        return intent

    def _actuate(self, cmd: GripperCommand) -> None:
        self._on_tick()
        self.gripper.send(cmd)

    def _actuate_arm(self, joints_rad: tuple[float, ...]) -> None:
        # A policy's arm target: range-checked by the follower and refused (counted), never clamped.
        try:
            self.station.follower.command_joints(joints_rad)
        except DeviceError:
            self.arm_refused += 1

    def request_rearm(self) -> None:
        self._rearm = True

    def start(self) -> None:
        if self.driver is not None:
            self.driver.start()
        self.pipeline.start()
        self.loop.start()

    def stop(self) -> None:
        try:
            self.loop.stop()
        finally:
            self.pipeline.stop()
            if self.driver is not None:
                self.driver.stop()


ARM_TOLERANCE_RAD = 0.2
"""A real leader must be this close (per follower joint) to where it would drive the follower
before arming: enabling with the leader elsewhere would make the arm jump to it at full speed."""


def check_leader_matches(teleop, leader: LeaderState, follower: FollowerState) -> None:
    """``RuntimeConflict`` naming the joint when the leader would move the follower on arming."""
    target = teleop.target(leader)
    for name, want, have in zip(PIPER_JOINT_NAMES, target.joints_rad, follower.joints_rad, strict=True):
        if abs(want - have) > ARM_TOLERANCE_RAD:
            raise RuntimeConflict(
                f"move the leader to the follower's pose before arming: {name} would jump "
                f"{math.degrees(want - have):+.0f}°"
            )


def recorded_image_shapes(config: StationConfig) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """(camera, tactile) image shapes the dataset records, from the selected backends."""
    hw, sim = config.hardware, config.sim
    backend = config.devices.front_camera
    if backend is Backend.SIM:
        image = (sim.front_camera.height, sim.front_camera.width, 3)
    else:
        image = (hw.front_camera.height, hw.front_camera.width, 3)
    if config.devices.tactile_left is Backend.SIM:
        tactile = (sim.tactile_left.renderer.height, sim.tactile_left.renderer.width, 3)
    else:
        tactile = (hw.tactile_left.height, hw.tactile_left.width, 3)
    return image, tactile
