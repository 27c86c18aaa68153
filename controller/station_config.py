"""Station configuration (TOML): which backend drives each device, limits, teleop and the simulation.

Every device defaults to the simulation, so ``StationConfig()`` (or an empty file) runs the whole
station without hardware. Example::

    [devices]
    follower = "sim"        # or "piper" (SocketCAN, piper-sdk)
    leader = "sim"          # or "so101" (Feetech STS3215 bus)
    front_camera = "sim"    # or "uvc"
    wrist_camera = "sim"    # or "uvc"
    tactile_left = "sim"    # or "uvc"
    tactile_right = "sim"   # or "uvc"

    [sim]
    seed = 7
    object = "paper_cup"
    disturbance = true

    [sim.front_camera]
    width = 320
    height = 240
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from controller.config_loader import load_toml, require
from controller.hardware.interfaces import GripperLimits, JointLimits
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


_ALLOWED: dict[str, tuple[Backend, ...]] = {
    "follower": (Backend.SIM, Backend.PIPER),
    "leader": (Backend.SIM, Backend.SO101),
    "front_camera": (Backend.SIM, Backend.UVC),
    "wrist_camera": (Backend.SIM, Backend.UVC),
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
class StationConfig:
    devices: DeviceBackends = field(default_factory=DeviceBackends)
    joint_limits: JointLimits = field(default_factory=JointLimits)
    gripper_limits: GripperLimits = field(default_factory=GripperLimits)
    teleop: TeleopConfig = field(default_factory=TeleopConfig)
    sim: SimConfig = field(default_factory=SimConfig)


def load_station_config(path: str | Path) -> StationConfig:
    """Load and validate a station TOML file; ``ConfigError`` names the offending field."""
    return load_toml(StationConfig, path)
