"""fsck finds what an interrupted save or a damaged dataset looks like, and --repair fixes what it can."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from test_storage_helpers import enums, frame, record, small_features, state

from storage import commit, fsck, writer
from storage.reader import DatasetReader
from storage.writer import DatasetWriter


class Crash(Exception):
    pass


def _dataset(root, lengths=(10, 12)):
    with DatasetWriter(root, small_features(), enums=enums()) as w:
        for e, n in enumerate(lengths):
            record(w, e, n, task=f"t{e}")


def _interrupted_save(root, monkeypatch, fail_in: str, after: int, n: int = 9):
    """Record one more episode and crash its save inside ``fail_in`` after ``after`` calls succeeded."""
    w = DatasetWriter(root)
    e = w.total_episodes
    w.start_episode("interrupted")
    for i in range(n):
        w.add_frame(frame(e, i, w.features))
    real = commit.os.replace if fail_in == "replace" else commit.publish_no_clobber
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        if calls["n"] >= after:
            raise Crash(fail_in)
        calls["n"] += 1
        return real(*args, **kwargs)

    if fail_in == "replace":
        monkeypatch.setattr(commit.os, "replace", flaky)
    elif fail_in == "publish":
        monkeypatch.setattr(commit, "publish_no_clobber", flaky)
    else:
        monkeypatch.setattr(writer, "apply_commit", lambda *a: (_ for _ in ()).throw(Crash("apply")))
    with pytest.raises(Crash):
        w.save_episode()
    monkeypatch.undo()
    w._release_lock()  # the process "died": its lock goes with it, nothing else is cleaned up
    return e


@pytest.mark.parametrize(("fail_in", "after"), [("apply", 0), ("publish", 0), ("publish", 3), ("publish", 6),
                                                ("replace", 0), ("replace", 1), ("replace", 2)])
def test_interrupted_commit_rolls_forward(tmp_path, monkeypatch, fail_in, after):
    root = tmp_path / "ds"
    _dataset(root)
    e = _interrupted_save(root, monkeypatch, fail_in, after)
    report = fsck.check(root)
    assert any("save interrupted after its commit was prepared" in p for p in report.problems)
    assert not report.unrepairable, report.lines()
    assert DatasetReader(root).total_episodes == 2  # the half-done save is invisible, the rest intact
    assert fsck.main([str(root)]) == fsck.EXIT_PROBLEMS
    assert fsck.main([str(root), "--repair"]) == fsck.EXIT_CLEAN
    r = DatasetReader(root)
    assert r.total_episodes == 3 and r.episode(e).task == "interrupted"
    np.testing.assert_array_equal(r.frames(e)["observation.state"], np.stack([state(e, i) for i in range(9)]))
    assert r.tasks == ["t0", "t1", "interrupted"]
    assert fsck.check(root).clean
    with DatasetWriter(root) as w:  # recording continues after the repair
        assert record(w, 3, 5).episode_index == 3


def test_writer_refuses_a_dataset_needing_repair(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    _dataset(root)
    _interrupted_save(root, monkeypatch, "publish", 2)
    with pytest.raises(writer.NeedsRepairError, match="fsck"):
        DatasetWriter(root)
    with DatasetWriter(root, repair=True) as w:
        assert w.total_episodes == 3


def test_unreferenced_file_is_moved_aside(tmp_path):
    root = tmp_path / "ds"
    _dataset(root)
    stray = root / "data/chunk-000/file-050.parquet"
    shutil.copy(root / "data/chunk-000/file-000.parquet", stray)
    report = fsck.check(root)
    assert any("file-050.parquet: not referenced" in p for p in report.problems)
    assert fsck.main([str(root), "--repair"]) == fsck.EXIT_CLEAN
    assert not stray.exists()
    assert list((root / ".orphans").rglob("file-050.parquet"))
    assert DatasetReader(root).total_frames == 22


def test_footerless_parquet_is_reported_unrepairable(tmp_path):
    root = tmp_path / "ds"
    _dataset(root)
    data = root / "data/chunk-000/file-001.parquet"
    os.truncate(data, data.stat().st_size - 20)
    report = fsck.check(root)
    assert any("file-001.parquet: unreadable parquet" in p for p in report.unrepairable)
    assert fsck.main([str(root), "--repair"]) == fsck.EXIT_PROBLEMS


def test_missing_video_and_frame_count_mismatch(tmp_path):
    root = tmp_path / "ds"
    _dataset(root)
    (root / "videos/observation.images.wrist/chunk-000/file-000.mp4").unlink()
    front1 = root / "videos/observation.images.front/chunk-000/file-001.mp4"
    shutil.copy(root / "videos/observation.images.front/chunk-000/file-000.mp4", front1)  # 10 frames, not 12
    os.chmod(front1, 0o644)
    report = fsck.check(root)
    assert any("file-000.mp4: referenced by a saved episode but missing" in p for p in report.unrepairable)
    assert any("episode 1 observation.images.front: 10 video frames" in p for p in report.unrepairable)


def test_stale_stats_are_recomputed(tmp_path):
    root = tmp_path / "ds"
    _dataset(root, lengths=(10, 12, 7))
    good = json.loads((root / "meta/stats.json").read_text())
    stale = json.loads(json.dumps(good))
    stale["index"]["count"] = [10]
    (root / "meta/stats.json").write_text(json.dumps(stale))
    assert any("stats.json covers 10 frames" in p for p in fsck.check(root).problems)
    report = fsck.repair(root)
    assert report.clean and "recomputed meta/stats.json from the episodes' stats" in report.actions
    fixed = json.loads((root / "meta/stats.json").read_text())
    for key in good:
        for stat in good[key]:
            np.testing.assert_allclose(fixed[key][stat], good[key][stat], rtol=1e-9, atol=1e-12)


def test_left_over_temp_file_and_cli_output(tmp_path, capsys):
    root = tmp_path / "ds"
    _dataset(root, lengths=(5,))
    (root / "meta/.info.json.tmp-123").write_text("{")
    assert fsck.main([str(root)]) == fsck.EXIT_PROBLEMS
    out = capsys.readouterr().out
    assert "left-over temporary file" in out
    assert fsck.main([str(root), "--repair"]) == fsck.EXIT_CLEAN
    assert "repaired: removed meta/.info.json.tmp-123" in capsys.readouterr().out
    assert fsck.main([str(root)]) == fsck.EXIT_CLEAN
    assert "clean" in capsys.readouterr().out
