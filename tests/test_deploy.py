"""The deployment gripper path (controller.deploy): policy-only and policy + arbiter on the 25 Hz loop.

A small closed loop stands in for the follower: the measured opening follows the command at a finite
speed and the tactile F_n rises linearly once the fingers are inside a 50 mm cup, so the reflex sees
onset, a hold band and the cup's resistance exactly as the controller would on the robot.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from controller.arbiter import ArbiterConfig, RuntimeMode
from controller.deploy import DeployConfig, DeployController, DeployPhase, PolicyAction, PolicyFeed
from controller.loop import ControlLoop, LoopConfig, LoopError
from controller.reflex import ReflexConfig, ReflexState, ReflexThresholds
from controller.types import (
    ControlMode,
    GripperCommand,
    GripperState,
    OperatorIntent,
    SideMetrics,
    TactileMetrics,
)

CUP_MM = 50.0
FN_PER_MM = 1.0
PERIOD_S = 0.04
ARB = ArbiterConfig(g_close_mm=55.0, g_open_mm=65.0, open_ticks_to_release=3, suppression_s=1.0)
JOINTS = (0.1, 1.0, -1.0, 0.0, 0.2, 0.0)


class Bench:
    """Gripper + tactile model, a policy feed set by the test, and the controller under test."""

    def __init__(self, mode: RuntimeMode = RuntimeMode.POLICY_ARBITER, speed_mm_s: float = 100.0) -> None:
        self.opening_mm = 70.0
        self.speed_mm_s = speed_mm_s
        self.commands: list[GripperCommand] = []
        self.arm: list[tuple[float, ...]] = []
        self.feed = PolicyFeed()
        self.enabled = True
        self.t_s = 0.0
        self.seq = 0
        self.rearm = False
        reflex = ReflexConfig()
        self.controller = DeployController(
            DeployConfig(mode=mode, arbiter=ARB), reflex, ReflexThresholds.default(reflex),
            feed=lambda: self.feed, enabled=lambda: self.enabled,
        )
        self.loop = ControlLoop(
            LoopConfig(period_s=PERIOD_S, realtime=False, spin_s=0.0), self.controller,
            tactile=self.metrics, intent=self.intent, gripper=self.gripper, actuate=self.actuate,
            actuate_arm=self.arm.append, clock=lambda: self.t_s, sleep=lambda _s: None,
        )

    def fn(self) -> float:
        return max(0.0, CUP_MM - self.opening_mm) * FN_PER_MM

    def metrics(self) -> TactileMetrics:
        side = SideMetrics(self.fn(), 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, False, 0, self.t_s)
        return TactileMetrics(side, side)

    def intent(self) -> OperatorIntent:
        rearm, self.rearm = self.rearm, False
        return OperatorIntent(ControlMode.REFLEX, math.nan, rearm=rearm)

    def gripper(self) -> GripperState:
        return GripperState(self.opening_mm, 0.0, self.t_s)

    def actuate(self, cmd: GripperCommand) -> None:
        self.commands.append(cmd)
        self.target_mm = cmd.position_mm

    def policy(self, gripper_mm: float) -> None:
        self.seq += 1
        self.feed = PolicyFeed(PolicyAction(self.seq, self.t_s, JOINTS, gripper_mm))

    def tick(self, g: float | None = None):
        if g is not None:
            self.policy(g)
        record = self.loop.run_steps(1)[0]
        # The fingers move towards the command; the cup wall stops them 3 mm inside (soft wall).
        step = self.speed_mm_s * PERIOD_S
        target = max(self.target_mm, CUP_MM - 3.0)
        self.opening_mm += max(-step, min(step, target - self.opening_mm))
        self.t_s += PERIOD_S
        return record, self.controller.last

    def run(self, gs: list[float]):
        return [self.tick(g) for g in gs]


# ------------------------------------------------------------------ policy-only


def test_policy_only_sends_the_policy_gripper_and_arm_targets() -> None:
    bench = Bench(RuntimeMode.POLICY_ONLY)
    out = bench.run([70.0, 60.0, 40.0, 30.0])
    assert [o.command.position_mm for _, o in out] == [70.0, 60.0, 40.0, 30.0]
    assert all(o.authority == "policy" and o.branch == "policy_only" for _, o in out)
    assert bench.arm == [JOINTS] * 4
    assert all(o.state == "idle" for _, o in out)  # the reflex is never started


def test_arm_target_only_on_a_new_action() -> None:
    bench = Bench(RuntimeMode.POLICY_ONLY)
    bench.tick(70.0)
    bench.tick()  # the same action again: nothing new for the arm, gripper command held
    _, out = bench.tick()
    assert bench.arm == [JOINTS]
    assert out.command.position_mm == 70.0


def test_waiting_for_the_first_action_never_moves_anything() -> None:
    bench = Bench()
    for _ in range(3):
        _, out = bench.tick()
        assert out.phase is DeployPhase.WAITING and out.command.position_mm == 70.0
    assert bench.arm == []


# ------------------------------------------------------------------ policy + arbiter


def test_policy_closes_early_the_reflex_approaches_and_holds() -> None:
    """The policy says 'close' (g=0) with the fingers wide open: the reflex takes the gripper and
    approaches at its own speed until onset, then holds in the band — never the policy's 0 mm."""
    bench = Bench()
    out = bench.run([0.0] * 60)
    branches = [o.branch for _, o in out]
    assert branches[0] == "direct" and out[0][1].reflex_request == "start"
    assert "latch" in branches
    latch = branches.index("latch")
    assert all(o.authority == "reflex" for _, o in out[latch:])
    assert min(o.command.position_mm for _, o in out[latch:]) > CUP_MM - 4.0
    assert out[-1][1].state == ReflexState.HOLDING.value
    assert ReflexConfig().hold_band_low - 0.3 <= bench.fn() <= ReflexConfig().hold_band_high + 0.3


def test_policy_closes_late_gripper_follows_policy_until_close_intent() -> None:
    bench = Bench()
    opens = [70.0, 68.0, 66.0, 60.0, 58.0]  # between the thresholds or open: no start
    out = bench.run(opens + [50.0] * 40)
    for (_, o), g in zip(out[: len(opens)], opens, strict=True):
        assert o.authority == "policy" and o.command.position_mm == g and o.reflex_request is None
    assert out[len(opens)][1].reflex_request == "start"
    assert out[-1][1].authority == "reflex" and out[-1][1].state == ReflexState.HOLDING.value


def test_policy_reopening_mid_hold_needs_k_consecutive_open_ticks() -> None:
    bench = Bench()
    bench.run([0.0] * 70)
    # Two open ticks, then a close tick: jitter, the reflex keeps the gripper.
    out = bench.run([70.0, 70.0, 40.0])
    assert all(o.authority == "reflex" and o.branch == "reflex" for _, o in out)
    assert out[-1][1].state == ReflexState.HOLDING.value
    out = bench.run([70.0, 70.0, 70.0])
    assert [o.branch for _, o in out] == ["reflex", "reflex", "release"]
    release = out[-1][1]
    assert release.reflex_request == "stop" and release.authority == "policy"
    assert release.command.position_mm == 70.0
    assert release.state == ReflexState.RELEASING.value


def test_suppression_window_after_release() -> None:
    bench = Bench()
    bench.run([0.0] * 70 + [70.0] * 3)
    # The reflex still reports 'releasing' → it is not latched; open ticks inside the window are
    # applied directly (suppressed), then the window expires and plain direct ticks follow.
    n = int(ARB.suppression_s / PERIOD_S)
    out = bench.run([70.0] * (n + 3))
    assert all(o.branch == "suppressed" for _, o in out[: n - 1])
    assert out[-1][1].branch == "direct"
    assert all(o.authority == "policy" and o.command.position_mm == 70.0 for _, o in out)
    # A genuine close after the release re-arms the reflex at once (suppression guards open ticks).
    out = bench.run([0.0] * 3)
    assert out[0][1].reflex_request == "start"


def test_switching_back_to_policy_only_stops_the_reflex() -> None:
    bench = Bench()
    bench.run([0.0] * 70)
    assert bench.controller.last.authority == "reflex"
    bench.controller.set_mode(RuntimeMode.POLICY_ONLY)
    out = bench.run([45.0, 45.0])
    assert out[0][1].reflex_request == "stop" and out[0][1].branch == "policy_only"
    assert out[0][1].command.position_mm == 45.0 and out[0][1].authority == "policy"
    assert out[0][1].state == ReflexState.RELEASING.value
    assert out[1][1].reflex_request is None


# ------------------------------------------------------------------ e-stop, disarm, policy faults


@pytest.mark.parametrize("mode", [RuntimeMode.POLICY_ONLY, RuntimeMode.POLICY_ARBITER])
def test_disarm_during_rollout_freezes_never_tighter(mode: RuntimeMode) -> None:
    bench = Bench(mode, speed_mm_s=20.0)
    bench.run([70.0, 30.0])  # the fingers are now travelling towards 30 mm (or the reflex closes)
    arm_before = len(bench.arm)
    bench.enabled = False
    opening = bench.opening_mm
    out = bench.run([0.0] * 20)  # the policy keeps asking to close
    assert len(bench.arm) == arm_before
    assert all(o.phase is DeployPhase.HOLD for _, o in out)
    cmds = [o.command.position_mm for _, o in out]
    assert cmds[0] >= opening - 1e-9 and cmds == sorted(cmds)  # never tighter than at the disarm


def test_estop_mid_hold_keeps_the_grasp_and_drops_policy_targets() -> None:
    bench = Bench()
    bench.run([0.0] * 70)
    held = bench.controller.last.command.position_mm
    bench.enabled = False
    arm_before = len(bench.arm)
    out = bench.run([0.0] * 10 + [70.0] * 10)
    assert len(bench.arm) == arm_before
    assert all(o.command.position_mm >= held - 1e-9 for _, o in out)
    assert all(o.reflex_request is None for _, o in out)  # no arbiter ticks while held


def test_policy_error_latches_a_fault_and_never_tightens() -> None:
    bench = Bench(RuntimeMode.POLICY_ONLY, speed_mm_s=20.0)
    bench.run([70.0, 20.0])
    bench.feed = dataclasses.replace(bench.feed, error="RuntimeError: boom")
    opening = bench.opening_mm
    _, out = bench.tick()
    assert out.phase is DeployPhase.FAULT and "deploy_fault:policy_error" in out.events
    assert out.command.position_mm >= opening
    bench.feed = PolicyFeed()  # even a recovered feed does not resume the latched fault
    out = bench.run([0.0] * 10)
    assert all(o.phase is DeployPhase.FAULT and o.command.position_mm >= opening for _, o in out)
    assert bench.controller.memory.fault.startswith("policy_error")


def test_stale_policy_is_a_fault() -> None:
    bench = Bench(RuntimeMode.POLICY_ONLY)
    bench.tick(60.0)
    n = int(DeployConfig().policy_stale_s / PERIOD_S) + 2
    out = bench.run([None] * n)
    assert out[-1][1].phase is DeployPhase.FAULT and bench.controller.memory.fault == "policy_stale"
    assert all(o.command.position_mm == 60.0 for _, o in out)


def test_out_of_range_gripper_target_is_refused_not_clamped() -> None:
    bench = Bench(RuntimeMode.POLICY_ONLY)
    bench.tick(50.0)
    _, out = bench.tick(72.5)
    assert out.command.position_mm == 50.0 and "policy_refused:gripper" in out.events
    _, out = bench.tick(math.nan)
    assert out.command.position_mm == 50.0
    assert bench.controller.memory.refused == 2
    assert bench.arm[-1] == JOINTS  # the arm part of the action still goes (the follower checks it)


def test_deploy_controller_refuses_a_step_log(tmp_path) -> None:
    reflex = ReflexConfig()
    controller = DeployController(DeployConfig(), reflex, ReflexThresholds.default(reflex),
                                  feed=PolicyFeed, enabled=lambda: True)
    loop = ControlLoop(LoopConfig(period_s=PERIOD_S, realtime=False, spin_s=0.0,
                                  log_path=tmp_path / "log.csv"), controller,
                       tactile=lambda: None, intent=lambda: None, gripper=lambda: None,
                       actuate=lambda _c: None)
    with pytest.raises(LoopError):
        loop.run_steps(1)


def test_rollout_is_deterministic() -> None:
    gs = [70.0] * 5 + [0.0] * 40 + [70.0, 40.0] * 3 + [70.0] * 30
    runs = []
    for _ in range(2):
        bench = Bench()
        runs.append([(o.command, o.branch, o.state, o.events) for _, o in bench.run(gs)])
    assert runs[0] == runs[1]


def test_reflex_request_input_starts_and_stops_the_reflex() -> None:
    from controller.reflex import ReflexController

    reflex = ReflexController(ReflexConfig(), ReflexThresholds.default())
    side = SideMetrics(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False, 0, 0.0)
    metrics = TactileMetrics(side, side)
    g = GripperState(70.0, 0.0, 0.0)
    out = reflex.step(metrics, OperatorIntent(ControlMode.REFLEX, math.nan, reflex_request="start"), g, 0.0)
    assert out.state is ReflexState.CLOSING and out.intent_closed
    out = reflex.step(metrics, OperatorIntent(ControlMode.REFLEX, math.nan), g, 0.04)
    assert out.state is ReflexState.CLOSING  # the latch holds without a new request
    out = reflex.step(metrics, OperatorIntent(ControlMode.REFLEX, math.nan, reflex_request="stop"), g, 0.08)
    assert out.state in (ReflexState.RELEASING, ReflexState.IDLE) and not out.intent_closed
