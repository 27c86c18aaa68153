"""Deployment-time gripper arbiter: Algorithm 1 of the paper (App. "Deployment-Time Arbiter Logic").

The arbiter only decides who drives the *gripper*; it never sees or touches the arm action, which the
caller always executes from the policy ("Execute a_t^arm from the policy"). ``arbiter_step`` is pure
and is called once per *policy* tick with the policy's gripper output ``g_t`` (an opening in mm, the
same unit the policy was trained on) and the reflex's latest report. The branches, in the paper's
order:

1. ``policy_only``: mode is policy-only → apply g_t directly.
2. ``release``: r_t = 1 and g_t ≥ g_open for K consecutive policy ticks → send ``stop``, give gripper
   authority back to the policy (g_t is applied on this tick) and start the release suppression.
3. ``reflex``: r_t = 1 → the reflex command drives the gripper (the reflex streams it at 25 Hz between
   policy ticks; ``gripper_command_mm`` is None).
4. ``suppressed``: s_t = 1 and g_t ≥ g_open → apply g_t directly; a pending start request is dropped so
   the reflex, still reporting "latched" while it opens, cannot be taken for a fresh latch.
5. otherwise: ``g_t ≤ g_close`` sends ``start``; if the reflex has latched after a start request the
   reflex takes over (branch ``latch``, r_t ← 1), else g_t is applied directly (branch ``direct``).

Definitions the paper leaves open, fixed here:

- *latched*: the reflex reports that it accepted the start, i.e. its state has left IDLE (it is
  closing, holding, correcting or faulted). "Latched after the start request" means ``start`` was sent
  on this tick or on an earlier one since the last ``stop``, and the reflex reports latched now.
- r_t is the arbiter's own latch: set by branch ``latch``, cleared only by branch ``release`` (or by
  switching to policy-only). A reflex fault keeps r_t = 1, so its frozen command keeps the gripper.
- K counts consecutive policy ticks with g_t ≥ g_open while r_t = 1; any other tick resets it to 0.
- s_t is set by ``release`` and cleared at the first tick with ``t_s ≥ release time + suppression_s``.
  As in the paper, suppression only guards ticks where the policy still says open; a tick with
  g_t < g_open falls through to branch 5, so a genuine close (g_t ≤ g_close) may re-arm at once.
- A NaN g_t is neither open nor closed (every comparison is false).
- Switching to policy-only while the reflex is latched or a start is pending sends ``stop`` once.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Literal

from controller.config_loader import require
from controller.types import GripperCommand

Authority = Literal["policy", "reflex"]
ReflexRequest = Literal["start", "stop"]


class RuntimeMode(StrEnum):
    POLICY_ONLY = "policy_only"
    POLICY_ARBITER = "policy_arbiter"


class ArbiterBranch(StrEnum):
    """Which branch of Algorithm 1 decided the tick (logged, and asserted in tests)."""

    POLICY_ONLY = "policy_only"
    RELEASE = "release"
    REFLEX = "reflex"
    SUPPRESSED = "suppressed"
    LATCH = "latch"
    DIRECT = "direct"


@dataclass(frozen=True, slots=True)
class ArbiterConfig:
    """Thresholds on the policy's gripper output (opening in mm) and the release horizon.

    With reflex-shaped training data the policy predicts the *realized* follower opening, which while
    holding sits near the object's width, not near 0: set g_close between that width and g_open.
    """

    g_close_mm: float = 55.0
    """g_t at or below this is close intent (sends ``start``)."""
    g_open_mm: float = 65.0
    """g_t at or above this is open intent (counts towards release)."""
    open_ticks_to_release: int = 3
    """K: consecutive open-intent policy ticks needed to release a latched reflex."""
    suppression_s: float = 1.0
    """How long after a release open-intent ticks stay in the suppression branch."""

    def validate(self) -> None:
        require(self.g_close_mm >= 0, "g_close_mm", "must be >= 0")
        require(self.g_open_mm > self.g_close_mm, "g_open_mm", "must be > g_close_mm")
        require(self.open_ticks_to_release >= 1, "open_ticks_to_release", "must be >= 1")
        require(self.suppression_s >= 0, "suppression_s", "must be >= 0")


@dataclass(frozen=True, slots=True)
class ArbiterMemory:
    """Arbiter state between policy ticks."""

    reflex_active: bool = False
    """r_t: the reflex holds gripper authority."""
    suppressed: bool = False
    """s_t: release suppression in force."""
    suppressed_until_s: float = 0.0
    open_count: int = 0
    """Consecutive open-intent ticks seen while r_t = 1."""
    start_requested: bool = False
    """A ``start`` was sent since the last ``stop`` (or suppressed open tick)."""


@dataclass(frozen=True, slots=True)
class ArbiterOutput:
    """Decision for one policy tick; the arm action is not part of it (always the policy's)."""

    gripper_command_mm: float | None
    """Opening the caller applies from the policy, or None when the reflex drives the gripper."""
    reflex_command: GripperCommand | None
    """The reflex command to execute when ``authority`` is ``reflex``, else None."""
    authority: Authority
    reflex_request: ReflexRequest | None
    branch: ArbiterBranch


def _policy(g_t: float, branch: ArbiterBranch, request: ReflexRequest | None = None) -> ArbiterOutput:
    return ArbiterOutput(gripper_command_mm=g_t, reflex_command=None, authority="policy",
                         reflex_request=request, branch=branch)


def _reflex(command: GripperCommand | None, branch: ArbiterBranch,
            request: ReflexRequest | None = None) -> ArbiterOutput:
    return ArbiterOutput(gripper_command_mm=None, reflex_command=command, authority="reflex",
                         reflex_request=request, branch=branch)


def arbiter_step(config: ArbiterConfig, memory: ArbiterMemory, mode: RuntimeMode, policy_gripper_mm: float,
                 reflex_latched: bool, reflex_command: GripperCommand | None,
                 t_s: float) -> tuple[ArbiterMemory, ArbiterOutput]:
    """One policy tick of Algorithm 1. Pure: no clock, no I/O; ``t_s`` only times the suppression."""
    g_t = policy_gripper_mm
    is_open = g_t >= config.g_open_mm
    suppressed = memory.suppressed and t_s < memory.suppressed_until_s
    memory = replace(memory, suppressed=suppressed)

    if mode is RuntimeMode.POLICY_ONLY:
        request: ReflexRequest | None = "stop" if memory.reflex_active or memory.start_requested else None
        return ArbiterMemory(), _policy(g_t, ArbiterBranch.POLICY_ONLY, request)

    if memory.reflex_active:
        open_count = memory.open_count + 1 if is_open else 0
        if open_count >= config.open_ticks_to_release:
            released = ArbiterMemory(reflex_active=False, suppressed=True,
                                     suppressed_until_s=t_s + config.suppression_s, open_count=0,
                                     start_requested=False)
            return released, _policy(g_t, ArbiterBranch.RELEASE, "stop")
        return replace(memory, open_count=open_count), _reflex(reflex_command, ArbiterBranch.REFLEX)

    if suppressed and is_open:
        return replace(memory, start_requested=False, open_count=0), _policy(g_t, ArbiterBranch.SUPPRESSED)

    request = None
    start_requested = memory.start_requested
    if g_t <= config.g_close_mm:
        request = "start"
        start_requested = True
    if start_requested and reflex_latched:
        latched = replace(memory, reflex_active=True, open_count=0, start_requested=True)
        return latched, _reflex(reflex_command, ArbiterBranch.LATCH, request)
    return replace(memory, start_requested=start_requested, open_count=0), \
        _policy(g_t, ArbiterBranch.DIRECT, request)


class Arbiter:
    """Holds the arbiter memory and runtime mode between policy ticks."""

    def __init__(self, config: ArbiterConfig, mode: RuntimeMode = RuntimeMode.POLICY_ARBITER) -> None:
        config.validate()
        self._config = config
        self._mode = mode
        self._memory = ArbiterMemory()

    @property
    def config(self) -> ArbiterConfig:
        return self._config

    @property
    def memory(self) -> ArbiterMemory:
        return self._memory

    @property
    def mode(self) -> RuntimeMode:
        return self._mode

    @mode.setter
    def mode(self, mode: RuntimeMode) -> None:
        self._mode = mode

    def step(self, policy_gripper_mm: float, reflex_latched: bool, reflex_command: GripperCommand | None,
             t_s: float) -> ArbiterOutput:
        self._memory, output = arbiter_step(self._config, self._memory, self._mode, policy_gripper_mm,
                                            reflex_latched, reflex_command, t_s)
        return output

    def reset(self) -> None:
        self._memory = ArbiterMemory()


__all__ = [
    "Arbiter",
    "ArbiterBranch",
    "ArbiterConfig",
    "ArbiterMemory",
    "ArbiterOutput",
    "Authority",
    "ReflexRequest",
    "RuntimeMode",
    "arbiter_step",
]
