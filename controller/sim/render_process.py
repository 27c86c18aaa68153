"""Render the simulated image streams in a second process, ahead of the reads (headless runs).

A headless episode spends most of its time drawing images: the physics, the controller and the
tactile pipeline are cheap next to four streams at 30 fps. Threads cannot overlap that work (the
drawing holds the GIL between OpenCV calls), a second process can: ``RenderProcess`` keeps one
worker process with its own ``StationHardware`` built from the same station config — so it draws
exactly the frames this process would (a renderer is a pure function of the config, the cup, the
payload and the frame's ``seq``; tested) — and takes jobs as the world exposes each frame. The
worker draws straight into a ring of shared-memory slots per stream; reading a frame waits for its
job and copies it out of the slot, so frames handed on never alias a slot that is reused.

Only small things cross the pipe: the job (a world snapshot or contact state, ~0.5 kB pickled) and
the reply (its id). The live station does not use this (its encoders render on demand).

    with RenderProcess(station_config) as renderer:
        runner = EpisodeRunner(config, hardware=hardware, renderer=renderer)
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np

from controller.sim.cup import cup_by_name
from controller.station_config import StationConfig

SLOTS_PER_STREAM = 16
"""Frames of one stream in flight or waiting to be read; more than a stream's pending exposures."""


class RenderProcessError(RuntimeError):
    """The render process failed (its traceback is in the message) or is gone."""


@dataclass(frozen=True, slots=True)
class _Ring:
    name: str
    shape: tuple[int, int, int]
    shm_name: str


def stream_shapes(config: StationConfig) -> dict[str, tuple[int, int, int]]:
    """(height, width, 3) of each simulated image stream."""
    sim = config.sim
    return {
        "front_camera": (sim.front_camera.height, sim.front_camera.width, 3),
        "wrist_camera": (sim.wrist_camera.height, sim.wrist_camera.width, 3),
        "tactile_left": (sim.tactile_left.renderer.height, sim.tactile_left.renderer.width, 3),
        "tactile_right": (sim.tactile_right.renderer.height, sim.tactile_right.renderer.width, 3),
    }


SPIN_S = 0.002
"""Both sides poll the pipe this long before they block on it. A vCPU that idles between two frames
is descheduled by the hypervisor: waking it costs more than the frame and its caches are cold
(measured: a 0.22 ms frame took 0.6 ms in a worker that blocked between jobs)."""


def _wait_hot(conn: Connection, spin_s: float, timeout_s: float | None) -> bool:
    """True once ``conn`` has data: busy-polls for ``spin_s``, then blocks up to ``timeout_s``."""
    deadline = time.perf_counter() + spin_s
    while not conn.poll():
        if time.perf_counter() >= deadline:
            return conn.poll(timeout_s)
    return True


def _worker_main(config: StationConfig, rings: list[_Ring], conn: Connection) -> None:
    import cv2

    from controller.sim.hardware import StationHardware

    cv2.setNumThreads(1)  # one process, one core: OpenCV's own pool would only contend
    hardware = StationHardware(config)
    blocks = {r.name: SharedMemory(name=r.shm_name) for r in rings}
    slots = {
        r.name: np.ndarray((SLOTS_PER_STREAM, *r.shape), dtype=np.uint8, buffer=blocks[r.name].buf)
        for r in rings
    }
    renderers: dict[tuple[str, str], Callable[..., np.ndarray]] = {}
    try:
        while True:
            _wait_hot(conn, SPIN_S, None)
            job = conn.recv()
            if job is None:
                break
            job_id, stream, cup_name, payload, seq, slot = job
            if stream is None:  # prepare: build the renderers of cup_name now, before its frames come
                try:
                    cup = cup_by_name(cup_name)
                    for name in slots:
                        renderers[(name, cup_name)] = hardware.stream_renderer(name, cup)
                        if name in ("front_camera", "wrist_camera"):
                            hardware.scene("front" if name == "front_camera" else "wrist", cup)
                    conn.send((job_id, None))
                except Exception:
                    conn.send((job_id, traceback.format_exc()))
                continue
            try:
                key = (stream, cup_name)
                render = renderers.get(key)
                if render is None:
                    render = renderers[key] = hardware.stream_renderer(stream, cup_by_name(cup_name))
                render(payload, seq, slots[stream][slot])
                conn.send((job_id, None))
            except Exception:
                conn.send((job_id, traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        del slots
        for block in blocks.values():
            block.close()


class _Worker:
    """One render process and its pipe; answers come back in job order."""

    def __init__(self, config: StationConfig, rings: list[_Ring], index: int, start_timeout_s: float) -> None:
        ctx = mp.get_context("spawn")  # never fork a process that may hold threads and locks
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(target=_worker_main, args=(config, rings, child), daemon=True,
                                   name=f"sim-render-{index}")
        self.process.start()
        child.close()
        self.next_job = 0
        self.done_upto = -1
        self.answered = 0
        self.errors: dict[int, str] = {}
        self.start_timeout_s = start_timeout_s

    def send(self, job: tuple[Any, ...] | None) -> int:
        job_id = self.next_job
        self.next_job += 1
        try:
            self.conn.send(None if job is None else (job_id, *job))
        except (OSError, ValueError) as exc:
            raise self.gone(exc) from exc
        return job_id

    def wait(self, job_id: int) -> None:
        while self.done_upto < job_id:
            timeout = self.start_timeout_s if self.answered == 0 else 30.0
            if not _wait_hot(self.conn, SPIN_S, timeout):
                raise self.gone(TimeoutError(f"no answer within {timeout:g} s"))
            try:
                done, error = self.conn.recv()
            except (EOFError, OSError) as exc:
                raise self.gone(exc) from exc
            self.done_upto = done
            self.answered += 1
            if error is not None:
                self.errors[done] = error

    def gone(self, exc: BaseException) -> RenderProcessError:
        return RenderProcessError(f"the render process is not answering ({type(exc).__name__}: {exc}; "
                                  f"exit code {self.process.exitcode})")

    def close(self, timeout_s: float) -> None:
        with contextlib.suppress(OSError, ValueError, RenderProcessError):  # already gone
            self.send(None)
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout_s)
        self.conn.close()


ALL_STREAMS = (("front_camera", "wrist_camera", "tactile_left", "tactile_right"),)
"""One worker for all four streams: best for a closed-loop episode on a 2-core machine, where this
process is busy with the tactile pipeline and the controller (benchmarks/bench_sim.py)."""
CAMERAS_ONLY = (("front_camera", "wrist_camera"),)
"""One worker for the two RGB cameras; the tactile images are drawn where they are read."""


class RenderProcess:
    """Worker processes rendering this station config's streams into shared memory.

    ``groups``: which streams each worker renders (one process per group; a stream in no group is
    rendered where it is read).
    """

    def __init__(self, config: StationConfig, groups: tuple[tuple[str, ...], ...] = ALL_STREAMS,
                 start_timeout_s: float = 60.0) -> None:
        self.config = config
        shapes = stream_shapes(config)
        unknown = sorted({n for g in groups for n in g} - set(shapes))
        if unknown or not groups or any(not g for g in groups):
            raise ValueError(f"render groups must be non-empty lists of {sorted(shapes)}; got {groups!r}")
        self.streams = tuple(n for g in groups for n in g)
        if len(set(self.streams)) != len(self.streams):
            raise ValueError(f"a stream is in two render groups: {groups!r}")
        self._blocks: dict[str, SharedMemory] = {}
        self._slots: dict[str, np.ndarray] = {}
        self._workers: list[_Worker] = []
        self._worker_of: dict[str, _Worker] = {}
        try:
            for name in self.streams:
                shape = shapes[name]
                block = SharedMemory(create=True, size=SLOTS_PER_STREAM * int(np.prod(shape)))
                self._blocks[name] = block
                self._slots[name] = np.ndarray((SLOTS_PER_STREAM, *shape), dtype=np.uint8, buffer=block.buf)
            for index, group in enumerate(groups):
                rings = [_Ring(n, shapes[n], self._blocks[n].name) for n in group]
                worker = _Worker(config, rings, index, start_timeout_s)
                self._workers.append(worker)
                self._worker_of.update(dict.fromkeys(group, worker))
        except BaseException:
            self.close()
            raise
        self._lock = threading.Lock()
        self._slot_job = {name: [-1] * SLOTS_PER_STREAM for name in self.streams}
        self._next_slot = dict.fromkeys(self.streams, 0)
        self._closed = False

    def prepare(self, cup_name: str) -> None:
        """Have every worker build its renderers for scenes with ``cup_name`` now (returns at once),
        so the first frames of an episode do not wait for that."""
        cup_by_name(cup_name)  # an unknown name fails here, with the known ones listed
        with self._lock:
            for worker in self._workers:
                worker.send((None, cup_name, None, -1, -1))

    @property
    def rendered(self) -> int:
        """Frames the workers have answered for so far."""
        return sum(w.answered for w in self._workers)

    def submit(self, stream: str, cup_name: str, payload: Any, seq: int) -> Callable[[], np.ndarray]:
        """Queue frame ``seq`` of ``stream``; returns ``result()``, which waits for it and returns
        a private, read-only copy."""
        with self._lock:
            if self._closed:
                raise RenderProcessError("the render process is closed")
            worker = self._worker_of[stream]
            slot = self._next_slot[stream]
            self._next_slot[stream] = (slot + 1) % SLOTS_PER_STREAM
            worker.wait(self._slot_job[stream][slot])  # that slot's previous frame is drawn
            job_id = worker.send((stream, cup_name, payload, seq, slot))
            self._slot_job[stream][slot] = job_id
        image: list[np.ndarray] = []

        def result() -> np.ndarray:
            if not image:
                with self._lock:
                    if self._closed:
                        raise RenderProcessError("the render process is closed")
                    worker.wait(job_id)
                    error = worker.errors.pop(job_id, None)
                    if error is not None:
                        raise RenderProcessError(f"rendering {stream} frame {seq} failed:\n{error}")
                    if self._slot_job[stream][slot] != job_id:
                        raise RenderProcessError(f"{stream} frame {seq} was read after its slot was reused")
                    copy = self._slots[stream][slot].copy()
                copy.flags.writeable = False
                image.append(copy)
            return image[0]

        return result

    def close(self, timeout_s: float = 10.0) -> None:
        lock = getattr(self, "_lock", None)
        with lock if lock is not None else contextlib.nullcontext():
            if getattr(self, "_closed", False):
                return
            self._closed = True
        for worker in self._workers:
            worker.close(timeout_s)
        self._slots.clear()
        for block in self._blocks.values():
            block.close()
            block.unlink()
        self._blocks.clear()

    def __enter__(self) -> RenderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
