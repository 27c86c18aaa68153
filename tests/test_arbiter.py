"""Tests of the deployment-time gripper arbiter (controller.arbiter, paper Algorithm 1)."""

from __future__ import annotations

import dataclasses

import pytest

from controller.arbiter import (
    Arbiter,
    ArbiterBranch,
    ArbiterConfig,
    ArbiterMemory,
    RuntimeMode,
    arbiter_step,
)
from controller.config_loader import ConfigError, from_mapping
from controller.reflex import ReflexConfig, ReflexController, ReflexState, ReflexThresholds
from controller.types import (
    ControlMode,
    GripperCommand,
    GripperState,
    OperatorIntent,
    SideMetrics,
    TactileMetrics,
)

CFG = ArbiterConfig(g_close_mm=20.0, g_open_mm=35.0, open_ticks_to_release=3, suppression_s=1.0)
ARB = RuntimeMode.POLICY_ARBITER
ONLY = RuntimeMode.POLICY_ONLY
REFLEX_CMD = GripperCommand(position_mm=41.5, effort_nm=1.0)
OPEN_G, CLOSE_G, MID_G = 60.0, 10.0, 27.0
LATCHED = ArbiterMemory(reflex_active=True, start_requested=True)


def step(memory: ArbiterMemory, g: float, *, latched: bool = False, t: float = 0.0, mode: RuntimeMode = ARB):
    return arbiter_step(CFG, memory, mode, g, latched, REFLEX_CMD, t)


# ---------------------------------------------------------------- branch 1: policy-only


def test_branch_policy_only_applies_g_directly_and_never_starts_reflex() -> None:
    memory = ArbiterMemory()
    for i, g in enumerate((OPEN_G, CLOSE_G, 0.0, MID_G, CLOSE_G)):
        memory, out = step(memory, g, latched=True, t=i * 0.1, mode=ONLY)
        assert out.branch is ArbiterBranch.POLICY_ONLY
        assert out.authority == "policy" and out.gripper_command_mm == g
        assert out.reflex_request is None and out.reflex_command is None
    assert memory == ArbiterMemory()


def test_switch_to_policy_only_while_latched_stops_reflex_once() -> None:
    memory, out = step(LATCHED, CLOSE_G, latched=True, mode=ONLY)
    assert out.branch is ArbiterBranch.POLICY_ONLY and out.reflex_request == "stop"
    memory, out = step(memory, CLOSE_G, latched=True, mode=ONLY)
    assert out.reflex_request is None


# ---------------------------------------------------------------- branch 2: release after K open ticks


def test_branch_release_after_k_consecutive_open_ticks() -> None:
    memory = LATCHED
    for i in range(CFG.open_ticks_to_release - 1):
        memory, out = step(memory, OPEN_G, latched=True, t=i * 0.1)
        assert out.branch is ArbiterBranch.REFLEX and out.authority == "reflex"
        assert memory.open_count == i + 1
    memory, out = step(memory, OPEN_G, latched=True, t=0.5)
    assert out.branch is ArbiterBranch.RELEASE
    assert out.reflex_request == "stop" and out.authority == "policy"
    assert out.gripper_command_mm == OPEN_G and out.reflex_command is None
    assert not memory.reflex_active and memory.suppressed
    assert memory.suppressed_until_s == pytest.approx(0.5 + CFG.suppression_s)
    assert memory.open_count == 0 and not memory.start_requested


def test_k_equal_one_releases_on_first_open_tick() -> None:
    cfg = dataclasses.replace(CFG, open_ticks_to_release=1)
    _, out = arbiter_step(cfg, LATCHED, ARB, OPEN_G, True, REFLEX_CMD, 0.0)
    assert out.branch is ArbiterBranch.RELEASE


def test_k_consecutive_count_is_reset_by_a_non_open_tick() -> None:
    memory = LATCHED
    memory, _ = step(memory, OPEN_G, latched=True)
    memory, _ = step(memory, OPEN_G, latched=True)
    assert memory.open_count == 2
    memory, out = step(memory, 34.9, latched=True)  # just below g_open: jitter, not open intent
    assert out.branch is ArbiterBranch.REFLEX and memory.open_count == 0
    for _ in range(CFG.open_ticks_to_release - 1):
        memory, out = step(memory, OPEN_G, latched=True)
        assert out.branch is ArbiterBranch.REFLEX
    memory, out = step(memory, OPEN_G, latched=True)
    assert out.branch is ArbiterBranch.RELEASE


def test_nan_policy_output_is_not_open_intent() -> None:
    memory = dataclasses.replace(LATCHED, open_count=CFG.open_ticks_to_release - 1)
    memory, out = step(memory, float("nan"), latched=True)
    assert out.branch is ArbiterBranch.REFLEX and memory.open_count == 0


# ---------------------------------------------------------------- branch 3: reflex executes


def test_branch_reflex_executes_reflex_command_despite_policy_jitter() -> None:
    memory = LATCHED
    for g in (CLOSE_G, MID_G, 5.0, 34.0, CLOSE_G):
        memory, out = step(memory, g, latched=True)
        assert out.branch is ArbiterBranch.REFLEX
        assert out.authority == "reflex" and out.gripper_command_mm is None
        assert out.reflex_command == REFLEX_CMD and out.reflex_request is None
    assert memory.reflex_active


def test_reflex_branch_keeps_authority_when_reflex_reports_unlatched() -> None:
    # r_t is the arbiter's latch: only the release branch clears it (e.g. a reflex fault keeps it).
    memory, out = step(LATCHED, MID_G, latched=False)
    assert out.branch is ArbiterBranch.REFLEX and memory.reflex_active


# ---------------------------------------------------------------- branch 4: suppressed open


def test_branch_suppressed_applies_g_directly_while_open() -> None:
    memory = ArbiterMemory(suppressed=True, suppressed_until_s=1.0)
    memory, out = step(memory, OPEN_G, latched=True, t=0.2)
    assert out.branch is ArbiterBranch.SUPPRESSED
    assert out.authority == "policy" and out.gripper_command_mm == OPEN_G and out.reflex_request is None
    assert memory.suppressed and not memory.reflex_active


def test_suppression_prevents_immediate_relatch() -> None:
    # A start was pending and the reflex (still opening after the stop) reports latched: without the
    # suppression branch this tick would latch in branch 5.
    memory = ArbiterMemory(suppressed=True, suppressed_until_s=1.0, start_requested=True)
    memory, out = step(memory, OPEN_G, latched=True, t=0.1)
    assert out.branch is ArbiterBranch.SUPPRESSED and out.authority == "policy"
    assert not memory.start_requested and not memory.reflex_active
    memory, out = step(memory, MID_G, latched=True, t=0.2)  # not closing: nothing re-requests a start
    assert out.branch is ArbiterBranch.DIRECT and out.authority == "policy"


def test_release_then_open_ticks_stay_with_policy_until_window_expires() -> None:
    memory = LATCHED
    for i in range(CFG.open_ticks_to_release):
        memory, out = step(memory, OPEN_G, latched=True, t=i * 0.1)
    assert out.branch is ArbiterBranch.RELEASE
    release_t = 0.2
    memory, out = step(memory, OPEN_G, latched=True, t=release_t + 0.1)
    assert out.branch is ArbiterBranch.SUPPRESSED
    memory, out = step(memory, OPEN_G, latched=True, t=release_t + CFG.suppression_s - 1e-6)
    assert out.branch is ArbiterBranch.SUPPRESSED
    memory, out = step(memory, OPEN_G, latched=True, t=release_t + CFG.suppression_s)
    assert out.branch is ArbiterBranch.DIRECT and not memory.suppressed
    assert out.authority == "policy" and out.reflex_request is None


def test_close_during_suppression_falls_through_to_start() -> None:
    # Algorithm 1 guards only open-intent ticks with s_t; a genuine close re-arms.
    memory = ArbiterMemory(suppressed=True, suppressed_until_s=1.0)
    memory, out = step(memory, CLOSE_G, latched=False, t=0.1)
    assert out.branch is ArbiterBranch.DIRECT and out.reflex_request == "start"


# ---------------------------------------------------------------- branch 5: start / latch / direct


def test_branch_latch_after_start_request() -> None:
    memory, out = step(ArbiterMemory(), CLOSE_G, latched=False)
    assert out.branch is ArbiterBranch.DIRECT and out.reflex_request == "start"
    assert out.authority == "policy" and out.gripper_command_mm == CLOSE_G
    assert memory.start_requested and not memory.reflex_active
    memory, out = step(memory, MID_G, latched=True)  # latch reported on a later tick
    assert out.branch is ArbiterBranch.LATCH and out.authority == "reflex"
    assert out.reflex_command == REFLEX_CMD and out.gripper_command_mm is None
    assert memory.reflex_active


def test_branch_latch_on_same_tick_as_start() -> None:
    memory, out = step(ArbiterMemory(), CLOSE_G, latched=True)
    assert out.branch is ArbiterBranch.LATCH and out.reflex_request == "start"
    assert memory.reflex_active


def test_branch_direct_without_start_between_thresholds() -> None:
    memory = ArbiterMemory()
    for g in (OPEN_G, MID_G, CFG.g_close_mm + 0.01):
        memory, out = step(memory, g, latched=False)
        assert out.branch is ArbiterBranch.DIRECT and out.reflex_request is None
        assert out.gripper_command_mm == g
    memory, out = step(memory, CFG.g_close_mm)
    assert out.reflex_request == "start"


def test_latched_report_without_start_request_does_not_latch() -> None:
    memory, out = step(ArbiterMemory(), MID_G, latched=True)
    assert out.branch is ArbiterBranch.DIRECT and not memory.reflex_active


def test_start_is_resent_every_close_tick_until_latched() -> None:
    memory = ArbiterMemory()
    requests = []
    for _ in range(3):
        memory, out = step(memory, CLOSE_G, latched=False)
        requests.append(out.reflex_request)
    assert requests == ["start", "start", "start"]


# ---------------------------------------------------------------- class, config, integration


def test_arbiter_class_matches_pure_function_and_mode_switch() -> None:
    arbiter = Arbiter(CFG)
    memory = ArbiterMemory()
    sequence = [(CLOSE_G, False), (CLOSE_G, True), (MID_G, True), (OPEN_G, True), (OPEN_G, True),
                (OPEN_G, True), (OPEN_G, True), (CLOSE_G, False)]
    for i, (g, latched) in enumerate(sequence):
        memory, expected = step(memory, g, latched=latched, t=i * 0.1)
        assert arbiter.step(g, latched, REFLEX_CMD, i * 0.1) == expected
    assert arbiter.memory == memory
    arbiter.mode = ONLY
    assert arbiter.step(CLOSE_G, True, REFLEX_CMD, 1.0).branch is ArbiterBranch.POLICY_ONLY
    arbiter.reset()
    assert arbiter.memory == ArbiterMemory()


@pytest.mark.parametrize(("overrides", "field"), [
    ({"g_close_mm": 40.0, "g_open_mm": 35.0}, "g_open_mm"),
    ({"g_close_mm": 35.0, "g_open_mm": 35.0}, "g_open_mm"),
    ({"open_ticks_to_release": 0}, "open_ticks_to_release"),
    ({"suppression_s": -1.0}, "suppression_s"),
    ({"g_close_mm": -1.0}, "g_close_mm"),
    ({"k": 3}, "k"),
])
def test_arbiter_config_validation_names_the_field(overrides: dict, field: str) -> None:
    with pytest.raises(ConfigError) as exc:
        from_mapping(ArbiterConfig, overrides, "arbiter")
    assert exc.value.field == f"arbiter.{field}"


def test_default_config_is_valid() -> None:
    ArbiterConfig().validate()
    Arbiter(ArbiterConfig())


def _contact(fn: float, t: float) -> TactileMetrics:
    side = SideMetrics(fn, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, False, 0, t)
    return TactileMetrics(side, side)


def test_arbiter_drives_reflex_through_a_grasp_and_release() -> None:
    """Wire arbiter requests into the reflex intent: start = leader closed, stop = leader open."""
    reflex_cfg = ReflexConfig()
    reflex = ReflexController(reflex_cfg, ReflexThresholds.default(reflex_cfg))
    arbiter = Arbiter(CFG)
    leader_mm = 70.0
    out = None
    policy = [OPEN_G] * 3 + [CLOSE_G] * 2 + [MID_G, CLOSE_G, 34.0] * 4 + [OPEN_G] * 4
    authorities = []
    for i, g in enumerate(policy):
        t = i * 0.04
        latched = reflex.state is not ReflexState.IDLE
        decision = arbiter.step(g, latched, out.command if out else None, t)
        if decision.reflex_request == "start":
            leader_mm = 0.0
        elif decision.reflex_request == "stop":
            leader_mm = 70.0
        fn = 2.4 if i >= 6 else 0.0
        intent = OperatorIntent(mode=ControlMode.REFLEX, leader_gripper_mm=leader_mm)
        out = reflex.step(_contact(fn, t), intent, GripperState(50.0, 0.5, t), t)
        authorities.append((decision.branch, decision.authority, out.state))
    branches = [a[0] for a in authorities]
    assert branches[:3] == [ArbiterBranch.DIRECT] * 3
    assert ArbiterBranch.LATCH in branches
    latch_at = branches.index(ArbiterBranch.LATCH)
    # Policy jitter (mid and near-open values) never takes the gripper back while latched.
    release_at = branches.index(ArbiterBranch.RELEASE)
    assert all(b is ArbiterBranch.REFLEX for b in branches[latch_at + 1:release_at])
    assert release_at == len(policy) - 2  # the (K=3)th consecutive open tick
    assert ReflexState.HOLDING in {a[2] for a in authorities}
    assert authorities[-1][2] is ReflexState.RELEASING
