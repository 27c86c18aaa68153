"""The real lerobot 0.6.1 (Python 3.12 venv built by tests/lerobot_compat/build_venv.sh) loads what
we write: every index, every camera frame (pyav and torchcodec), task strings, parquet values, an
episode subset, ``LeRobotDataset.resume`` on a copy, and ``lerobot-train --policy.type=act``."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from test_storage_helpers import enums, frame, image, record, small_features

from storage.features import image_key
from storage.metadata import CollectionMode, EpisodeMetadata
from storage.writer import DatasetWriter

sys.path.insert(0, str(Path(__file__).resolve().parent / "lerobot_compat"))
from venv_helper import run_check, venv_python

NO_NETWORK = ("Network is unreachable", "Temporary failure in name resolution", "No matching distribution",
              "Could not find a version", "Connection refused", "Max retries exceeded", "timed out")


@pytest.fixture(scope="module")
def lerobot_python():
    try:
        return venv_python(build=True)
    except RuntimeError as exc:
        if any(s in str(exc) for s in NO_NETWORK):
            pytest.skip(f"cannot build the lerobot 0.6.1 venv without network access: {str(exc)[-300:]}")
        raise


def _expected(path: Path, features, lengths, tasks) -> None:
    arrays = {}
    for e, n in enumerate(lengths):
        frames = [frame(e, i, features) for i in range(n)]
        arrays[f"ep{e}/task"] = np.array(tasks[e])
        arrays[f"ep{e}/observation.state"] = np.stack([f["observation.state"] for f in frames])
        arrays[f"ep{e}/action"] = np.stack([f["action"] for f in frames])
        for key, spec in features.items():
            if spec.is_video:
                arrays[f"ep{e}/{key}"] = np.stack([image(spec.shape, e, i) for i in range(n)])
    np.savez(path, **arrays)


def test_lerobot_loads_decodes_and_trains(tmp_path, lerobot_python):
    meta = EpisodeMetadata(CollectionMode.POLICY_ARBITER, operator="ci", object_name="cup", seed=3)
    full, lean = tmp_path / "full", tmp_path / "lean"
    lengths, tasks = (18, 11, 14), ["grasp the cup", "grasp the egg", "grasp the cup"]
    with DatasetWriter(full, small_features(), enums=enums()) as w:
        for e in range(2):
            record(w, e, lengths[e], task=tasks[e], metadata=meta)
    with DatasetWriter(full) as w:  # appended after a reopen, then one delete left pending
        record(w, 2, lengths[2], task=tasks[2], metadata=meta)
        w.mark_deleted(1, reason="ci")  # (a pending delete is still in the files: test_purge.py)
    _expected(tmp_path / "full.npz", small_features(), lengths, tasks)
    lean_feats = small_features(tactile_video=False)
    with DatasetWriter(lean, lean_feats, enums=enums()) as w:
        record(w, 0, 9, task="lean", bgr_frames=False)
    _expected(tmp_path / "lean.npz", lean_feats, (9,), ["lean"])
    summary = run_check(lerobot_python, [full, lean], f"--expected={full}={tmp_path / 'full.npz'}",
                        f"--expected={lean}={tmp_path / 'lean.npz'}", "--torchcodec", "--resume", "--train")
    assert summary["ok"], summary
    checks = {Path(c["root"]).name: c for c in summary["lerobot_checks"]}
    assert checks["full"]["frames"] == sum(lengths) and checks["full"]["episodes"] == 3
    assert checks["full"]["decoded_images"] == sum(lengths) * 4
    assert checks["lean"]["decoded_images"] == 9 * 2
    assert image_key("tactile_left") in checks["full"]["cameras"]
    assert summary["train_ok"] and summary["resume_ok"]
    assert summary.get("torchcodec_ok") in (True, None)
