"""Leader → follower teleoperation: SO101 (5 arm joints + gripper) → Piper (6 joints + gripper).

Joint mapping (hardware.md §2.8, the community AgRobotics-plugin script): shoulder_pan → j1,
shoulder_lift → j2, elbow_flex → j3, j4 (forearm roll) held at its value when teleoperation starts,
wrist_flex → j5, wrist_roll → j6. Each mapped joint is ``piper = offset + sign · gain · leader`` with
the leader in radians, zero at the middle of its calibrated range (lerobot's ``DEGREES`` mode), and the
default offsets at the middle of the Piper's SDK range — the same "centre maps to centre" rule as
the script's percentage mapping, but linear in angle so the follower moves as far as the leader.

Limits: a mapped target outside the follower's joint limits is saturated at the limit here, and the
saturated joints are reported in ``TeleopTarget.saturated`` (logged with the step): the leader can
always be moved past the follower's range, and freezing the whole arm would be worse. The follower
interface itself never clamps — it refuses out-of-range targets — so nothing is clamped silently.

Gripper: the leader's gripper percentage maps linearly onto the 0–70 mm stroke (100 % = open). In
manual mode the gripper buttons own the follower gripper (``ButtonPanel``, a fixed step per press)
and the leader gripper is ignored; in reflex mode the reflex owns it and the leader gripper opening
is only the binary close/open intent (``controller.reflex``). Either way the follower's *realized*
joint and gripper state — not this module's targets — is what gets recorded as the action.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass

from controller.config_loader import require
from controller.hardware.interfaces import (
    PIPER_JOINT_NAMES,
    SO101_ARM_JOINT_NAMES,
    FollowerState,
    JointLimits,
    LeaderState,
)
from controller.types import ControlMode, OperatorIntent

HELD = -1
"""``source`` value of a follower joint that no leader joint drives (held still)."""


@dataclass(frozen=True, slots=True)
class TeleopConfig:
    """Per Piper joint j1..j6: the SO101 joint index driving it (``HELD`` = held), sign, gain, offset."""

    source: tuple[int, ...] = (0, 1, 2, HELD, 3, 4)
    sign: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    gain: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    offset_rad: tuple[float, ...] = (0.0, 1.57, -1.4835, 0.0, 0.0, 0.0)
    """Follower angle at leader zero (default: middle of each SDK range)."""
    stroke_mm: float = 70.0

    def validate(self) -> None:
        for name in ("source", "sign", "gain", "offset_rad"):
            require(len(getattr(self, name)) == 6, name, "needs one value per Piper joint (6)")
        used = [s for s in self.source if s != HELD]
        require(
            all(0 <= s < len(SO101_ARM_JOINT_NAMES) for s in used),
            "source",
            f"leader joint indices must be 0..{len(SO101_ARM_JOINT_NAMES) - 1} or {HELD} (held)",
        )
        require(len(set(used)) == len(used), "source", "a leader joint may drive only one follower joint")
        require(all(s in (1.0, -1.0) for s in self.sign), "sign", "each sign must be +1 or -1")
        require(all(g > 0 for g in self.gain), "gain", "gains must be > 0")
        require(self.stroke_mm > 0, "stroke_mm", "must be > 0")


@dataclass(frozen=True, slots=True)
class TeleopTarget:
    """Follower joint targets for one leader reading, plus the leader's gripper opening."""

    joints_rad: tuple[float, ...]
    leader_gripper_mm: float
    saturated: tuple[str, ...]
    """Follower joints whose mapped target was saturated at a limit (empty almost always)."""


def map_leader(
    config: TeleopConfig, limits: JointLimits, leader: LeaderState, held_rad: Sequence[float]
) -> TeleopTarget:
    """Map one leader reading; ``held_rad`` gives the value of every held joint (j4)."""
    targets: list[float] = []
    saturated: list[str] = []
    for j in range(6):
        src = config.source[j]
        if src == HELD:
            value = float(held_rad[j])
        else:
            value = config.offset_rad[j] + config.sign[j] * config.gain[j] * float(leader.joints_rad[src])
        lo, hi = limits.lower_rad[j], limits.upper_rad[j]
        if value < lo or value > hi:
            saturated.append(PIPER_JOINT_NAMES[j])
            value = min(hi, max(lo, value))
        targets.append(value)
    pct = min(100.0, max(0.0, float(leader.gripper_pct)))
    return TeleopTarget(tuple(targets), pct / 100.0 * config.stroke_mm, tuple(saturated))


def leader_for(config: TeleopConfig, follower_joints_rad: Sequence[float]) -> tuple[float, ...]:
    """The leader arm joints (rad) that map onto ``follower_joints_rad`` (inverse of ``map_leader``
    for the driven joints); used by the scripted operator to move the simulated leader."""
    leader = [0.0] * len(SO101_ARM_JOINT_NAMES)
    for j in range(6):
        src = config.source[j]
        if src != HELD:
            leader[src] = (float(follower_joints_rad[j]) - config.offset_rad[j]) / (
                config.sign[j] * config.gain[j]
            )
    return tuple(leader)


def gripper_pct_for(config: TeleopConfig, opening_mm: float) -> float:
    return min(100.0, max(0.0, 100.0 * opening_mm / config.stroke_mm))


class ButtonPanel:
    """The manual-mode gripper buttons: counts presses (+ close, − open) until the loop takes them.

    Thread-safe: the GUI (or the simulated operator) presses, the 25 Hz loop's intent provider
    takes the count once per tick.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending = 0
        self.total_presses = 0

    def press_close(self, n: int = 1) -> None:
        with self._lock:
            self._pending += n
            self.total_presses += n

    def press_open(self, n: int = 1) -> None:
        with self._lock:
            self._pending -= n
            self.total_presses += n

    def take(self) -> int:
        with self._lock:
            steps, self._pending = self._pending, 0
            return steps


class Teleoperation:
    """Holds the mode and j4's hold value; turns leader readings into follower targets and intents."""

    def __init__(
        self, config: TeleopConfig, limits: JointLimits, mode: ControlMode, initial_follower: FollowerState
    ) -> None:
        config.validate()
        limits.validate()
        self.config = config
        self.limits = limits
        self.mode = mode
        self.buttons = ButtonPanel()
        self._held = tuple(initial_follower.joints_rad)
        self._last_leader_gripper_mm = config.stroke_mm
        self._lock = threading.Lock()

    def target(self, leader: LeaderState) -> TeleopTarget:
        """Follower joint targets for this leader reading (held joints keep their start value)."""
        result = map_leader(self.config, self.limits, leader, self._held)
        with self._lock:
            self._last_leader_gripper_mm = result.leader_gripper_mm
        return result

    def set_mode(self, mode: ControlMode) -> None:
        with self._lock:
            self.mode = mode

    def intent(self) -> OperatorIntent:
        """The gripper intent for the next control tick (button presses are consumed)."""
        with self._lock:
            mode, leader_mm = self.mode, self._last_leader_gripper_mm
        steps = self.buttons.take()
        if mode is not ControlMode.MANUAL:
            steps = 0  # presses made in reflex mode are dropped, not saved up for a later switch
        return OperatorIntent(mode=mode, leader_gripper_mm=leader_mm, manual_steps=steps)
