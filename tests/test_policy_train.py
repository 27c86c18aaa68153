"""Training end to end: determinism, resume, the train command, checkpoints that load in a fresh
process, several seeds, and ACT's temporal ensembling."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_helpers import tiny_train, write_dataset

from policy.checkpoint import latest_checkpoint
from policy.inference import TemporalEnsembler, load_policy
from policy.train import PROGRESS, RunExistsError, pick_device, run_training

CURVE_KEYS = ("step", "total_steps", "loss", "l1", "kl", "dyn", "val_l1", "seed")
TINY = ["image_height=32", "image_width=32", "chunk_size=5", "backbone_width=4", "dim_model=16", "n_heads=2",
        "dim_feedforward=32", "n_encoder_layers=1", "n_decoder_layers=1", "n_vae_encoder_layers=1",
        "latent_dim=4", "val_fraction=0.25", "lr=1e-3", "lr_backbone=1e-3", "threads=1"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("policy-train") / "pool")


def curve(run: Path) -> list[tuple]:
    lines = [json.loads(x) for x in (run / PROGRESS).read_text().splitlines()]
    return [tuple(r[k] for k in CURVE_KEYS) for r in lines]


def test_same_seed_same_curve_and_resume_continues_it(dataset: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    a = run_training(tiny_train(dataset, tmp_path / "a", cache, dyn_loss=0.1), stream=None)
    b = run_training(tiny_train(dataset, tmp_path / "b", cache, dyn_loss=0.1), stream=None)
    assert curve(tmp_path / "a") == curve(tmp_path / "b")
    assert [r[0] for r in curve(tmp_path / "a")] == [0, 5, 10, 12]
    assert all(r[5] is not None for r in curve(tmp_path / "a")[1:])  # dyn logged when it is on
    assert a["val_l1"] == b["val_l1"] and a["parameters"] == b["parameters"]
    other = run_training(tiny_train(dataset, tmp_path / "c", cache, seed=4, dyn_loss=0.1), stream=None)
    assert other["val_l1"] != a["val_l1"]

    # Killed after logging step 10 but before its checkpoint (the newest is step 5), mid-line.
    part = tmp_path / "part"

    def die_at_10(record: dict) -> None:
        if record["step"] == 10:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_training(tiny_train(dataset, part, cache, dyn_loss=0.1), die_at_10, stream=None)
    assert latest_checkpoint(part).name == "step-00000005" and curve(part)[-1][0] == 10
    with open(part / PROGRESS, "a") as fh:
        fh.write('{"step": 11, "lo')  # a torn line
    with pytest.raises(RunExistsError, match="--resume"):
        run_training(tiny_train(dataset, part, cache, steps=12, dyn_loss=0.1), stream=None)
    resumed = run_training(tiny_train(dataset, part, cache, steps=12, dyn_loss=0.1, resume=True), stream=None)
    assert curve(part) == curve(tmp_path / "a")
    assert resumed["val_l1"] == a["val_l1"]
    ckpt = latest_checkpoint(part)
    assert ckpt is not None and ckpt.name == "step-00000012"
    assert {p.name for p in ckpt.iterdir()} == {"model.safetensors", "config.json", "normalization.json",
                                                 "dataset.json", "train_state.pt"}
    with pytest.raises(Exception, match="batch differs"):
        run_training(tiny_train(dataset, part, cache, steps=14, dyn_loss=0.1, batch=2, resume=True),
                     stream=None)
    longer = run_training(tiny_train(dataset, part, cache, steps=14, dyn_loss=0.1, resume=True), stream=None)
    assert longer["steps"] == 14 and curve(part)[-1][0] == 14  # a finished run can be extended


def test_train_command_end_to_end_and_a_fresh_process_predicts_the_same_chunk(dataset: Path,
                                                                             tmp_path: Path) -> None:
    out = tmp_path / "runs"
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "server.cli", "train", "--dataset", str(dataset), "--steps", "10",
           "--seeds", "5,6", "--out", str(out), "--val-every", "5", "--ckpt-every", "5",
           "--dyn-loss", "0.1", "--cache-dir", str(tmp_path / "cache"), "--batch", "3"]
    for item in TINY:
        cmd += ["--set", item]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "parameters" in done.stderr and "val_l1" in done.stderr and "ETA" in done.stderr
    for seed in (5, 6):
        run = out / f"seed-{seed}"
        lines = [json.loads(x) for x in (run / PROGRESS).read_text().splitlines()]
        assert set(CURVE_KEYS) | {"eta_s", "wall_s"} <= set(lines[-1]) and lines[-1]["final"] is True
        assert lines[-1]["seed"] == seed and lines[-1]["step"] == 10
        summary = json.loads((run / "summary.json").read_text())
        assert summary["seed"] == seed and summary["preset"] == "cpu" and summary["inputs"] == "rgb"
        assert summary["val_gripper_mae_mm"] >= 0 and summary["parameters"] > 0 and summary["steps"] == 10

    policy = load_policy(out / "seed-5")
    assert policy.spec.camera_keys == ("observation.images.front", "observation.images.wrist")
    assert (policy.spec.state_dim, policy.spec.action_dim, policy.spec.chunk_size) == (7, 7, 5)
    assert not policy.spec.uses_tactile and policy.spec.checkpoint_id == "seed-5/step-00000010"
    # The chunk's entries are one dataset frame apart (the runtime resamples them onto its ticks).
    assert policy.spec.action_period_s == pytest.approx(1 / 30)
    rng = np.random.default_rng(0)
    obs = {"observation.state": rng.normal(size=7).astype(np.float32),
           "observation.images.front": rng.integers(0, 255, (60, 80, 3), dtype=np.uint8),
           "observation.images.wrist": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)}

    class NoTactile(dict):
        def __getitem__(self, key):
            assert "tactile" not in key, key
            return super().__getitem__(key)

        def __contains__(self, key):
            assert "tactile" not in str(key), key
            return super().__contains__(key)

    # The same thread count on both sides: a float sum split over other threads can differ by an ulp.
    torch.set_num_threads(1)
    here = policy.predict_chunk(NoTactile(obs))
    assert here.shape == (5, 7) and here.dtype == np.float32
    np.save(tmp_path / "obs.npy", obs, allow_pickle=True)
    script = ("import sys, numpy as np, torch; from policy.inference import load_policy; "
              "torch.set_num_threads(1); "
              "obs = np.load(sys.argv[2], allow_pickle=True).item(); "
              "np.save(sys.argv[3], load_policy(sys.argv[1]).predict_chunk(obs))")
    fresh = subprocess.run([sys.executable, "-c", script, str(out / "seed-5"), str(tmp_path / "obs.npy"),
                            str(tmp_path / "chunk.npy")],
                           capture_output=True, text=True, env=env, timeout=300)
    assert fresh.returncode == 0, fresh.stderr
    np.testing.assert_array_equal(np.load(tmp_path / "chunk.npy"), here)

    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 2 and "--resume" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1
    bad = subprocess.run([sys.executable, "-m", "server.cli", "train", "--dataset", str(tmp_path / "nope"),
                          "--steps", "3", "--seed", "1", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 2 and "not found" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_missing_tactile_streams_fail_before_anything_is_written(tmp_path: Path) -> None:
    plain = write_dataset(tmp_path / "plain", lengths=(6, 7), tactile_video=False)
    cfg = tiny_train(plain, tmp_path / "run", tmp_path / "cache")
    tactile = dataclasses.replace(cfg, policy=dataclasses.replace(
        cfg.policy, inputs="rgb+tactile", camera_keys=(
            *cfg.policy.camera_keys, "observation.images.tactile_left", "observation.images.tactile_right")))
    from policy.data import DataError

    with pytest.raises(DataError, match="tactile_left"):
        run_training(tactile, stream=None)
    assert not (tmp_path / "run").exists()


def test_device_auto_picks_cuda_only_when_present() -> None:
    assert pick_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert pick_device("cpu").type == "cpu"


def test_temporal_ensembling_weights_the_oldest_prediction_most() -> None:
    ens = TemporalEnsembler(chunk_size=3, m=0.5)
    c0 = np.array([[0.0], [10.0], [20.0]])
    c1 = np.array([[100.0], [110.0], [120.0]])
    c2 = np.array([[200.0], [210.0], [220.0]])
    c3 = np.array([[300.0], [310.0], [320.0]])
    assert ens.update(c0)[0] == pytest.approx(0.0)
    w = np.exp(-0.5 * np.arange(3))
    assert ens.update(c1)[0] == pytest.approx((w[0] * 10 + w[1] * 100) / w[:2].sum())
    assert ens.update(c2)[0] == pytest.approx((w[0] * 20 + w[1] * 110 + w[2] * 200) / w.sum())
    # c0 has no prediction for step 3 any more: c1 is now the oldest
    assert ens.update(c3)[0] == pytest.approx((w[0] * 120 + w[1] * 210 + w[2] * 300) / w.sum())
    ens.reset()
    assert ens.update(c3)[0] == pytest.approx(300.0)
    with pytest.raises(ValueError, match="chunk"):
        ens.update(np.zeros((2, 1)))
