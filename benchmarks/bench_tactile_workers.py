"""Frame-to-metrics latency of the live station's tactile arrangement against a single worker.

The live station (``server.rig``) processes each sensor on its own ``SensorWorker`` thread as its
frames arrive (``DualTactilePipeline``); ``DualTactileProcessor`` (right side on a helper thread,
fork-join per step) is used only by benchmarks and tests, and the simulator episode processes both
sides in turn on one thread. This script feeds both workers rendered 320x240 frames at 30 fps (the
sensors' rate) and measures, per frame, the time from the frame's arrival to its metrics being
published (``latest()`` showing its ``seq``), for:

* ``two workers`` : the station's default, one ``SensorWorker`` per sensor;
* ``one worker``  : a single thread that processes the left and then the right frame of each pair.

The arrangements alternate in windows of ``--seconds`` (``--repeats`` each) so both see the same load
of a shared machine. Prints the machine reference first, per-window medians and p99s, and the ratio
of the medians (one worker / two workers; > 1: the station's default is faster).

Measured 2026-12-17 ~18:10-18:20 on the shared 2-core VM under heavy load (machine reference 402
and 327 ms), two runs of 3 x 3 s windows each: median of window medians two workers 2.62 / 2.96 ms,
one worker 3.04 / 3.20 ms (one / two = 1.16x / 1.08x); window medians ranged 2.16-3.34 ms (two) and
2.60-16.8 ms (one), so the default is the faster arrangement, by a margin within the scatter.

    python benchmarks/bench_tactile_workers.py --seconds 3 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_tactile import render_sequences
from machine_reference import measure_reference

from controller.tactile import SensorWorker, TactileConfig, TactileProcessor, calibrate
from controller.types import Frame

FPS = 30.0


class Feed:
    """A frame source that publishes the next prerendered frame at each tick of a 30 fps clock."""

    def __init__(self, frames: list[Frame]) -> None:
        self._frames = frames
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self.arrival_s: dict[int, float] = {}
        self._seq = 0

    def publish(self) -> None:
        self._seq += 1
        base = self._frames[self._seq % len(self._frames)]
        frame = Frame(base.image, self._seq, time.monotonic())
        with self._lock:
            self._latest = frame
            self.arrival_s[self._seq] = frame.t_host_s

    def latest_frame(self) -> Frame | None:
        with self._lock:
            return self._latest


def _watch(latest, feeds: list[Feed], stop: threading.Event, out: list[float]) -> None:
    """Polls the published metrics (as the 25 Hz loop's provider would, but every 0.2 ms) and records
    arrival-to-publication latency of each new seq."""
    seen = [0, 0]
    while not stop.is_set():
        for side, metrics in enumerate(latest()):
            if metrics.seq > seen[side]:
                seen[side] = metrics.seq
                out.append(time.monotonic() - feeds[side].arrival_s[metrics.seq])
        time.sleep(0.0002)


def run_window(kind: str, calibrations, frames, config: TactileConfig, seconds: float) -> list[float]:
    feeds = [Feed(frames[0]), Feed(frames[1])]
    latencies: list[float] = []
    stop = threading.Event()
    if kind == "two workers":
        workers = [SensorWorker(feed, TactileProcessor(cal, config), side)
                   for feed, cal, side in zip(feeds, calibrations, ("left", "right"), strict=True)]
        for w in workers:
            w.start()

        def latest():
            return workers[0].latest(), workers[1].latest()
    else:
        processors = [TactileProcessor(cal, config) for cal in calibrations]
        results = [processors[0].process(None), processors[1].process(None)]
        lock = threading.Lock()

        def single() -> None:
            last = [0, 0]
            while not stop.is_set():
                fresh = [f.latest_frame() for f in feeds]
                busy = False
                for side, frame in enumerate(fresh):
                    if frame is not None and frame.seq != last[side]:
                        last[side] = frame.seq
                        metrics = processors[side].process(frame)
                        with lock:
                            results[side] = metrics
                        busy = True
                if not busy:
                    stop.wait(0.002)  # SensorWorker's poll interval

        thread = threading.Thread(target=single, daemon=True)
        thread.start()

        def latest():
            with lock:
                return tuple(results)
    watcher = threading.Thread(target=_watch, args=(latest, feeds, stop, latencies), daemon=True)
    watcher.start()
    t0 = time.monotonic()
    for k in range(int(seconds * FPS)):
        delay = t0 + k / FPS - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        for feed in feeds:
            feed.publish()
    time.sleep(0.1)
    stop.set()
    watcher.join(2.0)
    if kind == "two workers":
        for w in workers:
            w.stop()
    else:
        thread.join(2.0)
    return latencies


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="length of each window")
    parser.add_argument("--repeats", type=int, default=3, help="windows per arrangement")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    reference = measure_reference()
    cv2.setNumThreads(1)  # as the station does at start-up
    print(reference.line())
    seqs = render_sequences(240, 320)
    config = TactileConfig()
    calibrations = [calibrate(f, config, side) for f, side in zip(seqs.calibration, ("left", "right"),
                                                                    strict=True)]
    windows = []
    for _ in range(args.repeats):
        for kind in ("two workers", "one worker"):
            ms = 1e3 * np.asarray(run_window(kind, calibrations, seqs.moving, config, args.seconds))
            windows.append({"kind": kind, "frames": int(ms.size), "median_ms": float(np.median(ms)),
                            "p99_ms": float(np.percentile(ms, 99))})
            print(f"{kind:<12} frames {ms.size:4d}  arrival->metrics median {np.median(ms):6.2f} ms, "
                  f"p99 {np.percentile(ms, 99):6.2f} ms")
    medians = {k: float(np.median([w["median_ms"] for w in windows if w["kind"] == k]))
               for k in ("two workers", "one worker")}
    ratio = medians["one worker"] / medians["two workers"]
    print(f"median of window medians: two workers (station default) {medians['two workers']:.2f} ms, "
          f"one worker {medians['one worker']:.2f} ms; one / two = {ratio:.2f}x")
    if args.json:
        args.json.write_text(json.dumps({"benchmark": "bench_tactile_workers",
                                         "machine_reference": reference.as_dict(), "windows": windows,
                                         "medians_ms": medians, "one_over_two": ratio}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
