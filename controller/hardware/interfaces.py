"""Device interfaces of the station, shaped after the real hardware (hardware.md §2–§4).

The real drivers (piper-sdk on SocketCAN for the follower, a Feetech STS3215 bus for the SO101 leader,
UVC cameras) and the simulation (``controller.sim.devices``) implement the same ``typing.Protocol``s,
so the rest of the station never knows which one it talks to.

Units: joint angles in radians (Piper ``JointCtrl`` takes 0.001°, the driver converts), gripper
opening in millimetres (``GripperCtrl`` 0.001 mm), gripper effort in N·m (``GripperCtrl`` 0.001 N·m),
times in seconds on the host's monotonic clock.

Errors: every device raises ``DeviceError`` subclasses only. A command before ``connect`` (or after
``close``) raises ``NotConnectedError``; a command while the arm is disabled or emergency-stopped
raises ``DeviceStateError``; a target outside the configured limits raises ``CommandRangeError`` naming
the joint and the limit. Targets are refused, never clamped: a silently clamped target would make the
recorded action differ from what the operator (or a policy) asked for without anyone noticing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from controller.config_loader import require
from controller.types import Frame

PIPER_JOINT_NAMES: tuple[str, ...] = ("j1", "j2", "j3", "j4", "j5", "j6")
SO101_ARM_JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan",
    "shoulder_lift",
    "elbow_flex",
    "wrist_flex",
    "wrist_roll",
)

# Piper SDK joint limits (hardware.md §2.4, SDK docstring / C_PiperParamManager), radians.
PIPER_SDK_JOINT_LOWER_RAD: tuple[float, ...] = (-2.6179, 0.0, -2.967, -1.745, -1.22, -2.094)
PIPER_SDK_JOINT_UPPER_RAD: tuple[float, ...] = (2.6179, 3.14, 0.0, 1.745, 1.22, 2.094)


class DeviceError(RuntimeError):
    """A device failed or refused a request. ``device`` names it (``follower``, ``front_camera``…)."""

    def __init__(self, device: str, reason: str) -> None:
        super().__init__(f"{device}: {reason}")
        self.device = device
        self.reason = reason


class NotConnectedError(DeviceError):
    """A read or command was issued before ``connect()`` or after ``close()``."""


class DeviceStateError(DeviceError):
    """A command the device cannot take in its current state (disabled, emergency-stopped)."""


class CommandRangeError(DeviceError, ValueError):
    """A joint or gripper target outside its limits. ``target`` is the offending field's name."""

    def __init__(self, device: str, target: str, value: float, lower: float, upper: float, unit: str) -> None:
        reason = (
            f"{target} target {value:.6g} {unit} is outside [{lower:.6g}, {upper:.6g}] {unit}; "
            "refused (targets are never clamped)"
        )
        super().__init__(device, reason)
        self.target = target
        self.value = value
        self.lower = lower
        self.upper = upper


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Per-joint position limits (rad) of the follower.

    Defaults are the Piper SDK limits (hardware.md §2.4). The sources disagree (SDK, URDF, MJCF,
    piper_control), so they are configurable; the narrowest set is the safe default.
    """

    lower_rad: tuple[float, ...] = PIPER_SDK_JOINT_LOWER_RAD
    upper_rad: tuple[float, ...] = PIPER_SDK_JOINT_UPPER_RAD

    def validate(self) -> None:
        require(len(self.lower_rad) == 6, "lower_rad", "needs 6 values (j1..j6)")
        require(len(self.upper_rad) == 6, "upper_rad", "needs 6 values (j1..j6)")
        for i, (lo, hi) in enumerate(zip(self.lower_rad, self.upper_rad, strict=True)):
            require(lo < hi, "upper_rad", f"j{i + 1}: upper {hi:g} must exceed lower {lo:g}")
            require(
                -2.0 * math.pi <= lo and hi <= 2.0 * math.pi,
                "lower_rad",
                f"j{i + 1}: limits must lie within one turn (±2π)",
            )

    def check(self, joints_rad: Sequence[float], device: str = "follower") -> tuple[float, ...]:
        """The targets as a tuple, or ``CommandRangeError`` for the first joint out of range."""
        check_joint_count(joints_rad, 6, device)
        values = tuple(float(v) for v in joints_rad)
        for name, value, lo, hi in zip(
            PIPER_JOINT_NAMES, values, self.lower_rad, self.upper_rad, strict=True
        ):
            if not (lo <= value <= hi):  # also refuses NaN
                raise CommandRangeError(device, name, value, lo, hi, "rad")
        return values


@dataclass(frozen=True, slots=True)
class GripperLimits:
    """Follower gripper stroke (mm) and effort (N·m) accepted by ``command_gripper``.

    Stroke 0–70 mm is the Piper V1 gripper (``GripperCtrl`` range). The SDK accepts up to 5 N·m of
    effort, but 2 N·m is the gripper's rated maximum (piper_control ``get_gripper_effort_max``) and far
    above the sub-newton forces a fragile cup tolerates, so more is refused as a likely unit mistake.
    """

    opening_min_mm: float = 0.0
    opening_max_mm: float = 70.0
    effort_min_nm: float = 0.0
    effort_max_nm: float = 2.0

    def validate(self) -> None:
        require(self.opening_min_mm >= 0.0, "opening_min_mm", "must be >= 0")
        require(self.opening_max_mm > self.opening_min_mm, "opening_max_mm", "must exceed opening_min_mm")
        require(self.opening_max_mm <= 100.0, "opening_max_mm", "must be <= 100 mm (Piper V2 stroke)")
        require(self.effort_min_nm >= 0.0, "effort_min_nm", "must be >= 0")
        require(self.effort_max_nm > self.effort_min_nm, "effort_max_nm", "must exceed effort_min_nm")
        require(self.effort_max_nm <= 5.0, "effort_max_nm", "must be <= 5 N·m (GripperCtrl range)")

    def check(self, opening_mm: float, effort_nm: float, device: str = "follower") -> tuple[float, float]:
        opening_mm, effort_nm = float(opening_mm), float(effort_nm)
        if not (self.opening_min_mm <= opening_mm <= self.opening_max_mm):
            raise CommandRangeError(
                device, "gripper opening", opening_mm, self.opening_min_mm, self.opening_max_mm, "mm"
            )
        if not (self.effort_min_nm <= effort_nm <= self.effort_max_nm):
            raise CommandRangeError(
                device, "gripper effort", effort_nm, self.effort_min_nm, self.effort_max_nm, "N·m"
            )
        return opening_mm, effort_nm


def check_joint_count(joints_rad: Sequence[float], count: int, device: str) -> None:
    """``DeviceError`` unless exactly ``count`` joint values were given."""
    if len(joints_rad) != count:
        raise DeviceError(device, f"expected {count} joint targets, got {len(joints_rad)}")


@dataclass(frozen=True, slots=True)
class FollowerState:
    """Measured follower state (what the Piper's 200 Hz feedback frames carry).

    ``joints_rad`` j1..j6; ``gripper_opening_mm`` measured distance between the fingers;
    ``gripper_effort_nm`` measured gripper effort; ``enabled``/``estopped`` the arm status;
    ``t_s`` host time of the newest feedback.
    """

    joints_rad: tuple[float, ...]
    gripper_opening_mm: float
    gripper_effort_nm: float
    enabled: bool
    estopped: bool
    t_s: float

    def as_vector(self) -> tuple[float, ...]:
        """The paper's 7-D robot state: six joints (rad) and the gripper opening (mm)."""
        return (*self.joints_rad, self.gripper_opening_mm)


@dataclass(frozen=True, slots=True)
class LeaderState:
    """SO101 leader reading: five arm joints (rad, calibrated mid-range = 0) and gripper 0–100 %.

    ``gripper_pct`` follows lerobot's ``RANGE_0_100``: 0 = leader gripper closed, 100 = fully open.
    """

    joints_rad: tuple[float, ...]
    gripper_pct: float
    t_s: float


@runtime_checkable
class FollowerArm(Protocol):
    """The Piper follower: six joints plus a parallel gripper."""

    name: str

    @property
    def connected(self) -> bool: ...

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def enable(self) -> None:
        """Enable the motors (``EnablePiper`` loop); commands need an enabled arm."""

    def disable(self) -> None: ...

    def read_state(self) -> FollowerState: ...

    def command_joints(self, joints_rad: Sequence[float]) -> None:
        """Joint position targets j1..j6 (rad); refused with ``CommandRangeError`` if out of limits."""

    def command_gripper(self, opening_mm: float, effort_nm: float) -> None:
        """Gripper opening target (mm) with an effort limit (N·m)."""

    def emergency_stop(self) -> None:
        """Stop all motion at once; further commands are refused until ``enable()``."""


@runtime_checkable
class LeaderArm(Protocol):
    """The SO101 leader: five arm joints and a gripper, read with the torque off."""

    name: str

    @property
    def connected(self) -> bool: ...

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def read_state(self) -> LeaderState: ...


@runtime_checkable
class Camera(Protocol):
    """An RGB camera read through a latest-frame buffer (lerobot's per-camera thread pattern)."""

    name: str

    @property
    def connected(self) -> bool: ...

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def latest_frame(self) -> Frame | None:
        """Newest frame (BGR, host arrival timestamp, sequence number), or None before the first."""


@runtime_checkable
class TactileSensor(Protocol):
    """A vision-based tactile sensor (a UVC camera behind a gel); same access as ``Camera``."""

    name: str

    @property
    def connected(self) -> bool: ...

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def latest_frame(self) -> Frame | None: ...
