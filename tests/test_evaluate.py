"""Headless evaluation (``reflex-station evaluate``) and policy rollouts in the simulated station.

One recorded reflex-mode demonstration (``collect``) is the policy source: the replay policy plays its
realized actions back. When the trainer's ``policy.inference`` is importable, a tiny checkpoint is
trained on the same demonstration and evaluated through ``load_policy`` as well.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from controller.arbiter import ArbiterConfig, RuntimeMode
from controller.policy_runtime import PI05_SCHEDULE
from controller.sim.policy_episode import PolicyEpisodeRunner, RolloutConfig
from policy.deploy.checkpoints import CheckpointError, load_checkpoint
from policy.deploy.evaluate import trial_episode_config, wilson

DEMO_SEED = 3
ARBITER = ArbiterConfig(g_close_mm=60.0, g_open_mm=66.0)
"""The demonstration holds the plastic cup at ~55-56 mm: close intent must lie above that."""


def _cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """A station data dir with one recorded reflex-mode demonstration (scene seed DEMO_SEED)."""
    out = tmp_path_factory.mktemp("demo")
    proc = _cli("collect", "--mode", "reflex", "--episodes", "1", "--seed", str(DEMO_SEED), "--out", str(out),
                "--no-tactile-video")
    assert proc.returncode == 0, proc.stderr
    return out / "datasets" / "sim_reflex_plastic_cup"


def _rollout(policy, mode: RuntimeMode):
    config = trial_episode_config(DEMO_SEED, 0, "id")
    runner = PolicyEpisodeRunner(config, policy, PI05_SCHEDULE,
                                 RolloutConfig(mode=mode, arbiter=ARBITER, camera_images=False))
    result = runner.run()
    return runner, result


def _comparable(result) -> dict:
    d = result.as_dict()
    for key in ("wall_s", "speed_factor", "mode"):
        d.pop(key)
    return d


def test_replay_rollouts_are_paired_deterministic_and_the_arbiter_takes_the_grasp(demo: Path) -> None:
    policy = load_checkpoint(f"replay:{demo}", PI05_SCHEDULE.period_s)
    only_runner, only = _rollout(policy, RuntimeMode.POLICY_ONLY)
    arb_runner, arb = _rollout(policy, RuntimeMode.POLICY_ARBITER)
    # Paired: both modes saw the very same scene.
    assert only_runner.scenario == arb_runner.scenario
    assert only.mode == "policy" and arb.mode == "policy_arbiter"
    # Replaying the demonstration in its own scene picks the cup up and puts it down in both modes.
    assert only.outcome.lifted and arb.outcome.lifted
    assert only_runner.stats.reflex_latches == 0
    assert arb_runner.stats.reflex_latches >= 1 and arb_runner.stats.reflex_releases >= 1
    assert arb.regime.cq_frames > 0 and arb.outcome.max_force_n < 0.5  # the reflex held it gently
    # Determinism: the same trial again gives the same result, to the last digit.
    _, again = _rollout(policy, RuntimeMode.POLICY_ARBITER)
    assert _comparable(again) == _comparable(arb)


def test_disturbance_is_armed_when_the_held_cup_reaches_the_place_target(demo: Path) -> None:
    policy = load_checkpoint(f"replay:{demo}", PI05_SCHEDULE.period_s)
    config = trial_episode_config(DEMO_SEED, 0, "disturbance")
    runner = PolicyEpisodeRunner(config, policy, PI05_SCHEDULE,
                                 RolloutConfig(mode=RuntimeMode.POLICY_ARBITER, arbiter=ARBITER,
                                               camera_images=False))
    result = runner.run()
    assert result.disturbance and result.outcome.lifted
    assert result.disturbance_peak_n is not None and result.disturbance_peak_n > 0


def test_evaluate_cli_records_trials_for_labeling(demo: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    proc = _cli("evaluate", "--checkpoint", f"replay:{demo}#0", "--trials", "1", "--condition", "id",
                "--arbiter", "on", "--seed", str(DEMO_SEED), "--schedule", "pi05", "--g-close-mm", "60",
                "--g-open-mm", "66", "--out", str(out), "--no-tactile-video")
    assert proc.returncode == 0, proc.stderr
    assert "policy_arbiter" in proc.stdout and "95% CI" in proc.stdout
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert len(rows) == 1 and rows[0]["seed"] == str(DEMO_SEED) and rows[0]["mode"] == "policy_arbiter"
    summary = json.loads((out / "summary.json").read_text())
    stable = summary["summary"]["stable"]
    assert stable == wilson(stable["count"], 1)
    assert summary["command"]["checkpoint_id"] == "replay:sim_reflex_plastic_cup#0"
    # The trial is an episode in the index, with its mode, checkpoint and suggested outcome.
    from storage.index import default_url, open_index
    from storage.index.models import Episode

    index = open_index(default_url(out))
    try:
        with index.session() as session:
            episodes = session.query(Episode).all()
            assert len(episodes) == 1
            ep = episodes[0]
            assert ep.mode == "policy_arbiter" and ep.seed == DEMO_SEED and ep.condition == "id"
            assert ep.suggested_outcome == rows[0]["label"]
            assert ep.operator == "policy:replay:sim_reflex_plastic_cup#0"
            assert ep.cq_frames is not None
    finally:
        index.close()
    from storage.reader import DatasetReader

    meta = DatasetReader(out / "datasets" / "eval_id").episode(0).metadata
    assert meta.extra["checkpoint_id"] == "replay:sim_reflex_plastic_cup#0" and meta.extra["trial"] == 0


def test_wilson_interval_is_statsmodels() -> None:
    from statsmodels.stats.proportion import proportion_confint

    assert wilson(7, 20)["ci95"] == pytest.approx(list(proportion_confint(7, 20, method="wilson")))
    assert wilson(0, 20)["ci95"][0] == 0.0 and wilson(0, 0)["rate"] is None


def test_trial_scene_depends_only_on_seed_trial_and_condition() -> None:
    a, b = trial_episode_config(5, 2, "disturbance"), trial_episode_config(5, 2, "disturbance")
    assert a == b and a.seed == 7 and a.disturbance and a.object_name == "plastic_cup"
    assert trial_episode_config(5, 0, "ood").object_name == "paper_cup"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--checkpoint", "/nonexistent/ckpt"], "does not exist"),
        (["--checkpoint", "replay:/nonexistent"], "not a directory"),
        (["--checkpoint", "replay:/tmp", "--trials", "0"], "at least 1"),
        (["--checkpoint", "replay:/tmp", "--g-close-mm", "70", "--g-open-mm", "60"], "g_open_mm"),
    ],
)
def test_evaluate_bad_arguments_exit_2_with_one_line(args: list[str], message: str) -> None:
    proc = _cli("evaluate", *args, timeout=120)
    assert proc.returncode == 2
    assert message in proc.stderr.strip().splitlines()[-1]  # one error line (after argparse's usage)


def test_replay_of_a_missing_episode_is_a_checkpoint_error(demo: Path) -> None:
    with pytest.raises(CheckpointError, match="no episode 5"):
        load_checkpoint(f"replay:{demo}#5", 0.05)


@pytest.mark.skipif(importlib.util.find_spec("policy.inference") is None
                    or importlib.util.find_spec("policy.train") is None,
                    reason="the trainer (policy.inference / policy.train) is not in this tree")
def test_evaluate_a_trained_checkpoint_through_load_policy(tmp_path: Path) -> None:
    # The trainer's train/validation split needs two episodes.
    proc = _cli("collect", "--mode", "reflex", "--episodes", "2", "--seed", str(DEMO_SEED), "--out",
                str(tmp_path / "data"), "--no-tactile-video")
    assert proc.returncode == 0, proc.stderr
    run = tmp_path / "run"
    proc = _cli("train", "--dataset", str(tmp_path / "data" / "datasets" / "sim_reflex_plastic_cup"),
                "--preset", "cpu", "--steps", "2", "--batch", "2", "--seed", "0", "--out", str(run))
    assert proc.returncode == 0, proc.stderr
    # pi05 schedule: 2 queries/s keeps a CPU-trained ACT's inference cost small in the suite.
    proc = _cli("evaluate", "--checkpoint", str(run), "--trials", "1", "--arbiter", "off",
                "--seed", str(DEMO_SEED), "--duration-s", "6", "--schedule", "pi05")
    assert proc.returncode == 0, proc.stderr
    assert "policy " in proc.stdout and "summary" in proc.stdout
