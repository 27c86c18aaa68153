"""Concurrent acquisition and processing of the two tactile sensors.

Paper, App. "Implementation Notes": image capture runs in persistent background threads and the
controller consumes the latest preprocessed metrics instead of waiting for a fresh read; left and
right metrics are computed in parallel; calibration happens before streaming starts.

* ``SensorWorker``: one thread per sensor polls its ``FrameSource``, processes every new frame (new
  ``seq``) and publishes the latest ``SideMetrics`` under a lock. Any exception (source or
  processing) is published as a failed ``SideMetrics`` carrying the error text, so the controller
  sees it and faults; the thread keeps running and recovers if frames become good again.
* ``DualTactilePipeline``: both workers; ``latest()`` never blocks on a camera read.
  ``fresh_provider(clock, catch_up_after_s)`` is what the live control loop reads: the workers'
  latest metrics, except that a side whose metrics are older than ``catch_up_after_s`` while a newer
  frame has arrived is processed on the caller's thread first, with that worker's second
  (catch-up) processor. On a shared host a worker thread can be descheduled for tens of
  milliseconds, also in the middle of a frame; without the catch-up such a stall ages the metrics
  past the reflex's staleness horizon and faults the grasp although a fresh frame was there. The
  catch-up shares no state with the worker, so it never waits for it.
* ``DualTactileProcessor``: synchronous, deterministic two-sided processing (benchmarks, tests):
  the right side runs on a helper thread while the caller processes the left; OpenCV releases the
  GIL, so the two sides really overlap. On the 2-core VM the per-step hand-off costs more than it
  saves (bench_tactile: its "parallel" rows are slower than "sequential" at 320x240), so neither
  the station nor the simulator uses it: the station runs one ``SensorWorker`` per sensor (no
  fork-join; bench_tactile_workers.py measures its frame-to-metrics latency against one worker for
  both sensors) and the simulated episode processes both sides in turn on its own thread.
* ``calibrate_from_source``: collects the calibration frames from a live source with a timeout.

OpenCV threads: each DIS/Farneback call can itself use OpenCV's thread pool. With both sensors
already processed in parallel on a small CPU (2 cores) that nested parallelism only adds contention,
so the station should call ``cv2.setNumThreads(1)`` once at start-up (a process-wide setting, hence
not done here); ``benchmarks/bench_tactile.py --cv-threads`` measures both settings.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

from controller.tactile.calibration import CalibrationError, SensorCalibration, calibrate
from controller.tactile.config import TactileConfig
from controller.tactile.metrics import TactileProcessor
from controller.types import Frame, SideMetrics, TactileMetrics


class FrameSource(Protocol):
    """A camera (or simulated sensor) that can hand out its newest frame without blocking long."""

    def latest_frame(self) -> Frame | None:
        """The newest frame (its ``seq`` grows with every new image), or None before the first."""
        ...


class SensorWorker:
    """Background thread: polls ``source``, processes each new frame, keeps the latest metrics."""

    def __init__(self, source: FrameSource, processor: TactileProcessor, name: str | None = None,
                 poll_interval_s: float = 0.002,
                 catch_up_processor: TactileProcessor | None = None) -> None:
        """``catch_up_processor`` (same calibration, its own instance) enables ``latest_within``'s
        catch-up; without one ``latest_within`` is ``latest``."""
        if poll_interval_s <= 0.0:
            raise ValueError("poll_interval_s must be positive")
        self.name = name or processor.sensor
        self._source = source
        self._processor = processor
        self._poll_interval_s = poll_interval_s
        self._catch_up_processor = catch_up_processor
        self._lock = threading.Lock()
        self._caught_up = 0
        self._latest = SideMetrics.failed(f"{self.name}: no frame yet")
        self._processed = 0
        self._errors = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"tactile-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> bool:
        """Ask the thread to end and wait up to ``timeout_s``; True when it has ended."""
        self._stop.set()
        thread = self._thread
        if thread is None:
            return True
        thread.join(timeout_s)
        return not thread.is_alive()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def processed_count(self) -> int:
        """Frames processed so far (failed ones included)."""
        with self._lock:
            return self._processed

    @property
    def error_count(self) -> int:
        """Exceptions caught from the source or the processor so far."""
        with self._lock:
            return self._errors

    @property
    def caught_up_count(self) -> int:
        """Frames processed by ``latest_within`` on the caller's thread because the worker was behind."""
        with self._lock:
            return self._caught_up

    def latest_within(self, now_s: float, max_age_s: float) -> SideMetrics:
        """The latest metrics; if they are older than ``max_age_s`` at ``now_s`` and a newer frame has
        arrived, that frame is processed here first by the catch-up processor (the worker is never
        waited for: it may be stalled in the middle of a frame)."""
        latest = self.latest()
        catch_up = self._catch_up_processor
        if catch_up is None or (latest.valid and now_s - latest.t_s <= max_age_s):
            return latest
        try:
            frame = self._source.latest_frame()
        except Exception as exc:  # reported as the worker would: the controller sees it and faults
            self._source_failed(exc)
            return self.latest()
        if frame is None or frame.seq <= latest.seq:
            return latest
        catch_up.continue_from(latest)
        metrics = _process_safely(catch_up, frame)
        self._publish(metrics, processed=False, error=not metrics.valid, caught_up=True)
        return self.latest()

    def latest(self) -> SideMetrics:
        """The most recent metrics (failed with "no frame yet" before the first frame); never waits
        for the camera, only for the instant the worker swaps in a new result."""
        with self._lock:
            return self._latest

    def _publish(self, metrics: SideMetrics, *, processed: bool, error: bool,
                 caught_up: bool = False) -> None:
        with self._lock:
            # A frame's result never replaces a newer frame's (the worker may finish a frame after
            # the catch-up processed a later one); failures without a frame always show.
            if metrics.seq < 0 or metrics.seq > self._latest.seq or self._latest.seq < 0:
                self._latest = metrics
            self._processed += int(processed)
            self._errors += int(error)
            self._caught_up += int(caught_up)

    def _source_failed(self, exc: Exception) -> None:
        self._publish(SideMetrics.failed(f"{self.name}: frame source failed: {type(exc).__name__}: {exc}"),
                      processed=False, error=True)

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # never die silently: the controller must see why
            self._publish(SideMetrics.failed(f"{self.name}: tactile worker stopped: "
                                             f"{type(exc).__name__}: {exc}"),
                          processed=False, error=True)
            raise

    def _loop(self) -> None:
        last_seq: int | None = None
        while not self._stop.is_set():
            try:
                frame = self._source.latest_frame()
            except Exception as exc:
                self._source_failed(exc)
                self._stop.wait(self._poll_interval_s)
                continue
            if frame is None or frame.seq == last_seq:
                self._stop.wait(self._poll_interval_s)
                continue
            last_seq = frame.seq
            try:
                metrics = self._processor.process(frame)
            except Exception as exc:
                self._publish(SideMetrics.failed(f"{self.name}: processing failed: "
                                                 f"{type(exc).__name__}: {exc}", frame.seq,
                                                 frame.t_host_s), processed=True, error=True)
                continue
            self._publish(metrics, processed=True, error=False)


class DualTactilePipeline:
    """Both sensors' workers; ``latest()`` pairs their most recent metrics without blocking."""

    def __init__(self, left_worker: SensorWorker, right_worker: SensorWorker) -> None:
        self.left = left_worker
        self.right = right_worker

    def start(self) -> None:
        self.left.start()
        self.right.start()

    def stop(self, timeout_s: float = 2.0) -> bool:
        """Stop both workers; True when both threads have ended within ``timeout_s`` each."""
        left_done = self.left.stop(timeout_s)
        right_done = self.right.stop(timeout_s)
        return left_done and right_done

    def latest(self) -> TactileMetrics:
        return TactileMetrics(self.left.latest(), self.right.latest())

    def fresh_provider(self, clock: Callable[[], float],
                       catch_up_after_s: float) -> Callable[[], TactileMetrics]:
        """A ``tactile()`` provider for the control loop: ``latest()`` with the catch-up of
        ``SensorWorker.latest_within`` on each side (``clock`` is the frames' time base)."""
        if catch_up_after_s <= 0.0:
            raise ValueError("catch_up_after_s must be positive")

        def provide() -> TactileMetrics:
            now_s = clock()
            return TactileMetrics(self.left.latest_within(now_s, catch_up_after_s),
                                  self.right.latest_within(now_s, catch_up_after_s))

        return provide

    def __enter__(self) -> DualTactilePipeline:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


class DualTactileProcessor:
    """Processes a left and a right frame concurrently and returns both sides' metrics."""

    def __init__(self, left_processor: TactileProcessor, right_processor: TactileProcessor) -> None:
        self.left = left_processor
        self.right = right_processor
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tactile-right")

    def process(self, left_frame: Frame | None, right_frame: Frame | None) -> TactileMetrics:
        right_future = self._executor.submit(_process_safely, self.right, right_frame)
        left = _process_safely(self.left, left_frame)
        return TactileMetrics(left, right_future.result())

    def close(self) -> None:
        self._executor.shutdown(wait=True)

    def __enter__(self) -> DualTactileProcessor:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _process_safely(processor: TactileProcessor, frame: Frame | None) -> SideMetrics:
    try:
        return processor.process(frame)
    except Exception as exc:  # a processing bug must reach the controller as a failed side
        seq = frame.seq if frame is not None else -1
        t_s = frame.t_host_s if frame is not None else float("nan")
        return SideMetrics.failed(f"{processor.sensor}: processing failed: {type(exc).__name__}: {exc}",
                                  seq, t_s)


def calibrate_from_source(source: FrameSource, config: TactileConfig, sensor: str, *,
                          timeout_s: float = 10.0, clock: Callable[[], float] = time.monotonic,
                          sleep: Callable[[float], None] = time.sleep,
                          poll_interval_s: float = 0.005) -> SensorCalibration:
    """Collect ``config.calibration_frames`` distinct frames from ``source`` and calibrate.

    Frames are told apart by ``seq`` (a repeated frame is skipped). Raises ``CalibrationError`` when
    they do not all arrive within ``timeout_s`` of ``clock``, when the source raises, or when the
    calibration itself is refused.
    """
    needed = config.calibration_frames
    frames: list[Frame] = []
    start = clock()
    while len(frames) < needed:
        if clock() - start > timeout_s:
            raise CalibrationError(sensor, f"missing frames: got {len(frames)} of {needed} frames within "
                                   f"{timeout_s:g} s; is the camera streaming?")
        try:
            frame = source.latest_frame()
        except Exception as exc:
            raise CalibrationError(sensor, f"frame source failed: {type(exc).__name__}: {exc}") from exc
        if frame is not None and (not frames or frame.seq > frames[-1].seq):
            frames.append(frame)
        else:
            sleep(poll_interval_s)
    return calibrate(frames, config, sensor)
