"""Per-step cost and accuracy of the two-sensor tactile pipeline, against its pre-#19 self and Farneback.

Both sensors are rendered with a moving, pressing and shearing contact, calibrated, and processed
step by step (both sensors per step), at 320x240 and 640x480. The configurations run interleaved
(one step of each in turn, ``--seconds`` per configuration in total), so on a shared machine each
sees the same load and their ratios stay meaningful. Rows (ms per step for TWO sensors, median and p99):

* ``before #19: dis``   the pipeline as it was before issue #19 (``tactile_before_19``): the in-run
  baseline every ratio refers to;
* ``lk (deployed)``     today's default (Lucas-Kanade points);
* ``farneback``         dense Farneback flow (the reference method) with today's preprocessing;

each ``(parallel)``: through ``DualTactileProcessor`` (right side on a helper thread), and
``(sequential)``: both sides on one thread (the compute of a step without the thread hand-off, which
on a loaded machine costs more than a side's processing). Ratios compare rows of the same mode.

Accuracy, on the same renderer with its ground truth, for the old and the new pipeline (and
Farneback): the shear error against the rendered shear over the moving-contact sequence (mean and p95
of |estimate - truth| in px, and the gain = projection of the estimate on the truth), and the slip
events on the moving-contact sequence (smooth shear: every event is a false alarm) and on the same
sequence with three stick-slip jumps of the shear (events at the jumps are hits).

A shear-range table follows: each pipeline's accuracy with the sequences' shear multiplied by
``--shear-scales`` (2, 3, 4: up to 10 px of total shear at 320x240), the range a pipeline still tracks.

Targets (issue #19): two 320x240 sensors <= 2 ms median per step, Farneback in the same run >= 8x
slower, 640x480 <= 6 ms; shear error and slip events not worse than before. Absolute milliseconds
depend on the machine and its load (a shared 2-core VM varies several-fold): read the ratios to the
in-run baseline and the machine reference printed first (benchmarks/README.md).

``farneback`` is the same pipeline with only the flow step swapped (same contact region, same
high-passed window, ``FarnebackParams``' gelslim_shear set, as in the issue's original run); its
preprocessing is today's, which is cheaper than the issue's (float colour difference, bit-exact
GaussianBlur), so against the issue's configuration the ratio would be slightly higher.
Each row also reports the process CPU time per step (``time.process_time``, both threads): on a
loaded machine wall-clock medians favour the shorter step (a long step is preempted more often), so
the ``_cpu_time`` targets are the load-independent reading of the Farneback ratio.

Measured 2026-12-17 (2 s per row, machine reference 25.8 ms, a quiet moment of the shared 2-core VM),
ms per step for two sensors, parallel / sequential: 320x240 before #19 3.11 / 2.82, deployed 1.81 /
1.30 (1.7x / 2.2x faster), Farneback 7.01 / 7.17 (3.9x / 5.5x the deployed); 640x480 before 8.86 /
8.93, deployed 3.38 / 2.82, Farneback 22.0 / 24.2 (6.5x / 8.6x). Shear error (mean |e|) 0.104 ->
0.030 px at 320x240, 0.048 -> 0.024 px at 640x480; slip events: 3 of 3 jumps, no false alarm,
before and after.
After the scratch buffers / box-only opening / plain-Python LK reduction (same results bit for bit),
measured 2026-12-17 18:10-18:20 under very heavy load (load average ~30 on 2 cores, machine reference
310-560 ms), process CPU ms per step, parallel / sequential: 320x240 deployed 1.54-1.84 / 1.16-1.32,
Farneback 7.10-7.50 / 6.88-7.37 (3.9-4.8x / 5.2-6.3x); 640x480 deployed 2.77 / 2.29, Farneback
23.8 / 23.9 (8.6x / 10.4x). Wall-clock sequential medians 1.18-1.54 ms (320x240) and 2.37 ms
(640x480); wall-clock Farneback ratios (9-24x) were inflated by the load and are not a result.
After the row-sampled contact window and the packed window buffers (controller.tactile.lattice; every
SideMetrics of these sequences unchanged bit for bit, the reflex acceptance figures of
acceptance_sim.py --episodes 20 identical), measured 2026-12-17 21:00-21:40 under load (the paper's
experiment running beside; machine reference 112-420 ms), four runs (the first two before the
packing), process CPU ms per step,
sequential: 320x240 deployed 1.13-1.58, Farneback 6.86-8.15 (4.9-6.1x: the 8x target is NOT met);
640x480 deployed 2.23-2.81, Farneback 22.7-26.8 (9.6-10.1x). Wall-clock sequential medians 1.17-1.60
ms (320x240) and 2.30-3.04 ms (640x480). In an interleaved A/B with the previous code in one process
(same frames), 7-14 % less CPU per step at 320x240 and 20-21 % at 640x480. Bound on what is left: with
the contact region computed for free (timed: the shear part alone), Farneback would be 7.2-9.7x, so a
cheaper (e.g. reduced-scale) contact region cannot meet 8x on its own; the LK flow and the high-pass
(about half of the step) would have to get cheaper too, which changes shear. Not done.
After LK starts from the previous frame's shear with one pyramid level (was two from zero) on its own
window (the box grown by LK's reach, 10 px, instead of the dense methods' 16 px), measured 2026-12-18
00:00 (3 s per row, machine reference 28.7 ms, a helper's job at nice 19 beside it), sequential /
parallel: 320x240 deployed 0.77 / 0.98 ms, Farneback 7.3x / 5.3x (CPU time 7.3x / 5.6x: 8x still NOT
met; the same day before the change 6.0x / 3.5x); 640x480 1.41 / 1.72 ms, 13.6x / 11.0x. Shear error
unchanged on the moving sequence (0.030 / 0.024 px); the shear-range table: at 4x the sequences' shear
(10 px total) the deployed error is 0.083 px where two levels from zero had reached 0.68 px (and
before #19 2.19 px). acceptance_sim.py --episodes 20: every figure identical. Fewer points (24, 20)
would pass 8x (7.6-8.2x in one interleaved run) at a 30-45 % larger shear error, and 28 points raised
a false slip alarm on the slipping sequence: the point count is not tuned to the target.
2026-12-18 04:00 (3 s per row, machine reference 22-26 ms, nothing else running), after a float32
high-pass kernel and leaner LK point arithmetic (every result identical; ~2 % in a block A/B):
sequential 320x240 Farneback 7.3x the deployed (6.1x and 7.0x in two runs earlier that day), 640x480
13.0x. Tried and not kept: LK from level 0 (falling back to one pyramid level only when a point's
change exceeds 1-2 px) loses one of the three stick-slip jumps at 4x the shear, with no measurable
gain; a half-resolution high-pass blur (pyrDown, blur, pyrUp) saves ~22 us per sensor but changes
the flow input by up to 4 grey levels.

    python benchmarks/bench_tactile.py --seconds 3 --cv-threads 1 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine_reference import measure_reference
from tactile_before_19 import BeforeTactileProcessor

from controller.sim.tactile_render import ContactState, GelRenderer, RendererConfig
from controller.tactile import (
    DualTactileProcessor,
    FlowMethod,
    SensorCalibration,
    TactileConfig,
    TactileProcessor,
    calibrate,
)
from controller.types import Frame

SIZES = ((240, 320), (480, 640))
SEQUENCE_FRAMES = 100
SLIP_FRAMES = (25, 50, 75)
"""Frames of the slipping sequence at which the shear jumps (stick-slip)."""
SLIP_JUMP_PX = (1.2, -0.8)
"""The jump at 320x240 (scaled with the image width): well above the 0.3 px minimum slip change."""
TARGET_SMALL_MS = 2.0
TARGET_LARGE_MS = 6.0
TARGET_FARNEBACK_RATIO = 8.0

Processor = Callable[[SensorCalibration, TactileConfig], TactileProcessor]
PIPELINES: dict[str, tuple[Processor, FlowMethod]] = {
    "before #19: dis": (BeforeTactileProcessor, FlowMethod.DIS),
    "lk (deployed)": (TactileProcessor, FlowMethod.LK),
    "farneback": (TactileProcessor, FlowMethod.FARNEBACK),
}


@dataclass(frozen=True, slots=True)
class Timing:
    label: str
    median_ms: float
    p99_ms: float
    steps: int
    cpu_median_ms: float = float("nan")
    ratio_to_before: float = float("nan")


@dataclass(frozen=True, slots=True)
class Accuracy:
    """Shear against the renderer's truth and slip events, one pipeline, one size."""

    pipeline: str
    shear_error_mean_px: float
    shear_error_p95_px: float
    shear_gain: float
    slip_threshold_px: float
    slip_events_moving: int
    slip_hits: int
    slip_jumps: int
    slip_false_alarms: int


def moving_contact(k: int, scale: float = 1.0) -> ContactState:
    """A contact that wanders, presses harder and softer, and shears back and forth (25 Hz steps);
    shear in pixels of a 320-wide image times ``scale``."""
    t = k * 0.04
    return ContactState(normal_force_n=0.25 + 0.15 * math.sin(2.1 * t), cx=0.3 * math.sin(0.9 * t),
                        cy=0.2 * math.cos(0.7 * t), rx=0.22 + 0.05 * math.sin(1.3 * t), ry=0.33,
                        shear_x_px=scale * 2.0 * math.sin(3.0 * t),
                        shear_y_px=scale * (-1.0 + 0.5 * math.cos(2.0 * t)))


def slipping_contact(k: int, scale: float = 1.0) -> ContactState:
    """``moving_contact`` whose shear jumps by ``SLIP_JUMP_PX`` at each of ``SLIP_FRAMES``, alternating
    in sign (stick-slip: the jump persists until the next one)."""
    state = moving_contact(k, scale)
    jumps = sum(1 for f in SLIP_FRAMES if k >= f)
    offset = scale * (jumps % 2)
    return replace(state, shear_x_px=state.shear_x_px + offset * SLIP_JUMP_PX[0],
                   shear_y_px=state.shear_y_px + offset * SLIP_JUMP_PX[1])


@dataclass
class Sequences:
    calibration: list[list[Frame]]
    moving: list[list[Frame]]
    slipping: list[list[Frame]]
    truth_moving: np.ndarray  # (frames, 2) px
    truth_slipping: np.ndarray
    render_ms: float


def render_sequences(height: int, width: int, scale: float = 1.0) -> Sequences:
    """Calibration, moving-contact and slipping frames for both sensors, with the true shear.

    The shear is in pixels at every size (the renderer's unit); at ``scale`` 1 the moving sequence
    stays slip-free, larger scales test the range a pipeline tracks (``shear_range``)."""
    calibration, moving, slipping = [], [], []
    render_s = []
    for seed in (1, 2):
        renderer = GelRenderer(RendererConfig(height=height, width=width), seed=seed)
        calibration.append([Frame(renderer.render(ContactState.no_contact()), i, 0.04 * i)
                            for i in range(TactileConfig().calibration_frames)])
        stream = []
        for k in range(SEQUENCE_FRAMES):
            start = time.perf_counter()
            image = renderer.render(moving_contact(k, scale))
            render_s.append(time.perf_counter() - start)
            stream.append(Frame(image, 1000 + k, 0.04 * k))
        moving.append(stream)
        slipping.append([Frame(renderer.render(slipping_contact(k, scale)), 2000 + k, 0.04 * k)
                         for k in range(SEQUENCE_FRAMES)])
    truth = [np.array([(s.shear_x_px, s.shear_y_px) for s in (f(k, scale) for k in range(SEQUENCE_FRAMES))])
             for f in (moving_contact, slipping_contact)]
    return Sequences(calibration, moving, slipping, truth[0], truth[1], 1e3 * float(np.median(render_s)))


def accuracy(name: str, make: Processor, config: TactileConfig, calibration: SensorCalibration,
             seqs: Sequences) -> Accuracy:
    """Left sensor: shear error on the moving sequence, slip events on both sequences."""
    processor = make(calibration, config)
    moving = [processor.process(f) for f in seqs.moving[0]]
    estimate = np.array([(m.shear_x_px, m.shear_y_px) for m in moving])
    truth = seqs.truth_moving
    error = np.linalg.norm(estimate - truth, axis=1)
    strong = np.linalg.norm(truth, axis=1) > 0.5
    gain = (estimate * truth).sum(axis=1)[strong] / (truth * truth).sum(axis=1)[strong]
    processor.reset()
    slipping = [processor.process(f) for f in seqs.slipping[0]]
    slips = {k for k, m in enumerate(slipping) if m.slip}
    hits = len(slips & set(SLIP_FRAMES))
    return Accuracy(name, float(error.mean()), float(np.percentile(error, 95)), float(np.median(gain)),
                    processor.slip_threshold_px, sum(m.slip for m in moving), hits, len(SLIP_FRAMES),
                    len(slips - set(SLIP_FRAMES)))


def shear_range(height: int, width: int, scales: Sequence[float]) -> list[tuple[float, Accuracy]]:
    """Each pipeline's accuracy on the sequences with their shear multiplied by each of ``scales``
    (up to 2.5 x scale px of total shear, stick-slip jumps of 1.4 x scale px)."""
    out = []
    for scale in scales:
        seqs = render_sequences(height, width, scale)
        for name, (make, method) in PIPELINES.items():
            config = TactileConfig(flow=method)
            calibration = calibrate(seqs.calibration[0], config, "left")
            out.append((scale, accuracy(name, make, config, calibration, seqs)))
    return out


def time_interleaved(steps: dict[str, Callable[[int], object]], seconds: float) -> list[Timing]:
    """Run the steps round-robin (one step of each per round) for ``seconds`` per step in total, so
    every configuration sees the same moments of a shared machine's load."""
    durations: dict[str, list[float]] = {label: [] for label in steps}
    cpu: dict[str, list[float]] = {label: [] for label in steps}
    deadline = time.perf_counter() + seconds * len(steps)
    k = 0
    while time.perf_counter() < deadline or k < 20:
        for label, step in steps.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            step(k)
            durations[label].append(time.perf_counter() - start)
            cpu[label].append(time.process_time() - start_cpu)
        k += 1
    out = []
    for label, values in durations.items():
        ms = 1e3 * np.asarray(values)
        out.append(Timing(label, float(np.median(ms)), float(np.percentile(ms, 99)), len(values),
                          1e3 * float(np.median(cpu[label]))))
    return out


def bench_size(height: int, width: int, seconds: float,
               full_frame_flow: bool = False) -> tuple[list[Timing], list[Accuracy], float]:
    seqs = render_sequences(height, width)
    base = TactileConfig(flow_roi=not full_frame_flow)
    left_frames, right_frames = seqs.moving
    accuracies: list[Accuracy] = []
    steps: dict[str, Callable[[int], object]] = {}
    duals: list[DualTactileProcessor] = []
    try:
        for name, (make, method) in PIPELINES.items():
            config = replace(base, flow=method)
            # Calibration measures the shear noise with the pipeline's own flow (the slip threshold).
            calibrations = [calibrate(frames, config, side)
                            for frames, side in zip(seqs.calibration, ("left", "right"), strict=True)]
            accuracies.append(accuracy(name, make, config, calibrations[0], seqs))
            dual = DualTactileProcessor(make(calibrations[0], config), make(calibrations[1], config))
            duals.append(dual)

            def parallel(k: int, dual: DualTactileProcessor = dual) -> object:
                i = k % SEQUENCE_FRAMES
                return dual.process(left_frames[i], right_frames[i])

            steps[f"{name} (parallel)"] = parallel
            left, right = (make(c, config) for c in calibrations)

            def sequential(k: int, left: TactileProcessor = left, right: TactileProcessor = right) -> object:
                i = k % SEQUENCE_FRAMES
                return left.process(left_frames[i]), right.process(right_frames[i])

            steps[f"{name} (sequential)"] = sequential
        timings = time_interleaved(steps, seconds)
    finally:
        for dual in duals:
            dual.close()
    before = {t.label.rsplit(" ", 1)[1]: t.median_ms for t in timings if t.label.startswith("before")}
    timings = [replace(t, ratio_to_before=t.median_ms / before[t.label.rsplit(" ", 1)[1]]) for t in timings]
    return timings, accuracies, seqs.render_ms


def _row(timings: list[Timing], label: str) -> Timing:
    return next(t for t in timings if t.label == label)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="wall-clock time per configuration")
    parser.add_argument("--cv-threads", type=int, default=1,
                        help="cv2.setNumThreads value (1 recommended with two sensors in parallel; "
                             "-1 leaves OpenCV's default)")
    parser.add_argument("--small-only", action="store_true", help="only 320x240")
    parser.add_argument("--full-frame-flow", action="store_true",
                        help="flow over the whole image instead of the contact window (flow_roi=False)")
    parser.add_argument("--shear-scales", default="2,3,4",
                        help="comma-separated multiples of the sequences' shear for the range table "
                             "('' skips it)")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    reference = measure_reference()
    if args.cv_threads >= 0:
        cv2.setNumThreads(args.cv_threads)
    where = "full frame" if args.full_frame_flow else "contact window"
    print(reference.line())
    print(f"OpenCV {cv2.__version__}, cv2 threads {cv2.getNumThreads()}, {args.seconds:g} s per row; "
          f"ms per step for TWO sensors, flow on the {where}; ratio = median / 'before #19' median")
    result: dict[str, object] = {"benchmark": "bench_tactile", "seconds": args.seconds,
                                 "machine_reference": reference.as_dict(), "sizes": {}}
    targets: dict[str, bool] = {}
    for height, width in SIZES[:1] if args.small_only else SIZES:
        timings, accuracies, render_ms = bench_size(height, width, args.seconds, args.full_frame_flow)
        size = f"{width}x{height}"
        print(f"\n{'size':>8} {'pipeline':<28} {'median':>8} {'p99':>8} {'steps':>6} {'vs before':>10} "
              f"{'cpu median':>11}")
        for t in timings:
            print(f"{size:>8} {t.label:<28} {t.median_ms:8.2f} {t.p99_ms:8.2f} {t.steps:6d} "
                  f"{t.ratio_to_before:9.2f}x {t.cpu_median_ms:11.2f}")
        print(f"{size:>8} {'render (one frame)':<28} {render_ms:8.2f}")
        modes = {}
        cpu_ratios: dict[str, float] = {}
        for mode in ("parallel", "sequential"):
            new = _row(timings, f"lk (deployed) ({mode})")
            farneback = _row(timings, f"farneback ({mode})")
            modes[mode] = (new, 1.0 / new.ratio_to_before, farneback.median_ms / new.median_ms)
            cpu_ratios[mode] = farneback.cpu_median_ms / new.cpu_median_ms
            print(f"{size:>8} {mode}: speed-up over before #19 {modes[mode][1]:.2f}x, "
                  f"farneback / deployed {modes[mode][2]:.1f}x (process CPU time: "
                  f"{cpu_ratios[mode]:.1f}x)")
        print(f"{size:>8} {'accuracy':<28} {'err mean':>9} {'err p95':>8} {'gain':>6} {'slip thr':>9} "
              f"{'moving':>7} {'hits':>6} {'false':>6}")
        for a in accuracies:
            print(f"{size:>8} {a.pipeline:<28} {a.shear_error_mean_px:9.3f} {a.shear_error_p95_px:8.3f} "
                  f"{a.shear_gain:6.3f} {a.slip_threshold_px:9.3f} {a.slip_events_moving:7d} "
                  f"{a.slip_hits:3d}/{a.slip_jumps:<2d} {a.slip_false_alarms:6d}")
        scales = [float(v) for v in args.shear_scales.split(",") if v.strip()]
        ranges = shear_range(height, width, scales)
        if ranges:
            print(f"{size:>8} {'shear range':<28} {'err mean':>9} {'err p95':>8} {'hits':>6}   "
                  "(shear x scale: largest total shear 2.5 x scale px)")
        for scale, a in ranges:
            print(f"{size:>8} {f'x{scale:g} {a.pipeline}':<28} {a.shear_error_mean_px:9.3f} "
                  f"{a.shear_error_p95_px:8.3f} {a.slip_hits:3d}/{a.slip_jumps:<2d}")
        result["sizes"][size] = {  # type: ignore[index]
            "shear_range": [{"scale": scale, **asdict(a)} for scale, a in ranges],
            "timings": [asdict(t) for t in timings], "accuracy": [asdict(a) for a in accuracies],
            "render_ms": render_ms, "speedup_over_before": modes["parallel"][1],
            "farneback_over_deployed": modes["parallel"][2],
            "speedup_over_before_sequential": modes["sequential"][1],
            "farneback_over_deployed_sequential": modes["sequential"][2],
            "farneback_over_deployed_cpu": cpu_ratios["parallel"],
            "farneback_over_deployed_cpu_sequential": cpu_ratios["sequential"]}
        before_acc, new_acc = accuracies[0], accuracies[1]
        limit = TARGET_SMALL_MS if width == 320 else TARGET_LARGE_MS
        for mode, (new, _speedup, fb_ratio) in modes.items():
            targets[f"{size}_median_le_{limit:g}ms_{mode}"] = new.median_ms <= limit
            if width == 320:
                targets[f"{size}_farneback_ge_{TARGET_FARNEBACK_RATIO:g}x_{mode}"] = \
                    fb_ratio >= TARGET_FARNEBACK_RATIO
                # Under load wall-clock favours the shorter step (a long one is preempted more
                # often): the CPU-time ratio is the one that does not depend on the load.
                targets[f"{size}_farneback_ge_{TARGET_FARNEBACK_RATIO:g}x_{mode}_cpu_time"] = \
                    cpu_ratios[mode] >= TARGET_FARNEBACK_RATIO
        targets[f"{size}_shear_error_not_worse"] = (new_acc.shear_error_mean_px
                                                    <= before_acc.shear_error_mean_px * 1.05)
        targets[f"{size}_slip_not_worse"] = (new_acc.slip_hits >= before_acc.slip_hits
                                             and new_acc.slip_false_alarms + new_acc.slip_events_moving
                                             <= before_acc.slip_false_alarms + before_acc.slip_events_moving)
    result["targets"] = targets
    print("\ntargets (absolute ms are this machine at this moment; compare ratios across machines):")
    for name, ok in targets.items():
        print(f"  [{'MET' if ok else 'NOT MET'}] {name}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
