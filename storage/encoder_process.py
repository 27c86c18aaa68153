"""The recorder's video encoders in their own process, fed through shared-memory slots.

Encoding four camera streams is most of a recording's CPU, and in the recorder's process it competes
with the 25 Hz loop and the tactile workers for the interpreter and the cores (bench_recording.py:
the loop's late ticks grew while recording). ``EncoderProcess`` moves the encoders out, the way
``controller.sim.render_process`` moves the simulator's drawing out: one worker process per
``DatasetWriter`` runs the same ``storage.video.StreamEncoder`` threads, and the recorder's process
keeps only the frame hand-off:

* each video stream has a ring of ``slots`` image buffers in shared memory (``VideoConfig.queue_frames``
  of them: the same bound as the in-process queue); ``offer`` copies the image into the next slot
  (the one copy the writer made anyway), writes the frame index into that slot's entry of a shared
  table and then advances the stream's ``offered`` counter; no message, no system call, so it never
  waits (a pipe could fill while the worker is starved of CPU): a stream whose slots are all in
  flight refuses, and the writer refuses the whole frame, counted, as with a full in-process queue;
  the worker looks for new frames every few milliseconds;
* the worker hands a slot back by advancing that stream's ``done`` counter in shared memory once the
  frame is encoded (and sampled for the image statistics), so ``has_room`` / ``queue_depth`` are two
  memory reads, no message and no lock;
* opening, closing and aborting a stream are request/answer messages; closing returns the stream's
  ``StreamResult`` and its image-statistics histogram, which fill the writer's ``ImageStats``.

Crash safety is unchanged: the worker writes the same fragmented MP4 files in the episode's staging
directory. It holds the dataset's lock with the writer (it receives a duplicate of the lock's file
descriptor), so ``fsck --repair`` cannot run while it may still be writing; when the writer's process
dies (SIGKILL) its end of the pipe closes and the worker exits at once, without writing more, which
releases the lock. The worker is a fresh interpreter (``python -m storage.encoder_process``, with the
pipe and the lock passed as file descriptors) rather than a multiprocessing child: those re-import
the caller's ``__main__``, which breaks every script that records without a ``__main__`` guard. It is
started by the writer's first episode and reused by the next ones (start-up ~0.5 s on 2 cores).
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Mapping
from dataclasses import dataclass, replace
from multiprocessing import resource_tracker
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path
from typing import Any

import numpy as np

from storage.stats import ImageStats
from storage.video import StreamEncoder, StreamResult, VideoConfig, lower_thread_priority

ANSWER_TIMEOUT_S = 60.0
"""How long a request (open, close, abort) waits for the worker; closing waits for the encoder to
drain its queue, at most ``slots`` frames."""
START_TIMEOUT_S = 120.0
"""The first answer also waits for the worker process to start (a loaded 2-core machine)."""
_PARENT_CHECK_S = 0.5
_POLL_S = 0.02
"""How often the worker looks for newly offered frames: well inside the slots' buffer (60 frames = 2 s at
30 fps), and rarely enough that its wake-ups seldom preempt the recorder's threads."""
# Rows of the counter block, one column per stream. DONE and FAILED are written by the worker's
# encoder threads, OFFERED and the slot table by the recorder: each value has a single writer.
_DONE, _FAILED, _OFFERED = 0, 1, 2
_ROWS = 3


class EncoderProcessError(RuntimeError):
    """The encoder process failed to start, died, or did not answer."""


@dataclass(frozen=True, slots=True)
class _Ring:
    key: str
    shape: tuple[int, int, int]
    shm_name: str
    index: int  # row of the stream in the counter block


# --- worker side ----------------------------------------------------------------------------------------


def _attach(name: str) -> SharedMemory:
    block = SharedMemory(name=name)
    # The recorder owns (and unlinks) the block; this interpreter's resource tracker must not.
    resource_tracker.unregister(block._name, "shared_memory")  # type: ignore[attr-defined]
    return block


def _worker_main(conn: Connection, parent_pid: int, held_lock: int | None) -> None:
    rings, counters_name, slots, nice = conn.recv()
    lower_thread_priority(nice)  # the hand-off thread too: the recorder's loop wins the CPU
    blocks = {r.key: _attach(r.shm_name) for r in rings}
    counter_block = _attach(counters_name)
    counters = np.ndarray((_ROWS, len(rings)), dtype=np.int64, buffer=counter_block.buf)
    table = np.ndarray((len(rings), slots, 2), dtype=np.int64, buffer=counter_block.buf,
                       offset=_ROWS * len(rings) * 8)  # per slot: frame index, bgr
    images = {r.key: np.ndarray((slots, *r.shape), dtype=np.uint8, buffer=blocks[r.key].buf) for r in rings}
    row = {r.key: r.index for r in rings}
    encoders: dict[str, StreamEncoder] = {}
    stats: dict[str, ImageStats] = {}
    send_lock = threading.Lock()

    def send(message: tuple[Any, ...]) -> None:
        with send_lock:
            conn.send(message)

    def on_done(key: str) -> Any:
        r = row[key]

        def done(_index: int, encoded: bool) -> None:
            if not encoded:
                counters[_FAILED, r] = 1
            counters[_DONE, r] += 1  # one writer per counter: this stream's encoder thread

        return done

    done_of = {r.key: on_done(r.key) for r in rings}
    taken = dict.fromkeys(row, 0)

    def take_offered(key: str, upto: int | None = None) -> None:
        """Queue the frames the recorder has offered on ``key`` since the last look."""
        r = row[key]
        offered = int(counters[_OFFERED, r]) if upto is None else upto
        encoder = encoders.get(key)
        while taken[key] < offered:
            slot = taken[key] % slots
            index, bgr = int(table[r, slot, 0]), bool(table[r, slot, 1])
            taken[key] += 1
            if encoder is None or not encoder.offer(index, images[key][slot], bgr):
                done_of[key](index, False)  # hand the slot back; the failure shows at close

    def close_and_answer(key: str, encoder: StreamEncoder, abort: bool) -> None:
        if abort:
            encoder.abort()
            send(("aborted", key, None))
            return
        result = encoder.wait()
        os_error = None if result.os_error is None else (result.os_error.errno, result.os_error.strerror,
                                                         result.os_error.filename)
        image_stats = stats.get(key)
        hist = None if image_stats is None else (image_stats.hist.copy(), image_stats.frames)
        send(("closed", key, (result.frames, result.max_queue_depth, result.error, os_error, hist)))

    try:
        last_check = time.monotonic()
        while True:
            # Frames arrive through shared memory (no message, so the recorder never blocks on a
            # full pipe); requests through the pipe.
            for key in encoders:
                take_offered(key)
            if not conn.poll(_POLL_S):
                if time.monotonic() - last_check > _PARENT_CHECK_S:
                    last_check = time.monotonic()
                    if not _alive(parent_pid):
                        os._exit(0)
                continue
            message = conn.recv()
            if message is None:
                break
            kind, key, *rest = message
            if kind == "open":
                path, height, width, fps, config, stats_every = rest
                try:
                    counters[_DONE, row[key]] = counters[_FAILED, row[key]] = 0
                    taken[key] = 0
                    stats[key] = ImageStats(height, width, stats_every) if stats_every else None
                    # Threads inherit this thread's (already lowered) priority: add nothing more.
                    config = replace(config, nice=max(0, config.nice - nice))
                    encoders[key] = StreamEncoder(key, Path(path), height, width, fps, config, stats[key],
                                                  queue_frames=slots + 1, on_done=done_of[key])
                    send(("opened", key, None))
                except Exception as exc:
                    send(("opened", key, f"{type(exc).__name__}: {exc}"))
            elif kind in ("close", "abort"):
                if kind == "close" and key in encoders:
                    take_offered(key, upto=rest[0])  # every frame offered before the close
                encoder = encoders.pop(key, None)
                if encoder is None:
                    send(("closed" if kind == "close" else "aborted", key, "not open"))
                    continue
                if kind == "close":
                    encoder.close_input()
                threading.Thread(target=close_and_answer, args=(key, encoder, kind == "abort"),
                                 name=f"close-{key}", daemon=True).start()
    except (EOFError, OSError):
        os._exit(0)  # the writer's process is gone: write nothing more, release the lock by exiting
    except BaseException:
        with contextlib.suppress(Exception):
            send(("crashed", "", traceback.format_exc()))
        raise
    finally:
        for encoder in encoders.values():
            with contextlib.suppress(Exception):
                encoder.abort()
        for block in (*blocks.values(), counter_block):
            with contextlib.suppress(Exception):
                block.close()
        if held_lock is not None:
            with contextlib.suppress(OSError):
                os.close(held_lock)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# --- recorder side -----------------------------------------------------------------------------------


class EncoderProcess:
    """One encoder worker process for the video streams ``shapes`` (key -> (H, W, 3))."""

    def __init__(self, shapes: Mapping[str, tuple[int, ...]], slots: int, *, lock_fd: int | None = None,
                 nice: int = 0, start_timeout_s: float = START_TIMEOUT_S) -> None:
        """``nice``: added to the worker's hand-off thread's nice value (the encoder threads add the
        stream's ``VideoConfig.nice`` on top)."""
        if slots < 1:
            raise ValueError("an encoder process needs at least one slot per stream")
        self.slots = slots
        self._blocks: dict[str, SharedMemory] = {}
        self.images: dict[str, np.ndarray] = {}
        self._row: dict[str, int] = {}
        self._lock = threading.Lock()  # one sender at a time on the pipe
        self._recv_lock = threading.Lock()
        self._answers: dict[tuple[str, str], Any] = {}
        self._closed = False
        self._answered = False
        self._start_timeout_s = start_timeout_s
        self._process: subprocess.Popen[bytes] | None = None
        self._conn: Connection | None = None
        n = len(shapes)
        self._counter_block = SharedMemory(create=True, size=max(8, (_ROWS * n + 2 * n * slots) * 8))
        self.counters = np.ndarray((_ROWS, n), dtype=np.int64, buffer=self._counter_block.buf)
        self.table = np.ndarray((n, slots, 2), dtype=np.int64, buffer=self._counter_block.buf,
                                offset=_ROWS * n * 8)
        self.counters[:] = 0
        try:
            rings = []
            for index, (key, shape) in enumerate(shapes.items()):
                h, w = int(shape[0]), int(shape[1])
                block = SharedMemory(create=True, size=slots * h * w * 3)
                self._blocks[key] = block
                self.images[key] = np.ndarray((slots, h, w, 3), dtype=np.uint8, buffer=block.buf)
                self._row[key] = index
                rings.append(_Ring(key, (h, w, 3), block.name, index))
            self._conn, child = mp.Pipe(duplex=True)
            fds = [child.fileno()] + ([] if lock_fd is None else [lock_fd])
            command = [sys.executable, "-m", "storage.encoder_process", "--fd", str(child.fileno()),
                       "--parent-pid", str(os.getpid())]
            if lock_fd is not None:
                command += ["--lock-fd", str(lock_fd)]
            root = str(Path(__file__).resolve().parent.parent)
            env = {**os.environ, "PYTHONPATH": os.pathsep.join(
                p for p in (root, os.environ.get("PYTHONPATH", "")) if p)}
            self._process = subprocess.Popen(command, pass_fds=fds, env=env, stdin=subprocess.DEVNULL)
            child.close()
            self._send((rings, self._counter_block.name, slots, nice))
        except BaseException:
            self.close()
            raise

    # -- requests ----------------------------------------------------------------------------------

    def _send(self, message: tuple[Any, ...] | None) -> None:
        if self._conn is None or self._closed:
            raise EncoderProcessError("the encoder process is closed")
        try:
            with self._lock:
                self._conn.send(message)
        except (OSError, ValueError) as exc:
            raise self._gone(exc) from exc

    def _answer(self, kind: str, key: str) -> Any:
        """Wait for the worker's ``kind`` answer about ``key`` (answers to other requests that
        arrive meanwhile are kept for their waiters)."""
        timeout_s = ANSWER_TIMEOUT_S if self._answered else self._start_timeout_s
        deadline = time.monotonic() + timeout_s
        while True:
            with self._recv_lock:
                if (kind, key) in self._answers:
                    return self._answers.pop((kind, key))
                assert self._conn is not None
                try:
                    ready = self._conn.poll(0.05)
                    if ready:
                        got_kind, got_key, payload = self._conn.recv()
                        self._answered = True
                        if got_kind == "crashed":
                            raise EncoderProcessError(f"the encoder process crashed:\n{payload}")
                        self._answers[(got_kind, got_key)] = payload
                        continue
                except (EOFError, OSError) as exc:
                    raise self._gone(exc) from exc
            if not self.alive:
                raise self._gone(RuntimeError("the process exited"))
            if time.monotonic() > deadline:
                raise self._gone(TimeoutError(f"no answer within {timeout_s:g} s"))

    def _gone(self, exc: BaseException) -> EncoderProcessError:
        code = None if self._process is None else self._process.poll()
        return EncoderProcessError(f"the encoder process is not answering ({type(exc).__name__}: {exc}; "
                                   f"exit code {code})")

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.poll() is None

    def open_stream(self, key: str, path: Path, height: int, width: int, fps: int, config: VideoConfig,
                    image_stats: ImageStats | None = None) -> ProcessStreamEncoder:
        """Open ``key``'s encoder in the worker (raises ``EncoderProcessError`` when it cannot)."""
        if key not in self._row:
            raise KeyError(f"no slots for stream {key!r}")
        stats_every = image_stats.sample_every if image_stats is not None else 0
        self.counters[_OFFERED, self._row[key]] = 0
        self._send(("open", key, str(path), height, width, fps, config, stats_every))
        error = self._answer("opened", key)
        if error is not None:
            raise EncoderProcessError(f"cannot open the encoder of {key}: {error}")
        return ProcessStreamEncoder(self, key, path, image_stats)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the worker (streams still open are aborted) and free the shared memory."""
        if self._closed:
            return
        if self._conn is not None:
            with contextlib.suppress(OSError, ValueError, EncoderProcessError):
                self._send(None)
        self._closed = True
        if self._process is not None:
            try:
                self._process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait(timeout_s)
        if self._conn is not None:
            self._conn.close()
        self.images.clear()
        self.counters = np.zeros((_ROWS, 0), dtype=np.int64)
        self.table = np.zeros((0, 1, 2), dtype=np.int64)
        for block in (*self._blocks.values(), self._counter_block):
            with contextlib.suppress(Exception):
                block.close()
                block.unlink()
        self._blocks.clear()

    def __enter__(self) -> EncoderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ProcessStreamEncoder:
    """``StreamEncoder``'s interface for one stream encoded in an ``EncoderProcess``.

    ``offer`` copies the image into the stream's next free slot (so the caller need not copy it
    first: ``copies_input``) and never blocks.
    """

    copies_input = True

    def __init__(self, process: EncoderProcess, key: str, path: Path, image_stats: ImageStats | None) -> None:
        self._process = process
        self.key = key
        self.path = path
        self._stats = image_stats
        self._row = process._row[key]
        self._slots = process.slots
        self._offered = 0
        self._finished = False
        self.max_queue_depth = 0
        self.refused = 0
        self._error: str | None = None  # this side's: the pipe or the process failed

    def _done(self) -> int:
        return int(self._process.counters[_DONE, self._row])

    @property
    def error(self) -> str | None:
        if self._error is None and self._process.counters.size and self._process.counters[_FAILED, self._row]:
            return "the encoder failed (its error is reported when the stream is closed)"
        return self._error

    def queue_depth(self) -> int:
        return self._offered - self._done() if self._process.counters.size else 0

    def has_room(self) -> bool:
        if self._finished or self.error is not None or not self._process.counters.size:
            return False
        if self.queue_depth() < self._slots:
            return True
        if not self._process.alive:
            self._error = "the encoder process died"
        return False

    def offer(self, index: int, image: np.ndarray, bgr: bool) -> bool:
        if not self.has_room():
            self.refused += 1
            return False
        slot = self._offered % self._slots
        process = self._process
        process.images[self.key][slot] = image
        process.table[self._row, slot] = (index, int(bgr))
        self._offered += 1
        process.counters[_OFFERED, self._row] = self._offered  # last: publishes the slot (x86 TSO)
        self.max_queue_depth = max(self.max_queue_depth, self.queue_depth())
        return True

    def close_input(self) -> None:
        """No more frames: the worker drains this stream, flushes it and closes the file."""
        if not self._finished:
            self._finished = True
            try:
                self._process._send(("close", self.key, self._offered))
            except EncoderProcessError as exc:
                self._error = str(exc)

    def wait(self) -> StreamResult:
        self.close_input()
        frames, max_depth = 0, self.max_queue_depth
        error, os_error = self._error, None
        if self._error is None:
            try:
                frames, _worker_depth, error, os_parts, hist = self._process._answer("closed", self.key)
            except EncoderProcessError as exc:
                error = str(exc)
            else:
                if os_parts is not None:
                    os_error = OSError(os_parts[0], os_parts[1], os_parts[2])
                if hist is not None and self._stats is not None:
                    self._stats.hist[...] = hist[0]
                    self._stats.frames = hist[1]
        return StreamResult(self.key, self.path, frames, max_depth, self.refused, error, os_error)

    def finish(self) -> StreamResult:
        return self.wait()

    def abort(self) -> None:
        """Stop without caring about the output (discard)."""
        if self._finished and self._error is None:
            with contextlib.suppress(EncoderProcessError):
                self._process._answer("closed", self.key)  # already closing: let it finish
            return
        self._finished = True
        self._error = self._error or "aborted"
        with contextlib.suppress(EncoderProcessError):
            self._process._send(("abort", self.key))
            self._process._answer("aborted", self.key)


def main(argv: list[str] | None = None) -> int:
    """Worker entry point (started by ``EncoderProcess``, not by hand)."""
    parser = argparse.ArgumentParser(description="recorder video encoder worker")
    parser.add_argument("--fd", type=int, required=True, help="the pipe to the recorder")
    parser.add_argument("--parent-pid", type=int, required=True)
    parser.add_argument("--lock-fd", type=int, default=None, help="the dataset lock, held while alive")
    args = parser.parse_args(argv)
    _worker_main(Connection(args.fd), args.parent_pid, args.lock_fd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
