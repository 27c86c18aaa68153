"""Policy runtime (controller.policy_runtime): schedules, ensembling, the policy thread, replay policy,
and the 25 Hz loop staying on time while a policy raises or is slow."""

from __future__ import annotations

import itertools
import math
import threading
import time

import numpy as np
import pytest

from controller.arbiter import RuntimeMode
from controller.deploy import DeployConfig, DeployController, DeployPhase
from controller.loop import ControlLoop, LoopConfig
from controller.policy_runtime import (
    ACT_SCHEDULE,
    PI05_SCHEDULE,
    PolicyOutputError,
    PolicyRunner,
    PolicyThread,
    ReplayPolicy,
    RolloutSchedule,
    TemporalEnsembler,
    observation,
    resample_chunk,
    schedule_for,
)
from controller.reflex import ReflexConfig, ReflexThresholds
from controller.types import ControlMode, Frame, GripperState, OperatorIntent, SideMetrics, TactileMetrics


def _ramp(n: int = 90) -> np.ndarray:
    """A recorded 3 s demonstration at 30 fps: joints drift, the gripper closes 70 → 40 mm."""
    t = np.arange(n) / 30.0
    joints = np.stack([0.1 * t, 1.0 + 0.05 * t, -1.0 + 0.0 * t, 0 * t, 0.2 + 0 * t, 0 * t], axis=1)
    gripper = np.clip(70.0 - 15.0 * t, 40.0, 70.0)[:, None]
    return np.concatenate([joints, gripper], axis=1).astype(np.float32)


def _obs(t: float) -> dict[str, np.ndarray]:
    return observation(np.zeros(7), {}, (), t)


class CountingPolicy:
    """Replay with a record of the rollout times it was queried at (the schedule's visible effect)."""

    def __init__(self, inner: ReplayPolicy, delay_s: float = 0.0, fail_after: int | None = None) -> None:
        self.inner = inner
        self.spec = inner.spec
        self.delay_s = delay_s
        self.fail_after = fail_after
        self.calls: list[float] = []

    def predict_chunk(self, obs):
        self.calls.append(float(obs["timestamp"]))
        if self.fail_after is not None and len(self.calls) > self.fail_after:
            raise RuntimeError("inference failed")
        if self.delay_s:
            time.sleep(self.delay_s)
        return self.inner.predict_chunk(obs)


def test_temporal_ensembler_matches_act_weights() -> None:
    ens = TemporalEnsembler(chunk_size=4, m=0.5)
    chunks = [np.full((4, 7), float(k)) + np.arange(4)[:, None] * 10 for k in range(6)]
    out = [ens.update(c) for c in chunks]
    # Step 5: predictions from chunks 2..5 (ages 3..0), oldest first.
    preds = np.array([chunks[k][5 - k] for k in range(2, 6)])
    w = np.exp(-0.5 * np.arange(4))
    assert out[5] == pytest.approx((w[:, None] * preds).sum(0) / w.sum())
    assert out[0] == pytest.approx(chunks[0][0])
    ens.reset()
    assert ens.update(chunks[3]) == pytest.approx(chunks[3][0])


def test_chunk_schedule_queries_once_per_ten_actions_in_order() -> None:
    replay = ReplayPolicy(_ramp(), fps=30.0, step_s=PI05_SCHEDULE.period_s, chunk_size=10)
    policy = CountingPolicy(replay)
    runner = PolicyRunner(policy, PI05_SCHEDULE)
    period = PI05_SCHEDULE.period_s
    actions = [runner.step(k * period, lambda k=k: _obs(k * period)) for k in range(25)]
    assert runner.queries == 3 and policy.calls == pytest.approx([0.0, 10 * period, 20 * period])
    assert [a.queried for a in actions[:11]] == [True] + [False] * 9 + [True]
    assert [a.seq for a in actions] == list(range(1, 26))
    # The executed actions follow the recording at its own speed.
    for k, a in enumerate(actions):
        expected = replay.actions[min(round(k * period * 30.0), len(replay.actions) - 1)]
        assert a.gripper_mm == pytest.approx(float(expected[6]), abs=0.51)  # within one frame


def test_ensemble_schedule_queries_every_tick_and_smooths() -> None:
    replay = ReplayPolicy(_ramp(), fps=30.0, step_s=ACT_SCHEDULE.period_s, chunk_size=8)
    runner = PolicyRunner(replay, ACT_SCHEDULE)
    period = ACT_SCHEDULE.period_s
    actions = [runner.step(k * period, lambda k=k: _obs(k * period)) for k in range(20)]
    assert runner.queries == 20 and all(a.queried for a in actions)
    grip = [a.gripper_mm for a in actions]
    assert grip[0] == 70.0 and all(b <= a + 1e-6 for a, b in itertools.pairwise(grip))
    assert 40.0 <= grip[-1] < 70.0


def test_resample_chunk_puts_entries_on_the_tick_grid() -> None:
    chunk = np.arange(30, dtype=np.float64)[:, None] * np.ones((1, 7))  # entry i = i (1/30 s apart)
    on_ticks = resample_chunk(chunk, 1 / 30, 1 / 15)
    assert on_ticks[:, 0].tolist() == pytest.approx(np.arange(0, 30, 2).tolist())  # 15 ticks covered
    on_20hz = resample_chunk(chunk, 1 / 30, 1 / 20)  # between entries: linear interpolation
    assert on_20hz[:, 0].tolist() == pytest.approx((np.arange(20) * 1.5).tolist())
    assert resample_chunk(chunk, None, 1 / 15) is chunk and resample_chunk(chunk, 1 / 15, 1 / 15) is chunk


def _recorded_at(actions: np.ndarray, t_s: float) -> np.ndarray:
    x = np.clip(t_s * 30.0, 0, len(actions) - 1)
    return np.array([np.interp(x, np.arange(len(actions)), actions[:, j]) for j in range(7)])


@pytest.mark.parametrize("schedule", [ACT_SCHEDULE, PI05_SCHEDULE], ids=["act", "pi05"])
def test_a_chunk_at_the_dataset_rate_is_executed_at_its_recorded_speed(schedule: RolloutSchedule) -> None:
    """A trained policy's chunk holds one action per dataset frame (1/30 s), whatever the schedule's
    rate: at 15 Hz (ACT) or 20 Hz (pi0.5) entry i is still the action for i/30 s after the
    observation. Fed one entry per tick, the plan ran at half (two thirds) speed and the rollouts of
    the default experiment never reached the release within the trial."""
    demo = _ramp()
    policy = ReplayPolicy(demo, fps=30.0, step_s=1 / 30, chunk_size=30)  # spaced like a trained chunk
    assert policy.spec.action_period_s == pytest.approx(1 / 30)
    runner = PolicyRunner(policy, schedule)
    period = schedule.period_s
    for k in range(30):
        action = runner.step(k * period, lambda k=k: _obs(k * period))
        expected = _recorded_at(demo, k * period)
        assert action.gripper_mm == pytest.approx(expected[6], abs=1e-3)
        assert action.joints_rad[0] == pytest.approx(expected[0], abs=1e-5)


def test_bad_policy_output_is_an_error_not_an_action() -> None:
    class Broken:
        spec = ReplayPolicy(_ramp(), 30.0, 0.05).spec

        def __init__(self, out):
            self.out = out

        def predict_chunk(self, obs):
            return self.out

    for bad in (np.zeros((10, 6)), np.full((10, 7), np.nan), np.zeros(7)):
        with pytest.raises(PolicyOutputError):
            PolicyRunner(Broken(bad), PI05_SCHEDULE).step(0.0, lambda: _obs(0.0))


def test_schedule_validation_and_presets() -> None:
    assert schedule_for("act").rate_hz == 15.0 and schedule_for("pi05").n_action_steps == 10
    assert schedule_for("act", {"rate_hz": 10.0}).rate_hz == 10.0
    with pytest.raises(ValueError):
        schedule_for("nope")
    from controller.config_loader import ConfigError

    with pytest.raises(ConfigError):
        RolloutSchedule("chunk", 0.0).validate()


def test_observation_converts_bgr_to_rgb_and_names_missing_frames() -> None:
    image = np.zeros((4, 4, 3), np.uint8)
    image[..., 0] = 255  # blue in BGR
    obs = observation(np.arange(7), {"front": Frame(image, 0, 0.0)}, ("observation.images.front",), 1.5)
    assert obs["observation.images.front"][0, 0].tolist() == [0, 0, 255]
    assert obs["observation.state"].dtype == np.float32 and float(obs["timestamp"]) == 1.5
    with pytest.raises(KeyError, match="wrist"):
        observation(np.arange(7), {}, ("observation.images.wrist",), 0.0)


def test_policy_thread_runs_at_the_schedule_rate() -> None:
    replay = ReplayPolicy(_ramp(), fps=30.0, step_s=PI05_SCHEDULE.period_s)
    thread = PolicyThread(PolicyRunner(replay, PI05_SCHEDULE), _obs)
    thread.start()
    time.sleep(1.0)
    stats = thread.stats()
    assert thread.stop()
    assert stats.error is None and stats.actions >= 10  # ~20 expected; loose on a loaded machine
    assert 8.0 <= stats.rate_hz <= 25.0
    assert thread.feed().action is not None and thread.feed().action.seq == thread.stats().actions


# ------------------------------------------------------------------ the loop with a failing policy


class _Rig:
    """Paced 25 Hz loop on the wall clock with a DeployController fed by a PolicyThread."""

    def __init__(self, policy, mode=RuntimeMode.POLICY_ONLY) -> None:
        self.thread = PolicyThread(PolicyRunner(policy, PI05_SCHEDULE), _obs)
        reflex = ReflexConfig()
        self.controller = DeployController(DeployConfig(mode=mode, policy_stale_s=0.3), reflex,
                                           ReflexThresholds.default(reflex), feed=self.thread.feed,
                                           enabled=lambda: True)
        self.commands: list[float] = []
        self.loop = ControlLoop(
            LoopConfig(period_s=0.04, realtime=False),
            self.controller,
            tactile=lambda: TactileMetrics(self._side(), self._side()),
            intent=lambda: OperatorIntent(ControlMode.REFLEX, math.nan),
            gripper=lambda: GripperState(self.commands[-1] if self.commands else 70.0, 0.0, time.monotonic()),
            actuate=lambda c: self.commands.append(c.position_mm),
        )

    @staticmethod
    def _side() -> SideMetrics:
        return SideMetrics(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False, 0, time.monotonic())

    def run(self, ticks: int) -> float:
        self.thread.start()
        t0 = time.monotonic()
        self.loop.run_paced(ticks)
        wall = time.monotonic() - t0
        self.thread.stop()
        return wall


@pytest.mark.parametrize("kind", ["raises", "slow"])
def test_loop_keeps_its_rate_and_gripper_never_closes_further(kind: str) -> None:
    replay = ReplayPolicy(_ramp(), fps=30.0, step_s=PI05_SCHEDULE.period_s)
    # "raises" fails on its third query (~1 s in); "slow" is healthy until the timer below.
    policy = CountingPolicy(replay, fail_after=2 if kind == "raises" else None)
    rig = _Rig(policy)
    if kind == "slow":
        # Healthy for a while, then every query takes 2 s: far past the 0.3 s staleness horizon.
        threading.Timer(0.6, lambda: setattr(policy, "delay_s", 2.0)).start()
    ticks = 50
    wall = rig.run(ticks)
    assert rig.loop.steps == ticks
    assert wall < ticks * 0.04 * 1.5  # paced, not held up by the policy thread
    memory = rig.controller.memory
    assert memory.phase is DeployPhase.FAULT
    fault_at = next(i for i, r in enumerate(rig.loop.history())
                    if any(e.startswith("deploy_fault") for e in r.events))
    before, after = rig.commands[fault_at - 1], rig.commands[fault_at:]
    assert after and all(c >= before - 1e-9 for c in after)  # never tighter than before the fault
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(after))
    assert before < 70.0  # the policy had been closing: holding still is the meaningful case
    if kind == "raises":
        assert "RuntimeError: inference failed" in memory.fault
    else:
        assert memory.fault == "policy_stale"
