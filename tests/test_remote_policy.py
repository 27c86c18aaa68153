"""A policy in a separate process over a Unix socket (policy.deploy.remote / policy_server).

The transport is tested with the replay policy served by this interpreter; a lerobot ACT policy is
served from the lerobot 0.6.1 environment when it is built (``tests/lerobot_compat/build_venv.sh``):
a small randomly initialised ACT saved with ``save_pretrained`` and its processors stands in for a
``lerobot-train`` output (no weights can be downloaded here)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.policy_runtime import PI05_SCHEDULE, PolicyRunner, ReplayPolicy, observation
from controller.types import Frame
from policy.deploy.remote import RemotePolicy, RemotePolicyError, default_lerobot_python

ACTIONS = np.linspace([0, 1, -1, 0, 0.2, 0, 70], [0.3, 1.2, -1.1, 0, 0.2, 0, 40], 90).astype(np.float32)


def test_replay_over_the_socket_matches_in_process(tmp_path: Path) -> None:
    np.savez(tmp_path / "demo.npz", actions=ACTIONS)
    local = ReplayPolicy(ACTIONS, fps=30.0, step_s=0.05, chunk_size=20)
    with RemotePolicy.spawn(
        sys.executable,
        ["--replay-npz", str(tmp_path / "demo.npz"), "--fps", "30", "--step-s", "0.05", "--chunk", "20"],
        start_timeout_s=60,
    ) as remote:
        assert remote.spec.chunk_size == 20 and remote.spec.camera_keys == ()
        assert remote.spec.action_period_s == pytest.approx(local.spec.action_period_s)
        for t in (0.0, 0.7, 2.9, 5.0):
            obs = observation(np.zeros(7), {}, (), t)
            np.testing.assert_array_equal(remote.predict_chunk(obs), local.predict_chunk(obs))
        # Under a schedule, exactly like any in-process policy.
        runner = PolicyRunner(remote, PI05_SCHEDULE)
        actions = [
            runner.step(k * 0.05, lambda k=k: observation(np.zeros(7), {}, (), k * 0.05)) for k in range(12)
        ]
        assert runner.queries == 2 and actions[-1].seq == 12
        # A failing prediction is an error the caller sees (the deploy path turns it into a fault).
        with pytest.raises(RemotePolicyError, match="KeyError"):
            remote.predict_chunk({"observation.state": np.zeros(7, np.float32)})
        # ...and the server keeps serving after it.
        obs = observation(np.zeros(7), {}, (), 0.0)
        np.testing.assert_array_equal(remote.predict_chunk(obs), local.predict_chunk(obs))


def test_a_server_that_cannot_start_is_reported(tmp_path: Path) -> None:
    with pytest.raises(RemotePolicyError, match="exited"):
        RemotePolicy.spawn(
            sys.executable, ["--replay-npz", str(tmp_path / "missing.npz")], start_timeout_s=60
        )


MAKE_ACT = """
import sys, torch
from lerobot.configs.types import PolicyFeature, FeatureType
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors
cfg = ACTConfig(
    input_features={"observation.state": PolicyFeature(FeatureType.STATE, (7,)),
                    "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 96, 128))},
    output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
    chunk_size=10, n_action_steps=10, dim_model=32, n_heads=2, dim_feedforward=64,
    n_encoder_layers=1, n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu")
torch.manual_seed(0)
stats = {"observation.state": {"mean": torch.zeros(7), "std": torch.ones(7)},
         "action": {"mean": torch.tensor([0, 1.2, -1.2, 0, 0.3, 0, 60.0]),
                    "std": torch.tensor([.1, .1, .1, .1, .1, .1, 5.0])},
         "observation.images.front": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)}}
pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
out = sys.argv[1]
ACTPolicy(cfg).save_pretrained(out)
pre.save_pretrained(out)
post.save_pretrained(out)
"""


@pytest.mark.skipif(default_lerobot_python() is None, reason="the lerobot environment is not built")
def test_a_lerobot_act_policy_served_from_the_lerobot_environment(tmp_path: Path) -> None:
    python = default_lerobot_python()
    ckpt = tmp_path / "pretrained_model"
    made = subprocess.run([python, "-c", MAKE_ACT, str(ckpt)], capture_output=True, text=True, timeout=600)
    assert made.returncode == 0, made.stderr[-2000:]
    from policy.deploy.checkpoints import load_checkpoint

    policy = load_checkpoint(f"lerobot:{ckpt}", 0.05)
    try:
        assert policy.spec.camera_keys == ("observation.images.front",) and policy.spec.chunk_size == 10
        image = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)  # station size
        obs = observation(np.zeros(7), {"front": Frame(image, 0, 0.0)}, policy.spec.camera_keys, 0.0)
        chunk = policy.predict_chunk(obs)
        assert chunk.shape == (10, 7) and np.isfinite(chunk).all()
        # De-normalized by lerobot's postprocessor: the gripper is back in millimetres (mean 60, std 5).
        assert 30.0 < float(chunk[:, 6].mean()) < 90.0
        assert policy.spec.action_period_s is None  # no train_config.json: one entry per tick
    finally:
        policy.close()
    # As lerobot-train saves it: train_config.json names the dataset, whose fps spaces the chunk.
    dataset = tmp_path / "export"
    (dataset / "meta").mkdir(parents=True)
    (dataset / "meta" / "info.json").write_text(json.dumps({"fps": 30}))
    (ckpt / "train_config.json").write_text(json.dumps({"dataset": {"repo_id": "x", "root": str(dataset)}}))
    policy = load_checkpoint(f"lerobot:{ckpt}", 0.05)
    try:
        assert policy.spec.action_period_s == pytest.approx(1 / 30)
    finally:
        policy.close()


def test_the_lerobot_chunk_spacing_comes_from_the_training_dataset(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "path", list(sys.path))  # the script puts its folder first on sys.path
    from policy.deploy.policy_server import lerobot_action_period_s

    assert lerobot_action_period_s(tmp_path) is None  # nothing recorded
    (tmp_path / "train_config.json").write_text(json.dumps({"dataset": {"repo_id": "x", "root": None}}))
    assert lerobot_action_period_s(tmp_path) is None  # a hub dataset: no local root
    (tmp_path / "train_config.json").write_text(
        json.dumps({"dataset": {"repo_id": "x", "root": str(tmp_path / "gone")}}))
    assert lerobot_action_period_s(tmp_path) is None  # the dataset is gone
    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps({"fps": 25}))
    (tmp_path / "train_config.json").write_text(
        json.dumps({"dataset": {"repo_id": "x", "root": str(tmp_path / "ds")}}))
    assert lerobot_action_period_s(tmp_path) == pytest.approx(0.04)
