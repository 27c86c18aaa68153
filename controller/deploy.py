"""The 25 Hz gripper path while a policy drives the station (paper §Deployment, Algorithm 1).

A policy produces actions at its own rate (``controller.policy_runtime``); the control loop reads the
newest one each tick. ``deploy_step`` is pure (time passed in) and decides, per 25 Hz tick:

* the arm: a *new* policy action's six joint targets go to the follower (``arm_joints_rad``), where the
  follower's interface range-checks them and refuses, never clamps, an out-of-range target;
* the gripper, by runtime mode:

  - ``policy_only``: the policy's gripper output g_t (mm) is the command, as predicted;
  - ``policy_arbiter``: every new action is one *policy tick* of ``controller.arbiter.arbiter_step``;
    its ``start`` / ``stop`` requests reach the reflex through ``OperatorIntent.reflex_request``
    (with a NaN leader opening, so only the requests move the reflex's intent latch). While the
    arbiter gives the reflex authority, the reflex's command of *this* 25 Hz tick drives the gripper
    (fresh every tick, not only on policy ticks); otherwise the arbiter's g_t does.

The reflex runs every tick in both modes (idle under policy-only), so its state and tactile checks are
always current. "Latched" for the arbiter means the reflex state has left IDLE/RELEASING (closing,
holding, a correction, or a fault).

Holding (``HOLD``): while the station is not enabled (disarmed or emergency-stopped), before the first
policy action, and after a policy fault, no arm target is sent and the gripper command is frozen
*never tighter*: at the wider of the last command and the measured opening, so fingers still closing
towards an old target stop where they are. Under a latched reflex the reflex may still loosen
(protection, relief) but never tighten. Disarm and emergency stop win over everything; a policy fault
(the policy raised, or its newest action is older than ``policy_stale_s``) latches until ``reset``.

A policy gripper target outside the follower's stroke is refused like an arm target (counted, event
``policy_refused:gripper``) and the previous gripper command stays; nothing is clamped.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any

from controller.arbiter import ArbiterBranch, ArbiterConfig, ArbiterMemory, RuntimeMode, arbiter_step
from controller.config_loader import require
from controller.reflex import (
    ACTIVE_STATES,
    ReflexConfig,
    ReflexMemory,
    ReflexOutput,
    ReflexState,
    ReflexThresholds,
    reflex_step,
)
from controller.types import (
    ControlMode,
    GripperCommand,
    GripperState,
    OperatorIntent,
    TactileMetrics,
)

LATCHED_STATES = ACTIVE_STATES | {ReflexState.FAULT}
"""Reflex states the arbiter counts as latched (the reflex accepted a start)."""


class DeployPhase(StrEnum):
    WAITING = "waiting"
    """No policy action yet (the policy is loading or computing its first chunk)."""
    RUNNING = "running"
    HOLD = "hold"
    """Disarmed or e-stopped: nothing is sent to the arm, the gripper never tightens."""
    FAULT = "fault"
    """The policy raised or went stale: latched until ``reset``."""


@dataclass(frozen=True, slots=True)
class PolicyAction:
    """One action of a policy rollout, as the policy runtime publishes it.

    ``seq`` increases by one per action; ``t_s`` is the station-clock time at which the action
    became available; ``joints_rad`` j1..j6 and ``gripper_mm`` are in the dataset's units (the
    follower's realized state); ``inference_s`` is the wall time of the query that produced the chunk
    this action came from (0 for an action taken from an already computed chunk)."""

    seq: int
    t_s: float
    joints_rad: tuple[float, ...]
    gripper_mm: float
    inference_s: float = 0.0
    queried: bool = True
    """This action came with a fresh policy query (False: executed from a queued chunk)."""


@dataclass(frozen=True, slots=True)
class PolicyFeed:
    """What the loop reads from the policy runtime each tick: the newest action and any error."""

    action: PolicyAction | None = None
    error: str | None = None


@dataclass(frozen=True, slots=True)
class DeployConfig:
    mode: RuntimeMode = RuntimeMode.POLICY_ARBITER
    arbiter: ArbiterConfig = field(default_factory=ArbiterConfig)
    policy_stale_s: float = 1.0
    """A policy whose newest action is older than this has stalled (fault). Default: 15 periods of
    the 15 Hz ACT loop and 20 of the 20 Hz chunk schedule, far above a healthy query, below the time
    a gripper needs to crush a cup from open (70 mm at the reflex's 10 mm/s would take 7 s)."""
    gripper_min_mm: float = 0.0
    gripper_max_mm: float = 70.0
    """The follower's gripper stroke; policy gripper targets outside it are refused."""
    effort_nm: float = 1.0
    """Effort limit sent with policy gripper commands (the reflex uses its own ``effort_nm``)."""

    def validate(self) -> None:
        self.arbiter.validate()
        require(self.policy_stale_s > 0, "policy_stale_s", "must be > 0")
        require(
            self.gripper_max_mm > self.gripper_min_mm >= 0, "gripper_max_mm", "must be > gripper_min_mm >= 0"
        )
        require(self.effort_nm > 0, "effort_nm", "must be > 0")


@dataclass(frozen=True, slots=True)
class DeployMemory:
    phase: DeployPhase = DeployPhase.WAITING
    arbiter: ArbiterMemory = field(default_factory=ArbiterMemory)
    last_seq: int = -1
    authority: str = "policy"
    branch: str = ""
    command_mm: float | None = None
    """Last gripper command sent (None before the first)."""
    hold_mm: float | None = None
    """Never-tighter floor while holding (None while running)."""
    fault: str | None = None
    refused: int = 0
    policy_gripper_mm: float = math.nan


@dataclass(frozen=True, slots=True)
class DeployOutput:
    """One tick's decision; ``command``/``state``/``action``/``events``/``intent_closed`` are what the
    control loop records (``StepRecord``)."""

    command: GripperCommand
    arm_joints_rad: tuple[float, ...] | None
    state: str
    """The reflex state (what the step record and the console show)."""
    action: str
    events: tuple[str, ...]
    intent_closed: bool
    phase: DeployPhase
    authority: str
    branch: str
    reflex_request: str | None
    policy_seq: int
    policy_gripper_mm: float


def _latched(state: ReflexState) -> bool:
    return state in LATCHED_STATES


def deploy_step(
    config: DeployConfig,
    memory: DeployMemory,
    reflex_config: ReflexConfig,
    thresholds: ReflexThresholds,
    reflex_memory: ReflexMemory,
    metrics: TactileMetrics,
    gripper: GripperState,
    feed: PolicyFeed,
    enabled: bool,
    rearm: bool,
    t_s: float,
) -> tuple[DeployMemory, ReflexMemory, DeployOutput]:
    """One 25 Hz tick of the deployment gripper path. Pure: same arguments, same result."""
    events: list[str] = []
    action = feed.action
    new_action = action is not None and action.seq != memory.last_seq

    # --- phase: e-stop / disarm win, then a latched fault, then the policy's health ----------------
    phase = memory.phase
    fault = memory.fault
    if phase is not DeployPhase.FAULT:
        if feed.error is not None:
            fault = f"policy_error:{feed.error}"
        elif action is not None and t_s - action.t_s > config.policy_stale_s:
            fault = "policy_stale"
        if fault is not None:
            phase = DeployPhase.FAULT
            events.append(f"deploy_fault:{fault.split(':', 1)[0]}")
    if phase is not DeployPhase.FAULT:
        if not enabled:
            phase = DeployPhase.HOLD
        elif action is None:
            phase = DeployPhase.WAITING
        else:
            phase = DeployPhase.RUNNING
    if phase is not memory.phase:
        events.append(f"deploy:{phase.value}")

    # --- the arbiter, once per new policy action (a policy tick) -------------------------------------
    arb_memory = memory.arbiter
    request: str | None = None
    branch = memory.branch
    authority = memory.authority
    policy_g = memory.policy_gripper_mm
    refused = memory.refused
    gripper_ok = True
    if phase is DeployPhase.RUNNING and new_action:
        assert action is not None
        policy_g = action.gripper_mm
        gripper_ok = config.gripper_min_mm <= policy_g <= config.gripper_max_mm  # NaN fails too
        if not gripper_ok:
            refused += 1
            events.append("policy_refused:gripper")
        arb_memory, decision = arbiter_step(
            config.arbiter, arb_memory, config.mode, policy_g, _latched(reflex_memory.state), None, t_s
        )
        request = decision.reflex_request
        branch = decision.branch.value
        authority = decision.authority
        if decision.branch in (ArbiterBranch.LATCH, ArbiterBranch.RELEASE):
            events.append(f"arbiter:{decision.branch.value}")

    # --- the reflex, every tick ---------------------------------------------------------------------
    intent = OperatorIntent(
        mode=ControlMode.REFLEX, leader_gripper_mm=math.nan, rearm=rearm, reflex_request=request
    )
    reflex_memory, reflex_out = reflex_step(
        reflex_config, thresholds, reflex_memory, metrics, intent, gripper, t_s
    )
    events.extend(reflex_out.events)

    # --- the gripper command ------------------------------------------------------------------------
    command_mm, hold_mm = _gripper_command(
        config, memory, phase, authority, policy_g, gripper_ok, new_action, reflex_out, gripper
    )
    effort = reflex_out.command.effort_nm if authority == "reflex" else config.effort_nm
    arm = None
    if phase is DeployPhase.RUNNING and new_action:
        assert action is not None
        arm = tuple(float(v) for v in action.joints_rad)
    memory = DeployMemory(
        phase=phase,
        arbiter=arb_memory,
        last_seq=action.seq if action is not None and phase is DeployPhase.RUNNING else memory.last_seq,
        authority=authority,
        branch=branch,
        command_mm=command_mm,
        hold_mm=hold_mm,
        fault=fault,
        refused=refused,
        policy_gripper_mm=policy_g,
    )
    out = DeployOutput(
        command=GripperCommand(command_mm, effort),
        arm_joints_rad=arm,
        state=reflex_out.state.value,
        action=reflex_out.action.value,
        events=tuple(events),
        intent_closed=reflex_out.intent_closed,
        phase=phase,
        authority=authority,
        branch=branch,
        reflex_request=request,
        policy_seq=memory.last_seq,
        policy_gripper_mm=policy_g,
    )
    return memory, reflex_memory, out


def _gripper_command(
    config: DeployConfig,
    memory: DeployMemory,
    phase: DeployPhase,
    authority: str,
    policy_g: float,
    gripper_ok: bool,
    new_action: bool,
    reflex_out: ReflexOutput,
    gripper: GripperState,
) -> tuple[float, float | None]:
    """(command_mm, hold floor) for this tick."""
    previous = memory.command_mm
    if phase is DeployPhase.RUNNING:
        if authority == "reflex":
            return reflex_out.command.position_mm, None
        if new_action and gripper_ok:
            return policy_g, None
        if previous is not None:
            return previous, None
        return _opening_or_open(config, gripper), None
    # Holding (waiting, disarmed, e-stopped, fault): never tighter than now.
    floor = memory.hold_mm
    if floor is None:
        floor = previous if previous is not None else config.gripper_max_mm
        if math.isfinite(gripper.opening_mm):
            floor = max(floor, min(config.gripper_max_mm, gripper.opening_mm))
    if authority == "reflex" and reflex_out.state in LATCHED_STATES:
        floor = max(floor, reflex_out.command.position_mm)  # the reflex may loosen, never tighten
    return floor, floor


def _opening_or_open(config: DeployConfig, gripper: GripperState) -> float:
    if math.isfinite(gripper.opening_mm):
        return max(config.gripper_min_mm, min(config.gripper_max_mm, gripper.opening_mm))
    return config.gripper_max_mm


class DeployController:
    """Holds the deployment and reflex memories; the ``ControlLoop``'s controller during a rollout.

    ``feed`` returns the policy runtime's latest ``PolicyFeed`` and ``enabled`` whether the station
    is armed and not e-stopped; both must return at once (they read latest values). The loop's
    intent provider still supplies ``rearm`` (explicit fault acknowledgement). It exposes no reflex
    ``config``/``thresholds``, so the loop refuses to write a step log for it: a deployment log could
    not be replayed without the policy's action stream."""

    def __init__(
        self,
        config: DeployConfig,
        reflex_config: ReflexConfig,
        thresholds: ReflexThresholds,
        feed: Callable[[], PolicyFeed],
        enabled: Callable[[], bool],
        initial_opening_mm: float = 70.0,
    ) -> None:
        config.validate()
        reflex_config.validate()
        self.deploy_config = config
        self._reflex_config = reflex_config
        self._thresholds = thresholds
        self._feed = feed
        self._enabled = enabled
        self._memory = DeployMemory()
        self._reflex = ReflexMemory.initial(reflex_config, initial_opening_mm)
        self.last: DeployOutput | None = None

    @property
    def memory(self) -> DeployMemory:
        return self._memory

    @property
    def reflex_memory(self) -> ReflexMemory:
        return self._reflex

    def step(
        self, metrics: TactileMetrics, intent: OperatorIntent, gripper_state: GripperState, t_s: float
    ) -> DeployOutput:
        self._memory, self._reflex, out = deploy_step(
            self.deploy_config,
            self._memory,
            self._reflex_config,
            self._thresholds,
            self._reflex,
            metrics,
            gripper_state,
            self._feed(),
            bool(self._enabled()),
            intent.rearm,
            t_s,
        )
        self.last = out
        return out

    def set_mode(self, mode: RuntimeMode) -> None:
        """Switch policy-only ↔ policy + arbiter between ticks (the next policy tick applies it)."""
        self.deploy_config = replace(self.deploy_config, mode=mode)


class ControllerSwitch:
    """The live loop's controller: the station's reflex controller, or a rollout's
    ``DeployController`` while one runs. ``use`` swaps between ticks (one reference assignment, read
    once per tick by the loop thread), so the loop itself is never rebuilt."""

    def __init__(self, default: Any) -> None:
        self.default = default
        self._active = default

    @property
    def active(self) -> Any:
        return self._active

    # The step-log header describes the station's own reflex controller (``controller.loop.header_for``).
    # A session log that contains a policy rollout replays only up to the rollout: the deploy steps
    # depend on the policy's action stream, which the log does not hold.
    @property
    def config(self) -> Any:
        return self.default.config

    @property
    def thresholds(self) -> Any:
        return self.default.thresholds

    @property
    def memory(self) -> Any:
        return self.default.memory

    @property
    def deploying(self) -> bool:
        return self._active is not self.default

    def use(self, controller: Any | None) -> None:
        """Run ``controller`` from the next tick on (None: back to the default)."""
        self._active = self.default if controller is None else controller

    def step(self, metrics: TactileMetrics, intent: OperatorIntent, gripper_state: GripperState,
             t_s: float) -> Any:
        return self._active.step(metrics, intent, gripper_state, t_s)


__all__ = [
    "LATCHED_STATES",
    "ControllerSwitch",
    "DeployConfig",
    "DeployController",
    "DeployMemory",
    "DeployOutput",
    "DeployPhase",
    "PolicyAction",
    "PolicyFeed",
    "deploy_step",
]
