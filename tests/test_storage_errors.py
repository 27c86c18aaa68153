"""Bad input gives a clear DatasetError before anything already saved is touched."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import uuid

import numpy as np
import pytest
from test_storage_helpers import enums, frame, record, small_features

from storage import fsck
from storage.errors import (
    DatasetLockedError,
    DiskFullError,
    FeatureMismatchError,
    FrameError,
    NeedsRepairError,
    NotADatasetError,
    StorageError,
    UnsupportedVersionError,
    UnwritableError,
)
from storage.features import FeatureSpec, image_key
from storage.reader import DatasetReader
from storage.video import VideoConfig
from storage.writer import DatasetWriter


def _snapshot(root):
    return {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and ".lock" not in p.name}


@pytest.fixture
def saved(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, small_features(), enums=enums()) as w:
        record(w, 0, 12)
    return root


def test_missing_feature_wrong_shape_wrong_dtype(saved):
    before = _snapshot(saved)
    with DatasetWriter(saved) as w:
        w.start_episode("bad frames")
        good = frame(1, 0, w.features)
        wrist = image_key("wrist")
        cases = {
            "missing": ({k: v for k, v in good.items() if k != "tactile.fn_min"},
                        "lacks feature 'tactile.fn_min'"),
            "missing video": ({k: v for k, v in good.items() if k != wrist}, "lacks video feature"),
            "shape": ({**good, "observation.state": np.zeros(6, np.float32)}, "shape (6,)"),
            "dtype": ({**good, "observation.state": np.zeros(7, np.float64)}, "dtype float64"),
            "image dtype": ({**good, image_key("front"): np.zeros((48, 64, 3), np.float32)}, "dtype float32"),
            "image shape": ({**good, image_key("front"): np.zeros((64, 48, 3), np.uint8)},
                            "shape (64, 48, 3)"),
            "python kind": ({**good, "reflex.state": 1.5}, "expected a numpy int64"),
            "unknown": ({**good, "observation.gripper": np.zeros(1, np.float32)}, "unknown features"),
            "reserved": ({**good, "timestamp": np.zeros(1, np.float32)}, "filled by the writer"),
        }
        for name, (bad, message) in cases.items():
            with pytest.raises(FrameError, match=message.replace("(", r"\(").replace(")", r"\)")):
                w.add_frame(bad)
            assert w.recording_status().frames == 0, name  # nothing of a bad frame is recorded
        assert w.add_frame(good).accepted
        w.discard_episode()
    assert _snapshot(saved) == before


def test_not_a_dataset_roots(tmp_path):
    other = tmp_path / "photos"
    other.mkdir()
    (other / "cat.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(NotADatasetError, match="not empty"):
        DatasetWriter(other, small_features())
    assert sorted(p.name for p in other.iterdir()) == ["cat.jpg"]
    with pytest.raises(NotADatasetError):
        DatasetReader(other)
    afile = tmp_path / "file.txt"
    afile.write_text("x")
    with pytest.raises(NotADatasetError, match="not a directory"):
        DatasetWriter(afile, small_features())
    with pytest.raises(NotADatasetError, match="no features"):
        DatasetWriter(tmp_path / "new")
    assert fsck.main([str(other)]) == fsck.EXIT_NOT_A_DATASET


def test_old_codebase_version_is_refused(saved):
    info = json.loads((saved / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (saved / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(UnsupportedVersionError, match="convert_dataset_v21_to_v30"):
        DatasetWriter(saved)
    with pytest.raises(UnsupportedVersionError):
        DatasetReader(saved)


def test_reopen_with_other_features_or_fps(saved):
    before = _snapshot(saved)
    feats = small_features()
    feats["observation.state"] = FeatureSpec("float32", (6,), None)
    with pytest.raises(FeatureMismatchError, match=r"observation\.state"):
        DatasetWriter(saved, feats)
    with pytest.raises(FeatureMismatchError, match="keys differ"):
        DatasetWriter(saved, small_features(tactile_video=False))
    with pytest.raises(FeatureMismatchError, match="fps"):
        DatasetWriter(saved, fps=15)
    assert _snapshot(saved) == before


def test_second_writer_is_locked_out(saved):
    with DatasetWriter(saved), pytest.raises(DatasetLockedError):
        DatasetWriter(saved)


def test_leftover_staging_needs_repair_first(saved):
    (saved / ".staging" / "episode-000001").mkdir(parents=True)
    with pytest.raises(NeedsRepairError, match="fsck"):
        DatasetWriter(saved)
    with DatasetWriter(saved, repair=True) as w:
        assert w.total_episodes == 1


@contextlib.contextmanager
def _immutable(path):
    """Make ``path`` unwritable even for root (chattr +i); skip when the file system can't."""
    if os.geteuid() != 0:
        path.chmod(0o500)
        try:
            yield
        finally:
            path.chmod(0o700)
        return
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(path)]).returncode != 0:
        pytest.skip("cannot make a directory unwritable for root here (no chattr +i)")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(path)], check=True)


def test_unwritable_directory(tmp_path, saved):
    empty = tmp_path / "ro"
    empty.mkdir()
    with _immutable(empty), pytest.raises(UnwritableError, match="not writable"):
        DatasetWriter(empty, small_features())
    before = _snapshot(saved)
    with DatasetWriter(saved) as w, _immutable(saved / ".staging"), pytest.raises(UnwritableError):
        w.start_episode("cannot stage")
    assert _snapshot(saved) == before
    assert DatasetReader(saved).total_episodes == 1


def test_low_free_space_is_refused_up_front(saved):
    with DatasetWriter(saved, min_free_bytes=1 << 62) as w, pytest.raises(DiskFullError, match="MiB free"):
        w.start_episode("no room")
    assert fsck.check(saved).clean


@pytest.fixture
def tiny_fs(tmp_path):
    mnt = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs to fill up (needs root)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_full_disk_never_touches_saved_episodes(tiny_fs):
    root = tiny_fs / "ds"
    feats = {"observation.state": FeatureSpec("float32", (7,), None),
             "observation.images.front": FeatureSpec("video", (240, 320, 3))}
    video = VideoConfig(crf=0, gop=1)  # lossless intra: noise frames are ~230 kB each
    rng = np.random.default_rng(0)
    with DatasetWriter(root, feats, min_free_bytes=0, video=video) as w:
        w.start_episode("fits")
        for i in range(3):
            w.add_frame({"observation.state": np.full(7, i, np.float32),
                         "observation.images.front": np.zeros((240, 320, 3), np.uint8)})
        w.save_episode()
        before = _snapshot(root)
        w.start_episode("too big")
        for i in range(60):
            w.add_frame({"observation.state": np.full(7, i, np.float32),
                         "observation.images.front": rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)})
        with pytest.raises(StorageError) as err:
            w.save_episode()
        assert isinstance(err.value, DiskFullError), err.value
        w.discard_episode()
        assert _snapshot(root) == before
    r = DatasetReader(root)
    assert r.total_episodes == 1 and len(r.video_array(0, "observation.images.front")) == 3
    assert fsck.check(root).clean
