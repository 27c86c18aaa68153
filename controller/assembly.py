"""One place that builds the station from its TOML: devices (sim or real per device), tactile
calibration, reflex controller and teleoperation, and the fault guards around the control loop.

Both the live runtime (``server.rig``) and the headless episode runner (``controller.sim.episode``)
build their station here, so a device is wired the same way whichever path uses it.

* ``build_devices`` picks each device's backend from ``[devices]``: the simulation (one
  ``SimStation`` provides every simulated device and the scene they act in) or the real driver
  configured in ``[hardware.<device>]``. With any real device the station runs on the wall clock:
  a simulated part is advanced in real time (``RealtimeDriver``) and the real drivers are stamped
  with the same station clock, so every timestamp the reflex compares shares one time base.
* ``open_station`` connects, enables the follower and opens the gripper (the calibration pose).
* ``calibrate_tactile`` collects non-contact frames: stepping simulated time for simulated sensors,
  waiting on the wall clock for real ones.
* ``build_control`` makes the reflex thresholds, controller and teleoperation from the calibration.
* ``DeviceFaults`` + ``guarded_*``: a device fault (serial unplug, CAN silence or bus-off, stalled
  or unplugged camera) is latched here, turns the next tactile reading into a failed one (the reflex
  enters FAULT on its next tick: the command freezes), never lets the gripper close further, and is
  cleared only by ``StationDevices.reconnect``.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from controller.hardware.interfaces import (
    Camera,
    DeviceError,
    FollowerArm,
    FollowerState,
    LeaderArm,
    TactileSensor,
)
from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds
from controller.sim.scenario import Scenario
from controller.sim.station import SimStation, StationHardware
from controller.station_config import Backend, StationConfig
from controller.tactile import SensorCalibration, TactileConfig, TactileProcessor, calibrate
from controller.tactile.acquisition import calibrate_from_source
from controller.teleop import Teleoperation
from controller.types import ControlMode, Frame, GripperCommand, GripperState, SideMetrics, TactileMetrics

DEVICE_NAMES: tuple[str, ...] = (
    "follower", "leader", "front_camera", "wrist_camera", "tactile_left", "tactile_right"
)
CAMERA_NAMES: tuple[str, ...] = ("front_camera", "wrist_camera", "tactile_left", "tactile_right")

CaptureFactories = Mapping[str, Callable[[Any], Any]]
"""Per camera name, a replacement for ``cv2.VideoCapture`` (tests: video files, stalling captures)."""


class DeviceFaults:
    """Latched device faults, by device name; thread-safe, each call is O(devices) with no I/O."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._faults: dict[str, tuple[str, float]] = {}

    def report(self, device: str, reason: str) -> None:
        with self._lock:
            self._faults.setdefault(device, (reason, self._clock()))

    def clear(self, device: str) -> None:
        with self._lock:
            self._faults.pop(device, None)

    def active(self) -> dict[str, str]:
        with self._lock:
            return {name: reason for name, (reason, _) in self._faults.items()}

    def since(self, device: str) -> float | None:
        with self._lock:
            entry = self._faults.get(device)
        return None if entry is None else entry[1]

    def summary(self) -> str | None:
        active = self.active()
        return "; ".join(f"{n}: {r}" for n, r in active.items()) if active else None


@dataclass
class StationDevices:
    """The six devices of one station, whatever drives each, plus the clock they share."""

    follower: FollowerArm
    leader: LeaderArm
    front_camera: Camera
    wrist_camera: Camera
    tactile_left: TactileSensor
    tactile_right: TactileSensor
    backends: dict[str, str]
    sim: SimStation | None
    """The simulated scene (world, simulated devices); None when every device is real."""
    clock: Callable[[], float]
    faults: DeviceFaults = field(default_factory=DeviceFaults)

    @property
    def streams(self) -> tuple[Any, ...]:
        return (self.front_camera, self.wrist_camera, self.tactile_left, self.tactile_right)

    @property
    def world(self):
        return None if self.sim is None else self.sim.world

    @property
    def hardware(self) -> StationHardware | None:
        return None if self.sim is None else self.sim.hardware

    @property
    def now_s(self) -> float:
        return self.clock()

    @property
    def realtime(self) -> bool:
        """True when any device is real: the station must run on the wall clock."""
        return any(b != Backend.SIM.value for b in self.backends.values())

    def simulated(self, name: str) -> bool:
        return self.backends[name] == Backend.SIM.value

    def device(self, name: str) -> Any:
        if name not in DEVICE_NAMES:
            raise KeyError(name)
        return getattr(self, name)

    def connect_all(self) -> None:
        """Connect every device; on a failure close the ones already connected and raise it."""
        done: list[Any] = []
        try:
            for name in DEVICE_NAMES:
                dev = self.device(name)
                dev.connect()
                done.append(dev)
        except DeviceError:
            for dev in done:
                with contextlib.suppress(Exception):
                    dev.close()
            raise

    def close_all(self) -> None:
        for name in DEVICE_NAMES:
            with contextlib.suppress(Exception):  # shutting down: never let one device stop the rest
                self.device(name).close()

    def reconnect(self, name: str) -> None:
        """Close and reopen ``name`` (the driver's own ``reconnect`` when it has one) and clear its
        fault; raises ``DeviceError`` (fault kept) if it still fails."""
        dev = self.device(name)
        try:
            if hasattr(dev, "reconnect"):
                dev.reconnect()
            else:
                with contextlib.suppress(Exception):
                    dev.close()
                dev.connect()
        except DeviceError as exc:
            self.faults.clear(name)
            self.faults.report(name, exc.reason)
            raise
        self.faults.clear(name)

    def poll_cameras(self) -> None:
        """Report each real camera whose ``latest_frame`` fails (stalled, unplugged); no I/O."""
        for name in CAMERA_NAMES:
            if self.simulated(name):
                continue
            try:
                self.device(name).latest_frame()
            except DeviceError as exc:
                self.faults.report(name, exc.reason)

    def status(self) -> dict[str, dict[str, Any]]:
        """Per device: backend, connected, fault (None when healthy) and driver details."""
        active = self.faults.active()
        out: dict[str, dict[str, Any]] = {}
        for name in DEVICE_NAMES:
            dev = self.device(name)
            entry: dict[str, Any] = {
                "backend": self.backends[name],
                "connected": bool(dev.connected),
                "fault": active.get(name),
            }
            negotiated = getattr(dev, "negotiated", None)
            if negotiated is not None:
                entry["negotiated"] = negotiated.describe()
            if hasattr(dev, "measured_fps"):
                entry["fps"] = round(dev.measured_fps(), 1)
            out[name] = entry
        return out


def build_devices(
    config: StationConfig,
    *,
    scenario: Scenario | None = None,
    seed: int | None = None,
    hardware: StationHardware | None = None,
    capture_factories: CaptureFactories | None = None,
) -> StationDevices:
    """The station's devices as ``config.devices`` selects them (see the module docstring)."""
    backends = {name: getattr(config.devices, name).value for name in DEVICE_NAMES}
    any_sim = any(b == Backend.SIM.value for b in backends.values())
    sim = (
        SimStation(config, scenario, seed=seed, hardware=hardware, simulate_all=True) if any_sim else None
    )
    clock: Callable[[], float] = sim.clock if sim is not None else time.monotonic
    hw = config.hardware
    factories = dict(capture_factories or {})
    devices: dict[str, Any] = {}
    for name in DEVICE_NAMES:
        backend = backends[name]
        if backend == Backend.SIM.value:
            assert sim is not None
            devices[name] = getattr(sim, name)
        elif backend == Backend.PIPER.value:
            from controller.hardware.piper import PiperFollower

            devices[name] = PiperFollower(hw.follower, config.joint_limits, config.gripper_limits, name,
                                          clock=clock)
        elif backend == Backend.SO101.value:
            from controller.hardware.so101_leader import SO101Leader

            devices[name] = SO101Leader(hw.leader, name, clock=clock)
        elif backend == Backend.UVC.value:
            from controller.hardware.opencv_camera import OpenCVCamera

            devices[name] = OpenCVCamera(getattr(hw, name), name, capture_factory=factories.get(name),
                                         clock=clock)
        elif backend == Backend.REALSENSE.value:
            from controller.hardware.realsense import RealSenseCamera

            devices[name] = RealSenseCamera(hw.wrist_realsense, name, clock=clock)
        else:  # pragma: no cover - DeviceBackends.validate refuses anything else
            raise DeviceError(name, f"unknown backend {backend!r}")
    return StationDevices(**devices, backends=backends, sim=sim, clock=clock,
                          faults=DeviceFaults(clock))


def open_station(devices: StationDevices, config: StationConfig, reflex: ReflexConfig) -> FollowerState:
    """Connect everything, enable the follower and open the gripper (calibration needs no contact)."""
    devices.connect_all()
    devices.follower.enable()
    devices.follower.command_gripper(config.gripper_limits.opening_max_mm, reflex.effort_nm)
    return devices.follower.read_state()


@dataclass(frozen=True, slots=True)
class TactileCalibration:
    left: SensorCalibration
    right: SensorCalibration
    last_seq: dict[str, int]
    """Newest calibration frame per side (``left``/``right``); processing resumes after it."""


def calibrate_tactile(
    devices: StationDevices,
    tactile: TactileConfig,
    *,
    reuse: tuple[SensorCalibration, SensorCalibration] | None = None,
    timeout_s: float = 10.0,
) -> TactileCalibration:
    """Calibrate both tactile sensors from non-contact frames.

    Simulated sensors: simulated time is stepped (with the fingers open) for as long as calibration
    needs frames — the same span whether or not a ``reuse``d calibration makes the frames unused, so
    an episode's timeline does not depend on it. Real sensors: frames are collected on the wall
    clock within ``timeout_s`` (``CalibrationError`` names the missing sensor)."""
    sides = {"left": devices.tactile_left, "right": devices.tactile_right}
    if devices.simulated("tactile_left"):
        return _calibrate_simulated(devices, sides, tactile, reuse)
    if reuse is not None:
        last = {side: _latest_seq(sensor) for side, sensor in sides.items()}
        return TactileCalibration(reuse[0], reuse[1], last)
    left = calibrate_from_source(devices.tactile_left, tactile, "left", timeout_s=timeout_s)
    right = calibrate_from_source(devices.tactile_right, tactile, "right", timeout_s=timeout_s)
    last = {side: _latest_seq(sensor) for side, sensor in sides.items()}
    return TactileCalibration(left, right, last)


def _latest_seq(sensor: Any) -> int:
    frame = sensor.latest_frame()
    return -1 if frame is None else frame.seq


def _calibrate_simulated(devices: StationDevices, sides: dict[str, Any], tactile: TactileConfig,
                         reuse: tuple[SensorCalibration, SensorCalibration] | None) -> TactileCalibration:
    st = devices.sim
    assert st is not None
    needed = tactile.calibration_frames
    collected: dict[str, list[Frame]] = {"left": [], "right": []}
    last = {"left": -1, "right": -1}
    # A few spare frame periods and a late-arrival margin cover dropped and jittered frames
    # (controller.sim.timing.StreamTiming).
    spare = 4

    def span_of(sensor: Any) -> float:
        late_s = 10.0 * sensor.timing.jitter_mean_s
        return sensor.phase_s + sensor.latency_s + late_s + (needed + spare) * sensor.period_s

    span_s = max(span_of(s) for s in sides.values())
    t = st.now_s
    while t < span_s:
        t = min(span_s, t + 1.0 / 60.0)
        st.advance_to(t)
        for side, sensor in sides.items():
            if reuse is not None:
                last[side] = sensor.latest_seq()
                continue
            for frame in sensor.frames_after(last[side]):
                collected[side].append(frame)
                last[side] = frame.seq
    if reuse is not None:
        return TactileCalibration(reuse[0], reuse[1], last)
    left = calibrate(collected["left"][:needed], tactile, "left")
    right = calibrate(collected["right"][:needed], tactile, "right")
    return TactileCalibration(left, right, last)


@dataclass(frozen=True, slots=True)
class ControlSetup:
    thresholds: ReflexThresholds
    controller: ReflexController
    teleop: Teleoperation

    def processor(self, calibration: SensorCalibration, tactile: TactileConfig) -> TactileProcessor:
        return TactileProcessor(calibration, tactile)


def build_control(
    config: StationConfig,
    reflex: ReflexConfig,
    calibration: TactileCalibration,
    mode: ControlMode,
    initial: FollowerState,
) -> ControlSetup:
    """Reflex thresholds from the sensors' measured noise, the controller seeded at the measured
    opening, and teleoperation starting from the follower's pose."""
    thresholds = ReflexThresholds.from_noise(reflex, calibration.left.noise, calibration.right.noise)
    controller = ReflexController(reflex, thresholds, initial_opening_mm=initial.gripper_opening_mm)
    teleop = Teleoperation(config.teleop, config.joint_limits, mode, initial)
    return ControlSetup(thresholds, controller, teleop)


# --- fault guards around the control loop (loop thread: no I/O, no waiting) -----------------------


def guarded_tactile(provider: Callable[[], TactileMetrics], devices: StationDevices
                    ) -> Callable[[], TactileMetrics]:
    """The tactile provider, with every latched device fault turned into failed metrics, so the
    reflex faults on the tick after the fault is reported (``fault:sensor_error``)."""

    def provide() -> TactileMetrics:
        devices.poll_cameras()
        metrics = provider()
        reason = devices.faults.summary()
        if reason is None:
            return metrics
        error = f"device fault: {reason}"
        return TactileMetrics(
            SideMetrics.failed(error, metrics.left.seq, metrics.left.t_s),
            SideMetrics.failed(error, metrics.right.seq, metrics.right.t_s),
        )

    return provide


class GripperGuard:
    """Gripper provider and actuation sink for the loop, guarded against device faults.

    ``read`` returns the last good measurement when the follower's feedback fails (and reports the
    fault); ``send`` never lets a command close the gripper further than the last command sent
    while any fault is active, and does not send at all while the follower itself is faulted."""

    def __init__(self, devices: StationDevices, initial: FollowerState) -> None:
        self._devices = devices
        self._last = GripperState(initial.gripper_opening_mm, initial.gripper_effort_nm, initial.t_s)
        self.last_sent_mm: float | None = None
        self.held = 0
        """Commands raised to the last position (or not sent) because of an active fault."""
        self.refused = 0
        self.frozen = False
        """Set while the live station is disarmed: nothing moves the gripper then (commands not sent)."""
        self.frozen_held = 0

    def read(self) -> GripperState:
        try:
            s = self._devices.follower.read_state()
        except DeviceError as exc:
            self._devices.faults.report(self._devices.follower.name, exc.reason)
            return self._last
        self._last = GripperState(s.gripper_opening_mm, s.gripper_effort_nm, s.t_s)
        return self._last

    def send(self, cmd: GripperCommand) -> None:
        if self.frozen:
            self.frozen_held += 1
            return
        faults = self._devices.faults.active()
        position = cmd.position_mm
        if faults and self.last_sent_mm is not None and position < self.last_sent_mm:
            position = self.last_sent_mm
            self.held += 1
        if self._devices.follower.name in faults:
            self.held += 1
            return
        try:
            self._devices.follower.command_gripper(position, cmd.effort_nm)
        except DeviceError:
            # Disarmed or e-stopped: the follower refuses; the loop must keep running (and show it).
            self.refused += 1
            return
        self.last_sent_mm = position
