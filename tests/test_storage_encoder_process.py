"""The recorder's video encoders run in their own process (storage.encoder_process)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from test_storage_helpers import enums, frame, record, small_features  # noqa: E402

from storage import fsck  # noqa: E402
from storage.errors import EncoderError  # noqa: E402
from storage.reader import DatasetReader  # noqa: E402
from storage.video import VideoConfig  # noqa: E402
from storage.writer import DatasetWriter  # noqa: E402


def _gone(pid: int, within_s: float) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        with contextlib.suppress(ChildProcessError):  # reap it if it is our child
            os.waitpid(pid, os.WNOHANG)
        time.sleep(0.05)
    return False


def test_encoders_run_outside_the_recorder_process(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with DatasetWriter(root, small_features(), enums=enums()) as writer:
        writer.start_episode("pick")
        process = writer._encoder_process
        assert process is not None and process.alive and process._process is not None
        assert process._process.pid != os.getpid()
        for i in range(12):
            assert writer.add_frame(frame(writer.total_episodes, i, writer.features)).accepted
        assert not [t.name for t in threading.enumerate() if t.name.startswith("encoder-")]
        report = writer.save_episode()
        assert report.length == 12 and report.refused_frames == 0
        record(writer, 1, 9)  # the next episode reuses the same worker
        assert writer._encoder_process is process
        pid = process._process.pid
    assert _gone(pid, 10.0)  # close() stops the worker
    reader = DatasetReader(root)
    assert [reader.episode(e).length for e in range(reader.total_episodes)] == [12, 9]
    for key in reader.video_keys:
        assert len(reader.video_array(0, key)) == 12
    assert fsck.check(root).clean


def test_in_process_encoders_remain_available(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with DatasetWriter(root, small_features(), enums=enums(), video=VideoConfig(own_process=False)) as writer:
        record(writer, 0, 7)
        assert writer._encoder_process is None
    assert DatasetReader(root).episode(0).length == 7


def test_a_dead_encoder_process_fails_the_save_clearly_and_the_next_episode_recovers(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with DatasetWriter(root, small_features(), enums=enums()) as writer:
        writer.start_episode("doomed")
        process = writer._encoder_process
        assert process is not None and process._process is not None
        assert writer.add_frame(frame(0, 0, writer.features)).accepted
        process._process.kill()
        process._process.wait(10)
        results = [writer.add_frame(frame(0, i, writer.features)) for i in range(1, 200)]
        assert not all(r.accepted for r in results)  # no worker to hand the slots back
        with pytest.raises(EncoderError, match="encod"):
            writer.save_episode()
        writer.discard_episode()
        record(writer, 0, 5)  # a fresh worker
        assert writer._encoder_process is not process
    assert DatasetReader(root).episode(0).length == 5


_RECORDER = """
import sys, time
sys.path[:0] = [{repo!r}, {here!r}]
from test_storage_helpers import enums, frame, small_features
from storage.writer import DatasetWriter
w = DatasetWriter({root!r}, small_features(), enums=enums())
w.start_episode("killed")
for i in range(20):
    w.add_frame(frame(0, i, w.features))
print(w._encoder_process._process.pid, flush=True)
time.sleep(3600)
"""


def test_the_worker_exits_when_the_recorder_is_killed_and_frees_the_dataset(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    script = _RECORDER.format(repo=str(HERE.parent), here=str(HERE), root=str(root))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        worker_pid = int(proc.stdout.readline())
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)  # returns once the worker, which shares stdout, has exited too
    assert _gone(worker_pid, 10.0)
    report = fsck.repair(root)  # the lock the worker shared is free again
    assert report.clean, report.lines()
    assert fsck.check(root).clean
    assert not list((root / ".staging").glob("episode-*"))
