"""Crash safety: a recorder SIGKILLed at random moments (mid-frame and mid-save) never loses or breaks
a saved episode; fsck --repair recovers or discards the interrupted one; lerobot 0.6.1 loads the
result before AND after repair when its venv is built.

Run as a script (``python test_storage_crash.py child ROOT SEED MODE``) it is the recorder process.
"""

from __future__ import annotations

import json
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def child(root: str, seed: int, mode: str) -> None:
    sys.path[:0] = [str(REPO), str(HERE)]
    from test_storage_helpers import enums, frame, small_features

    from storage.writer import DatasetWriter

    rng = random.Random(seed)
    w = DatasetWriter(root, small_features(), enums=enums())
    e = w.total_episodes
    while True:
        n = 45 if mode == "stall" else rng.randint(8, 40)
        w.start_episode(f"task {e % 3}")
        print(f"start {e}", flush=True)
        for i in range(n):
            assert w.add_frame(frame(e, i, w.features)).accepted
            time.sleep(rng.random() * 0.004)
        if mode == "stall":
            print("stalled", flush=True)
            time.sleep(3600)
        print(f"saving {e}", flush=True)
        w.save_episode()
        print(f"saved {e}", flush=True)
        e += 1


def _run_and_kill(root: Path, seed: int, mode: str, rng: random.Random) -> list[int]:
    proc = subprocess.Popen([sys.executable, __file__, "child", str(root), str(seed), mode],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    saved: list[int] = []
    target_saves = rng.randint(1, 3)
    kill_at = None
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            word, _, arg = line.strip().partition(" ")
            if word == "saved":
                saved.append(int(arg))
            if mode == "frame" and word == "start" and kill_at is None:
                kill_at = time.monotonic() + rng.uniform(0.05, 1.5)
            if mode == "frame" and kill_at is not None and time.monotonic() >= kill_at:
                break
            if mode == "save" and word == "saving" and len(saved) + 1 >= target_saves:
                time.sleep(rng.uniform(0.0, 0.12))  # somewhere inside save_episode
                break
            if mode == "stall" and word == "stalled":
                time.sleep(0.5)
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, err[-2000:]
    return saved


def _assert_intact(root: Path, at_least: int) -> int:
    sys.path.insert(0, str(HERE))
    from test_storage_helpers import state

    from storage import fsck
    from storage.reader import DatasetReader

    report = fsck.check(root)
    assert not report.unrepairable, report.lines()
    r = DatasetReader(root)
    assert r.total_episodes >= at_least
    for e in range(r.total_episodes):
        info = r.episode(e)
        cols = r.frames(e)
        assert len(cols["index"]) == info.length
        want = np.stack([state(e, i) for i in range(info.length)])
        np.testing.assert_array_equal(cols["observation.state"], want)
    return r.total_episodes


def _lerobot_check(roots: list[Path]) -> None:
    sys.path.insert(0, str(HERE / "lerobot_compat"))
    from venv_helper import run_check, venv_python

    python = venv_python(build=False)
    if python is None:
        return  # the compatibility test builds the venv and reports; here we only use it when present
    summary = run_check(python, roots)
    assert summary["ok"], json.dumps(summary)[-4000:]


@pytest.mark.parametrize("mode", ["frame", "save"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_sigkill_keeps_saved_episodes(tmp_path, seed, mode):
    from storage import fsck

    rng = random.Random(seed * 10 + (mode == "save"))
    root = tmp_path / "ds"
    copies = []
    saved_total = 0
    for round_ in range(2):
        saved = _run_and_kill(root, seed * 100 + round_, mode, rng)
        saved_total = max([saved_total, *[e + 1 for e in saved]])
        if not (root / "meta/info.json").exists():
            continue  # killed before the dataset was created
        before = _assert_intact(root, saved_total)  # no repair needed to read saved episodes
        copy = tmp_path / f"before-repair-{round_}"
        shutil.copytree(root, copy)
        copies.append(copy)
        report = fsck.repair(root)
        assert report.clean, report.lines()
        after = _assert_intact(root, saved_total)
        assert after >= before
        assert fsck.check(root).clean
    if copies:
        _lerobot_check([*copies, root])


def test_interrupted_recording_is_recovered(tmp_path):
    from storage import fsck
    from storage.reader import DatasetReader

    root = tmp_path / "ds"
    _run_and_kill(root, 5, "save", random.Random(0))  # some saved episodes
    fsck.repair(root)
    base = DatasetReader(root).total_episodes
    _run_and_kill(root, 6, "stall", random.Random(0))  # 45 frames recorded, then killed
    assert fsck.main([str(root)]) == fsck.EXIT_PROBLEMS
    report = fsck.repair(root)
    assert report.clean and any("recovered episode" in a for a in report.actions), report.lines()
    r = DatasetReader(root)
    assert r.total_episodes == base + 1
    info = r.episode(base)
    assert 30 <= info.length <= 45 and info.report["recovered"] is True
    sys.path.insert(0, str(HERE))
    from test_storage_helpers import frame, small_features

    cols = r.frames(base)
    want = np.stack([frame(base, i, small_features())["observation.state"] for i in range(info.length)])
    np.testing.assert_array_equal(cols["observation.state"], want)
    for key in r.video_keys:
        assert len(r.video_array(base, key)) == info.length
    assert fsck.main([str(root)]) == fsck.EXIT_CLEAN
    _lerobot_check([root])


def test_too_short_interrupted_recording_is_discarded(tmp_path):
    from storage import fsck
    from storage.reader import DatasetReader

    root = tmp_path / "ds"
    _run_and_kill(root, 7, "stall", random.Random(0))
    # the dataset exists (created at open) with no episode; the 45-frame recording is below 100
    assert fsck.main([str(root), "--repair", "--min-frames", "100"]) == fsck.EXIT_CLEAN
    assert DatasetReader(root).total_episodes == 0
    assert not list((root / ".staging").glob("episode-*"))


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "child":
    child(sys.argv[2], int(sys.argv[3]), sys.argv[4])
