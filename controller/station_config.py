"""Station configuration (TOML): which backend drives each device, limits, teleop and the simulation.

Every device defaults to the simulation, so ``StationConfig()`` (or an empty file) runs the whole
station without hardware. Example::

    [devices]
    follower = "sim"        # or "piper" (SocketCAN, piper-sdk)
    leader = "sim"          # or "so101" (Feetech STS3215 bus)
    front_camera = "sim"    # or "uvc"
    wrist_camera = "sim"    # or "uvc" or "realsense"
    tactile_left = "sim"    # or "uvc"
    tactile_right = "sim"   # or "uvc"

    [sim]
    seed = 7
    object = "paper_cup"
    disturbance = true

    [sim.front_camera]
    width = 320
    height = 240

Each real backend reads its settings from ``[hardware.<device>]`` (``controller.hardware``'s config
dataclasses, one beside each driver)::

    [hardware.follower]          # PiperFollowerConfig
    can_name = "can0"
    [hardware.leader]            # SO101LeaderConfig
    device_id = "lab-leader-1"
    [hardware.leader.bus]        # FeetechBusConfig
    port = "/dev/serial/by-id/usb-1a86_USB_Single_Serial_5A7A0185741-if00"
    [hardware.front_camera]      # OpenCVCameraConfig
    path = "/dev/v4l/by-id/usb-046d_HD_Pro_Webcam_C920-video-index0"
    [hardware.tactile_left]      # OpenCVCameraConfig (320x240)
    path = "/dev/v4l/by-id/usb-MC-Tac_left-video-index0"
    [hardware.wrist_realsense]   # RealSenseCameraConfig, for wrist_camera = "realsense"
    serial = "123456789012"
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from controller.config_loader import load_toml, require
from controller.hardware.interfaces import GripperLimits, JointLimits
from controller.hardware.opencv_camera.config import OpenCVCameraConfig, TactileCameraConfig
from controller.hardware.piper.config import PiperFollowerConfig
from controller.hardware.realsense.config import RealSenseCameraConfig
from controller.hardware.so101_leader.config import SO101LeaderConfig
from controller.sim.cameras import CameraConfig
from controller.sim.cup import CUPS
from controller.sim.tactile_render import RendererConfig
from controller.sim.timing import StreamTiming
from controller.sim.world import WorldConfig
from controller.teleop import TeleopConfig


class Backend(StrEnum):
    SIM = "sim"
    PIPER = "piper"
    SO101 = "so101"
    UVC = "uvc"
    REALSENSE = "realsense"


_ALLOWED: dict[str, tuple[Backend, ...]] = {
    "follower": (Backend.SIM, Backend.PIPER),
    "leader": (Backend.SIM, Backend.SO101),
    "front_camera": (Backend.SIM, Backend.UVC),
    "wrist_camera": (Backend.SIM, Backend.UVC, Backend.REALSENSE),
    "tactile_left": (Backend.SIM, Backend.UVC),
    "tactile_right": (Backend.SIM, Backend.UVC),
}


@dataclass(frozen=True, slots=True)
class DeviceBackends:
    follower: Backend = Backend.SIM
    leader: Backend = Backend.SIM
    front_camera: Backend = Backend.SIM
    wrist_camera: Backend = Backend.SIM
    tactile_left: Backend = Backend.SIM
    tactile_right: Backend = Backend.SIM

    def validate(self) -> None:
        for name, allowed in _ALLOWED.items():
            value = getattr(self, name)
            require(
                value in allowed,
                name,
                f"backend {value.value!r} cannot drive the {name} (allowed: "
                f"{', '.join(b.value for b in allowed)})",
            )

    @property
    def all_sim(self) -> bool:
        return all(getattr(self, name) is Backend.SIM for name in _ALLOWED)

    def simulated(self) -> tuple[str, ...]:
        return tuple(name for name in _ALLOWED if getattr(self, name) is Backend.SIM)


@dataclass(frozen=True, slots=True)
class TactileSensorConfig:
    """A simulated vision-based tactile sensor: UVC timing plus the gel renderer's optics."""

    fps: float = 30.0
    latency_s: float = 0.04
    """Exposure to host arrival of a 320x240 UVC frame."""
    phase_s: float = 0.0
    renderer: RendererConfig = field(default_factory=RendererConfig)
    timing: StreamTiming = field(default_factory=StreamTiming)
    """Latency jitter and dropped frames (docs/simulation.md, "Streams")."""

    def validate(self) -> None:
        require(1.0 <= self.fps <= 240.0, "fps", "must be 1..240")
        require(0.0 <= self.latency_s <= 1.0, "latency_s", "must be 0..1 s")
        require(0.0 <= self.phase_s < 1.0 / self.fps, "phase_s", "must be within one frame period")


@dataclass(frozen=True, slots=True)
class SimConfig:
    """The simulated station: seed, object, disturbance, physics rate and the four image streams."""

    seed: int = 0
    object: str = "plastic_cup"
    disturbance: bool = False
    world: WorldConfig = field(default_factory=WorldConfig)
    front_camera: CameraConfig = field(default_factory=lambda: CameraConfig(phase_s=0.004))
    wrist_camera: CameraConfig = field(
        default_factory=lambda: CameraConfig(phase_s=0.011, hfov_deg=87.0, latency_s=0.06)
    )
    tactile_left: TactileSensorConfig = field(default_factory=lambda: TactileSensorConfig(phase_s=0.007))
    tactile_right: TactileSensorConfig = field(default_factory=lambda: TactileSensorConfig(phase_s=0.019))
    follower_feedback_hz: float = 200.0
    """Piper joint and gripper feedback rate (hardware.md §2.6)."""

    def validate(self) -> None:
        require(self.seed >= 0, "seed", "must be >= 0")
        require(
            self.object in CUPS,
            "object",
            f"unknown object {self.object!r} (known: {', '.join(sorted(CUPS))})",
        )
        require(
            10.0 <= self.follower_feedback_hz <= self.world.physics_hz,
            "follower_feedback_hz",
            "must be between 10 Hz and the physics rate",
        )


@dataclass(frozen=True, slots=True)
class HardwareConfig:
    """Settings of the real drivers; only those of devices whose backend is real are used."""

    follower: PiperFollowerConfig = field(default_factory=PiperFollowerConfig)
    leader: SO101LeaderConfig = field(default_factory=SO101LeaderConfig)
    front_camera: OpenCVCameraConfig = field(default_factory=OpenCVCameraConfig)
    wrist_camera: OpenCVCameraConfig = field(default_factory=OpenCVCameraConfig)
    wrist_realsense: RealSenseCameraConfig = field(default_factory=RealSenseCameraConfig)
    tactile_left: TactileCameraConfig = field(default_factory=TactileCameraConfig)
    tactile_right: TactileCameraConfig = field(default_factory=TactileCameraConfig)


@dataclass(frozen=True, slots=True)
class StationConfig:
    devices: DeviceBackends = field(default_factory=DeviceBackends)
    joint_limits: JointLimits = field(default_factory=JointLimits)
    gripper_limits: GripperLimits = field(default_factory=GripperLimits)
    teleop: TeleopConfig = field(default_factory=TeleopConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    hardware: HardwareConfig = field(default_factory=HardwareConfig)

    def validate(self) -> None:
        require(self.devices.tactile_left is self.devices.tactile_right, "devices.tactile_right",
                "both tactile sensors must use the same backend (one calibration procedure)")
        for name in ("front_camera", "wrist_camera", "tactile_left", "tactile_right"):
            if getattr(self.devices, name) is Backend.UVC:
                require(bool(getattr(self.hardware, name).path), f"hardware.{name}.path",
                        f"the {name} uses backend 'uvc': name its /dev/v4l/by-id/... path")
        if self.devices.wrist_camera is Backend.REALSENSE:
            require(bool(self.hardware.wrist_realsense.serial), "hardware.wrist_realsense.serial",
                    "the wrist camera uses backend 'realsense': give its serial number")


def load_station_config(path: str | Path) -> StationConfig:
    """Load and validate a station TOML file; ``ConfigError`` names the offending field."""
    return load_toml(StationConfig, path)
