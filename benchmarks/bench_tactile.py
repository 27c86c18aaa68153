"""Per-step cost of the two-sensor tactile pipeline: DIS (deployed) against Farneback (reference).

Both sensors are rendered with a moving, pressing and shearing contact, calibrated, and then
processed step by step through ``DualTactileProcessor`` (left and right concurrently) for a fixed
wall-clock time per configuration. Prints median and p99 milliseconds per step (both sensors) and
the Farneback/DIS ratio, at 320x240 and 640x480, plus a sequential DIS row (no left/right
concurrency) and the renderer's cost per frame for reference. Flow runs on the contact window as
deployed (``--full-frame-flow`` for the whole image). Target: median <= 4 ms per step for two
320x240 sensors with DIS.

    python benchmarks/bench_tactile.py --seconds 3 --cv-threads 1
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from controller.sim.tactile_render import ContactState, GelRenderer, RendererConfig
from controller.tactile import DualTactileProcessor, FlowMethod, TactileConfig, TactileProcessor, calibrate
from controller.types import Frame

SIZES = ((240, 320), (480, 640))
SEQUENCE_FRAMES = 100


@dataclass(frozen=True, slots=True)
class Timing:
    label: str
    median_ms: float
    p99_ms: float
    steps: int


def moving_contact(k: int) -> ContactState:
    """A contact that wanders, presses harder and softer, and shears back and forth (25 Hz steps)."""
    t = k * 0.04
    return ContactState(normal_force_n=0.25 + 0.15 * math.sin(2.1 * t), cx=0.3 * math.sin(0.9 * t),
                        cy=0.2 * math.cos(0.7 * t), rx=0.22 + 0.05 * math.sin(1.3 * t), ry=0.33,
                        shear_x_px=2.0 * math.sin(3.0 * t), shear_y_px=-1.0 + 0.5 * math.cos(2.0 * t))


def render_sequences(height: int, width: int) -> tuple[list[list[Frame]], list[list[Frame]], float]:
    """Calibration and moving-contact frames for both sensors, and the renderer's ms per frame."""
    calibration_frames, streams = [], []
    render_s = []
    for seed in (1, 2):
        renderer = GelRenderer(RendererConfig(height=height, width=width), seed=seed)
        calibration_frames.append([Frame(renderer.render(ContactState.no_contact()), i, 0.04 * i)
                                   for i in range(TactileConfig().calibration_frames)])
        stream = []
        for k in range(SEQUENCE_FRAMES):
            start = time.perf_counter()
            image = renderer.render(moving_contact(k))
            render_s.append(time.perf_counter() - start)
            stream.append(Frame(image, 1000 + k, 0.04 * k))
        streams.append(stream)
    return calibration_frames, streams, 1e3 * float(np.median(render_s))


def time_steps(step: Callable[[int], object], seconds: float) -> tuple[float, float, int]:
    durations = []
    deadline = time.perf_counter() + seconds
    k = 0
    while time.perf_counter() < deadline or k < 20:
        start = time.perf_counter()
        step(k)
        durations.append(time.perf_counter() - start)
        k += 1
    ms = 1e3 * np.asarray(durations)
    return float(np.median(ms)), float(np.percentile(ms, 99)), len(durations)


def bench_size(height: int, width: int, seconds: float,
               full_frame_flow: bool = False) -> tuple[list[Timing], float]:
    calibration_frames, streams, render_ms = render_sequences(height, width)
    base = TactileConfig(flow_roi=not full_frame_flow)
    calibrations = [calibrate(frames, base, side)
                    for frames, side in zip(calibration_frames, ("left", "right"), strict=True)]
    left_frames, right_frames = streams
    timings = []
    for method in (FlowMethod.DIS, FlowMethod.FARNEBACK):
        config = replace(base, flow=method)
        with DualTactileProcessor(TactileProcessor(calibrations[0], config),
                                  TactileProcessor(calibrations[1], config)) as dual:
            def step(k: int, dual: DualTactileProcessor = dual) -> object:
                i = k % SEQUENCE_FRAMES
                return dual.process(left_frames[i], right_frames[i])

            timings.append(Timing(f"{method.value} (parallel)", *time_steps(step, seconds)))
    left, right = (TactileProcessor(c, base) for c in calibrations)

    def sequential(k: int) -> object:
        i = k % SEQUENCE_FRAMES
        return left.process(left_frames[i]), right.process(right_frames[i])

    timings.append(Timing("dis (sequential)", *time_steps(sequential, seconds)))
    return timings, render_ms


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="wall-clock time per configuration")
    parser.add_argument("--cv-threads", type=int, default=1,
                        help="cv2.setNumThreads value (1 recommended with two sensors in parallel; "
                             "-1 leaves OpenCV's default)")
    parser.add_argument("--small-only", action="store_true", help="only 320x240")
    parser.add_argument("--full-frame-flow", action="store_true",
                        help="flow over the whole image instead of the contact window (flow_roi=False)")
    args = parser.parse_args(argv)
    if args.cv_threads >= 0:
        cv2.setNumThreads(args.cv_threads)
    where = "full frame" if args.full_frame_flow else "contact window"
    print(f"OpenCV {cv2.__version__}, cv2 threads {cv2.getNumThreads()}, {args.seconds:g} s per row; "
          f"ms per step for TWO sensors, flow on the {where}")
    print(f"{'size':>8} {'pipeline':<22} {'median':>8} {'p99':>8} {'steps':>6} {'ratio':>7}")
    for height, width in SIZES[:1] if args.small_only else SIZES:
        timings, render_ms = bench_size(height, width, args.seconds, args.full_frame_flow)
        dis = timings[0].median_ms
        for timing in timings:
            ratio = timing.median_ms / dis
            print(f"{width}x{height:<4} {timing.label:<22} {timing.median_ms:8.2f} {timing.p99_ms:8.2f} "
                  f"{timing.steps:6d} {ratio:6.1f}x")
        print(f"{width}x{height:<4} {'render (one frame)':<22} {render_ms:8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
