"""Render the simulated image streams in a second process, ahead of the reads (headless runs).

A headless episode spends most of its time drawing images: the physics, the controller and the
tactile pipeline are cheap next to four streams at 30 fps. Threads cannot overlap that work (the
drawing holds the GIL between OpenCV calls), a second process can: ``RenderProcess`` keeps one
worker process with its own ``StationHardware`` built from the same station config — so it draws
exactly the frames this process would (a renderer is a pure function of the config, the cup, the
payload and the frame's ``seq``; tested) — and takes jobs as the world exposes each frame. The
worker draws straight into a ring of shared-memory slots per stream; reading a frame waits for its
job and hands out a read-only view of the slot, *leased*: the slot is not drawn into again while
that view, or any view of it, is alive (a weak reference tells). A reader that holds many frames
(more than ``SLOTS_PER_STREAM - MIN_RING``) gets copies instead, so the ring never runs short.

Only small things cross the pipe: the jobs (a world snapshot or contact state flattened to a tuple,
``encode_payload``), sent in one message per ``flush`` (the station flushes after each
``advance_to``), and one reply per message (the last job's id). The live station does not use this
(its encoders render on demand).

    with RenderProcess(station_config) as renderer:
        runner = EpisodeRunner(config, hardware=hardware, renderer=renderer)
"""

from __future__ import annotations

import contextlib
import mmap
import multiprocessing as mp
import operator
import select
import threading
import time
import traceback
import weakref
from collections.abc import Callable
from dataclasses import dataclass, fields
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np

from controller.sim.contact import FingerContact
from controller.sim.cup import CupGeometry, cup_by_name
from controller.sim.tactile_render import ContactState
from controller.sim.world import CupMode, DisturbanceState, WorldSnapshot
from controller.station_config import StationConfig

SLOTS_PER_STREAM = 40
"""Shared-memory frames of one stream: in flight, waiting to be read, or leased to a reader."""
MIN_RING = 16
"""Slots never leased: a frame's slot is drawn into again no sooner than ``MIN_RING - 1`` later
frames of its stream (more than a stream's pending exposures; a read after that raises)."""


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


# --- job encoding: the payloads flattened to tuples of plain values (pickling nested dataclasses
# costs several times more, at ~120 jobs per simulated second) -------------------------------------

_SNAPSHOT_FIELDS = tuple(f.name for f in fields(WorldSnapshot))
_snapshot_values = operator.attrgetter(*_SNAPSHOT_FIELDS)
_contact_values = operator.attrgetter(*(f.name for f in fields(FingerContact)))
_state_values = operator.attrgetter(*(f.name for f in fields(ContactState)))
_geometry_values = operator.attrgetter(*(f.name for f in fields(CupGeometry)))
_I_MODE = _SNAPSHOT_FIELDS.index("cup_mode")
_I_LEFT = _SNAPSHOT_FIELDS.index("left")
_I_RIGHT = _SNAPSHOT_FIELDS.index("right")
_I_PUSH = _SNAPSHOT_FIELDS.index("disturbance")
_I_GEOMETRY = _SNAPSHOT_FIELDS.index("cup_geometry")
_SNAPSHOT, _STATE, _OTHER = 0, 1, 2


def encode_payload(payload: Any) -> tuple[int, Any]:
    """A render job's payload as plain tuples (``decode_payload`` inverts it exactly); any other
    object is passed as it is (pickled)."""
    kind = type(payload)
    if kind is WorldSnapshot:
        values = list(_snapshot_values(payload))
        values[_I_MODE] = payload.cup_mode.value
        values[_I_LEFT] = _contact_values(payload.left)
        values[_I_RIGHT] = _contact_values(payload.right)
        push = payload.disturbance
        values[_I_PUSH] = None if push is None else (push.force_n, push.point_m)
        values[_I_GEOMETRY] = _geometry_values(payload.cup_geometry)
        return _SNAPSHOT, tuple(values)
    if kind is ContactState:
        return _STATE, _state_values(payload)
    return _OTHER, payload


def decode_payload(encoded: tuple[int, Any]) -> Any:
    kind, values = encoded
    if kind == _SNAPSHOT:
        values = list(values)
        values[_I_MODE] = CupMode(values[_I_MODE])
        values[_I_LEFT] = FingerContact(*values[_I_LEFT])
        values[_I_RIGHT] = FingerContact(*values[_I_RIGHT])
        push = values[_I_PUSH]
        values[_I_PUSH] = None if push is None else DisturbanceState(*push)
        values[_I_GEOMETRY] = CupGeometry(*values[_I_GEOMETRY])
        return WorldSnapshot(*values)
    if kind == _STATE:
        return ContactState(*values)
    return values


SPIN_S = 0.002
"""Both sides poll the pipe this long before they block on it. A vCPU that idles between two frames
is descheduled by the hypervisor: waking it costs more than the frame and its caches are cold
(measured: a 0.22 ms frame took 0.6 ms in a worker that blocked between jobs)."""


class _HotWaiter:
    """Waits for data on one pipe: busy-polls for ``spin_s``, then blocks.

    One ``select.poll`` object registered once: ``Connection.poll`` builds and registers a fresh
    selector on every call (~10 us), and an episode polls a few thousand times. The pipe's end is
    unbuffered (a ``Connection`` reads whole messages from the descriptor), so the descriptor being
    readable is the same test; a closed peer reads as ready, and ``recv`` then raises ``EOFError``.
    """

    def __init__(self, conn: Connection, spin_s: float) -> None:
        self.spin_s = spin_s
        self._poller = select.poll()
        self._poller.register(conn.fileno(), select.POLLIN)

    def ready(self, timeout_s: float | None) -> bool:
        """True once the pipe has data (or its peer closed); False after ``timeout_s`` (None: never)."""
        poll = self._poller.poll
        if poll(0):
            return True
        deadline = time.perf_counter() + self.spin_s
        while time.perf_counter() < deadline:
            if poll(0):
                return True
        return bool(poll(None if timeout_s is None else max(0.0, timeout_s) * 1e3))


def _worker_main(config: StationConfig, rings: list[_Ring], conn: Connection, spin_s: float) -> None:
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

    def run(job: tuple[Any, ...]) -> str | None:
        _, stream, cup_name, payload, seq, slot = job
        try:
            if stream is None:  # prepare: build the renderers of cup_name now, before its frames come
                cup = cup_by_name(cup_name)
                for name in slots:
                    renderers[(name, cup_name)] = hardware.stream_renderer(name, cup)
                    if name in ("front_camera", "wrist_camera"):
                        hardware.scene("front" if name == "front_camera" else "wrist", cup)
                return None
            key = (stream, cup_name)
            render = renderers.get(key)
            if render is None:
                render = renderers[key] = hardware.stream_renderer(stream, cup_by_name(cup_name))
            render(decode_payload(payload), seq, slots[stream][slot])
            return None
        except Exception:
            return traceback.format_exc()

    waiter = _HotWaiter(conn, spin_s)
    try:
        while True:
            waiter.ready(None)
            jobs = conn.recv()
            if jobs is None:
                break
            if jobs == "cpu":
                conn.send(time.process_time())
                continue
            errors = []
            for job in jobs:
                error = run(job)
                if error is not None:
                    errors.append((job[0], error))
            conn.send((jobs[-1][0], errors))  # one reply per message: its last job is drawn
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        slots.clear()  # drop the views before the blocks close
        for block in blocks.values():
            block.close()


class _Worker:
    """One render process and its pipe; jobs are queued and sent by ``flush``, answers come back
    in job order."""

    def __init__(self, config: StationConfig, rings: list[_Ring], index: int, start_timeout_s: float,
                 spin_s: float) -> None:
        ctx = mp.get_context("spawn")  # never fork a process that may hold threads and locks
        self.spin_s = spin_s
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(target=_worker_main, args=(config, rings, child, spin_s), daemon=True,
                                   name=f"sim-render-{index}")
        self.process.start()
        child.close()
        self._waiter = _HotWaiter(self.conn, spin_s)
        self.next_job = 0
        self.done_upto = -1
        self.answered = 0
        self.errors: dict[int, str] = {}
        self.start_timeout_s = start_timeout_s
        self._outbox: list[tuple[Any, ...]] = []

    def send(self, job: tuple[Any, ...]) -> int:
        """Queue ``job``; it goes to the worker with the next ``flush``."""
        job_id = self.next_job
        self.next_job += 1
        self._outbox.append((job_id, *job))
        return job_id

    def flush(self) -> None:
        if self._outbox:
            jobs, self._outbox = self._outbox, []
            self._post(jobs)

    def _post(self, message: Any) -> None:
        try:
            self.conn.send(message)
        except (OSError, ValueError) as exc:
            raise self.gone(exc) from exc

    def _answer(self, timeout_s: float) -> Any:
        if not self._waiter.ready(timeout_s):
            raise self.gone(TimeoutError(f"no answer within {timeout_s:g} s"))
        try:
            return self.conn.recv()
        except (EOFError, OSError) as exc:
            raise self.gone(exc) from exc

    def wait(self, job_id: int) -> None:
        if self.done_upto >= job_id:
            return
        if job_id >= self.next_job - len(self._outbox):
            self.flush()  # that job is still queued here
        while self.done_upto < job_id:
            done, errors = self._answer(self.start_timeout_s if self.answered == 0 else 30.0)
            self.answered += done - self.done_upto
            self.done_upto = done
            for failed, error in errors:
                self.errors[failed] = error

    def cpu_s(self) -> float:
        """The worker's CPU time so far (s), once every queued job is drawn."""
        self.wait(self.next_job - 1)
        self._post("cpu")
        return float(self._answer(30.0))

    def gone(self, exc: BaseException) -> RenderProcessError:
        return RenderProcessError(f"the render process is not answering ({type(exc).__name__}: {exc}; "
                                  f"exit code {self.process.exitcode})")

    def close(self, timeout_s: float) -> None:
        with contextlib.suppress(OSError, ValueError, RenderProcessError):  # already gone
            self._post(None)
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
    rendered where it is read). ``spin_s``: how long both sides busy-poll before they block
    (``SPIN_S``; 0 blocks at once, so that each side's CPU time is its own work alone).
    """

    def __init__(self, config: StationConfig, groups: tuple[tuple[str, ...], ...] = ALL_STREAMS,
                 start_timeout_s: float = 60.0, spin_s: float = SPIN_S) -> None:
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
        self._readable: dict[str, mmap.mmap] = {}
        """A second, read-only mapping of each ring: leased frames are views of it, so they outlive
        ``close`` (the mapping goes with the last of them) and cannot be written to."""
        self._shapes = shapes
        self._frame_bytes = {name: int(np.prod(shape)) for name, shape in shapes.items()}
        self._workers: list[_Worker] = []
        self._worker_of: dict[str, _Worker] = {}
        try:
            for name in self.streams:
                shape = shapes[name]
                block = SharedMemory(create=True, size=SLOTS_PER_STREAM * int(np.prod(shape)))
                self._blocks[name] = block
                self._slots[name] = np.ndarray((SLOTS_PER_STREAM, *shape), dtype=np.uint8, buffer=block.buf)
                fd = getattr(block, "_fd", -1)  # POSIX shared memory; elsewhere frames are copied
                if isinstance(fd, int) and fd >= 0:
                    self._readable[name] = mmap.mmap(fd, block.size, prot=mmap.PROT_READ)
            for index, group in enumerate(groups):
                rings = [_Ring(n, shapes[n], self._blocks[n].name) for n in group]
                worker = _Worker(config, rings, index, start_timeout_s, spin_s)
                self._workers.append(worker)
                self._worker_of.update(dict.fromkeys(group, worker))
        except BaseException:
            self.close()
            raise
        self._lock = threading.Lock()
        self._slot_job = {name: [-1] * SLOTS_PER_STREAM for name in self.streams}
        self._next_slot = dict.fromkeys(self.streams, 0)
        self._leases: dict[str, list[weakref.ref[np.ndarray] | None]] = {
            name: [None] * SLOTS_PER_STREAM for name in self.streams
        }
        self._leased_slots: dict[str, set[int]] = {name: set() for name in self.streams}
        """Slots whose frame is still alive somewhere (each lease's weak-reference callback removes
        its slot: ``set.discard`` is atomic, whichever thread drops the last view)."""
        self.copied = 0
        """Frames handed out as copies (their reader held too many leased frames)."""
        self._closed = False

    def prepare(self, cup_name: str) -> None:
        """Have every worker build its renderers for scenes with ``cup_name`` now (returns at once),
        so the first frames of an episode do not wait for that."""
        cup_by_name(cup_name)  # an unknown name fails here, with the known ones listed
        with self._lock:
            for worker in self._workers:
                worker.send((None, cup_name, None, -1, -1))
                worker.flush()

    @property
    def rendered(self) -> int:
        """Frames the workers have answered for so far."""
        return sum(w.answered for w in self._workers)

    def flush(self) -> None:
        """Send the queued jobs (the station calls this after each ``advance_to``; waiting for a
        frame flushes too)."""
        with self._lock:
            if not self._closed:
                for worker in self._workers:
                    worker.flush()

    def worker_cpu_s(self) -> float:
        """CPU time (s) the render processes have used so far, once their queued frames are drawn."""
        with self._lock:
            return sum(worker.cpu_s() for worker in self._workers)

    def _leased(self, stream: str, slot: int) -> bool:
        return slot in self._leased_slots[stream]

    def submit(self, stream: str, cup_name: str, payload: Any, seq: int) -> Callable[[], np.ndarray]:
        """Queue frame ``seq`` of ``stream``; returns ``result()``, which waits for it and returns it
        read-only (a view of its slot, leased, or a copy; either is the reader's to keep)."""
        with self._lock:
            if self._closed:
                raise RenderProcessError("the render process is closed")
            worker = self._worker_of[stream]
            slot = self._next_slot[stream]
            while self._leased(stream, slot):  # at most SLOTS_PER_STREAM - MIN_RING are
                slot = (slot + 1) % SLOTS_PER_STREAM
            self._next_slot[stream] = (slot + 1) % SLOTS_PER_STREAM
            worker.wait(self._slot_job[stream][slot])  # that slot's previous frame is drawn
            job_id = worker.send((stream, cup_name, encode_payload(payload), seq, slot))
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
                    image.append(self._hand_out(stream, slot))
            return image[0]

        return result

    def _hand_out(self, stream: str, slot: int) -> np.ndarray:
        """Slot ``slot``'s frame for a reader: a fresh array over the read-only mapping (numpy makes
        every view of it refer to it, so its weak reference lives as long as any view), or a copy
        when this stream has ``SLOTS_PER_STREAM - MIN_RING`` leases out already."""
        readable = self._readable.get(stream)
        leased = self._leased_slots[stream]
        if readable is None or len(leased) >= SLOTS_PER_STREAM - MIN_RING:
            copy = self._slots[stream][slot].copy()
            copy.flags.writeable = False
            self.copied += 1
            return copy
        frame = np.ndarray(self._shapes[stream], dtype=np.uint8, buffer=readable,
                           offset=slot * self._frame_bytes[stream])
        leased.add(slot)
        # Kept, so that the callback runs; it holds the set, not this object.
        self._leases[stream][slot] = weakref.ref(frame, lambda _ref, slot=slot: leased.discard(slot))
        return frame

    def close(self, timeout_s: float = 10.0) -> None:
        lock = getattr(self, "_lock", None)
        with lock if lock is not None else contextlib.nullcontext():
            if getattr(self, "_closed", False):
                return
            self._closed = True
        for worker in self._workers:
            worker.close(timeout_s)
        self._slots.clear()
        self._readable.clear()  # not closed: frames still leased keep their mapping until they go
        for block in self._blocks.values():
            block.close()
            block.unlink()
        self._blocks.clear()

    def __enter__(self) -> RenderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
