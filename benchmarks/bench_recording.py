"""Recording benchmark: 30 fps, two 480x640 RGB + two 240x320 tactile streams, next to a 25 Hz loop.

Measures, over ``--repeats`` recording windows of ``--seconds`` each (default 3 x 20 s):
* refused (dropped) frames — target 0;
* the 25 Hz loop's late ticks while recording vs. the same loop alone, in alternating windows
  (alone, recording, alone, ..., every window ``--seconds`` long, the same producer work in every
  window) — target: no more late ticks while recording; a bare pacer in the same windows shows how
  late the OS / hypervisor alone made deadlines. Per window it prints the loop's and the pacer's
  late deadlines; per recording window the paired difference against the two alone windows around
  it (loop late rate minus pacer late rate, recording minus alone), and over the pairs the mean,
  how many were worse and a one-sided Wilcoxon signed-rank p (``paired_comparison``): on a shared
  VM whose load changes from one window to the next one pair proves nothing, the scatter over
  several pairs says how far a difference is noise;
* ``add_frame`` call time (the producer never waits on the encoder);
* stop → durable episode (``save_episode``, the slowest of the ``--repeats`` episodes) — target <= 1 s;
* the same frames through lerobot 0.6.1's own ``add_frame``/``save_episode``/``finalize`` (default
  settings, in the Python 3.12 venv, as a subprocess) and the ratio of the stop-to-durable times.

The 25 Hz loop is the real ``controller.loop.ControlLoop`` running the real reflex with its step log.

Measured 2026-12-13 on the 2-core VM (60 s), encoders still on threads of the loop's process: 0 of
1800 frames refused, stop → durable 0.32 s, lerobot 81.8 s (255x). Loop late ticks (> 2 ms) alone /
recording / alone: 9 of 749, 55 of 1497, 16 of 746; the platform reference in the same windows: 23,
47, 40 deadlines late. Since #19 the encoders run in their own process (``storage.encoder_process``,
``VideoConfig.own_process``); ``--compare-in-process`` records a second time with the encoders on
threads of this process, in the same run, as the baseline for the loop's late ticks. Measured
2026-12-17 (15 s, machine reference 33.7 ms, a quiet moment of the shared VM): 0 of 450 refused,
stop → durable 0.24 s (lerobot 132x longer); loop late ticks alone / recording / alone 1 of 187,
1 of 374, 0 of 187 (in-process encoders: 0, 1 of 374, 0). Under heavy load from other users
(machine reference 340-750 ms) both arrangements showed 5-18x more late ticks per tick while
recording, in either order from run to run: that comparison needs a quiet machine.

Alternating windows (``--seconds 5 --repeats 4``), measured 2026-12-17 ~18:15 on the shared VM
under heavy load from other users (machine reference 212 and 109 ms), two runs: 0 of 600 refused,
stop → durable max 1.16 / 0.70 s; loop late ticks per window (alone, rec, alone, ...) 0, 4, 0, 0, 0,
0, 2, 2, 1 and 0, 8, 2, 2, 2, 3, 1, 1, 2 of ~124 (the SCHED_FIFO pacer: 0-1 per window); paired
excess over all four pairs +0.008 / +0.014 late per tick (worse in 2 / 3 of 4 pairs, Wilcoxon p 0.38
/ 0.19), without the first episode -0.0001 / +0.0002 (worse in 1 / 2 of 3, p 0.75 / 0.38). The first
recording window after the writer starts was reproducibly the worst (4-35 late ticks, clustered
~1 s into the episode, with the loop's compute unchanged at 0.2 ms: its thread woke late): the
staging thread's first ``pa.array`` imported pandas (pyarrow's shim) under the GIL. Since the writer
does that at open (``storage.tables.warm_up``), two runs (machine reference 378 / 431 ms): late ticks
per window 0, 1, 2, 1, 0, 0, 0, 0, 0 and 1, 3, 2, 2, 0, 1, 0, 0, 0 of ~124 (recording windows 2 of
498 and 6 of 498, alone 2 of 621 and 3 of 618); paired excess -0.003 / +0.007 late per tick (worse
in 0 / 3 of 4 pairs, Wilcoxon p 1.0 / 0.125): no increase that the scatter between pairs supports.

Every run prints the machine reference (``machine_reference.py``) first and the ratios: late ticks
while recording over late ticks alone (loop and bare pacer), and lerobot's stop-to-durable over ours.
Usage: python benchmarks/bench_recording.py [--seconds 20] [--repeats 3] [--no-lerobot]
       [--compare-in-process] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

FPS = 30
LOOP_PERIOD_S = 0.04
FRONT = (480, 640, 3)
TACTILE = (240, 320, 3)
REPO = Path(__file__).resolve().parent.parent


class Synthetic:
    """Moving content (a textured scene panning 3 px/frame plus a moving square) — deterministic."""

    def __init__(self, shape: tuple[int, int, int], seed: int) -> None:
        rng = np.random.default_rng(seed)
        h, w, _ = shape
        pad = 3 * 40 * FPS
        y, x = np.mgrid[0:h, 0:w + pad]
        base = np.stack([(x * 0.7 + y * 0.3) % 256, (y * 0.9) % 256, (x * 0.2 + 80) % 256], -1)
        noise = rng.integers(0, 40, (h // 8, (w + pad) // 8, 3)).repeat(8, 0).repeat(8, 1)
        self.base = (base + noise[:h, : w + pad]).astype(np.uint8)
        self.shape = shape

    def frame(self, i: int) -> np.ndarray:
        h, w, _ = self.shape
        off = (3 * i) % (self.base.shape[1] - w)
        img = np.ascontiguousarray(self.base[:, off:off + w])
        s = h // 6
        cy, cx = (h // 2 + int(h / 4 * np.sin(i / 15))), (w // 2 + int(w / 4 * np.cos(i / 20)))
        img[max(0, cy - s):cy + s, max(0, cx - s):cx + s] = (200, 40, 40)
        return img


def streams() -> dict[str, Synthetic]:
    return {"front": Synthetic(FRONT, 1), "wrist": Synthetic(FRONT, 2),
            "tactile_left": Synthetic(TACTILE, 3), "tactile_right": Synthetic(TACTILE, 4)}


class LoopProbe:
    """The real 25 Hz ``ControlLoop`` stepping the real reflex (``bench_loop``'s rig: prebuilt grasp
    metrics, a toy gripper) with its CSV step log on, for the whole run; ``window`` summarizes the
    ticks that started between two instants."""

    def __init__(self) -> None:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_loop import Rig

        from controller.loop import ControlLoop, LoopConfig
        from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds

        self._dir = Path(tempfile.mkdtemp(prefix="bench_recording_loop_"))
        rig = Rig(time.monotonic)
        config = ReflexConfig()
        self.loop = ControlLoop(
            LoopConfig(period_s=LOOP_PERIOD_S, ring_size=100_000, log_path=self._dir / "steplog.csv"),
            ReflexController(config, ReflexThresholds.default(config)),
            tactile=rig.tactile, intent=rig.intent, gripper=rig.gripper, actuate=rig.actuate,
        )
        self.records: list = []

    def start(self) -> LoopProbe:
        self.loop.start()
        return self

    def stop(self) -> None:
        self.loop.stop()
        self.records = self.loop.history()
        self.loop.close()
        shutil.rmtree(self._dir, ignore_errors=True)

    def window(self, t0: float, t1: float, reference: np.ndarray | None = None) -> dict[str, float]:
        """Tick statistics in [t0, t1); with the reference pacer's (deadline, lateness) rows also the
        late ticks that no reference stall overlaps within one period (the loop's own lateness)."""
        ticks = [r for r in self.records if t0 <= r.tick_start_s < t1]
        periods = np.asarray([r.period_s for r in ticks], dtype=float)
        dev = np.abs(periods[np.isfinite(periods)] - LOOP_PERIOD_S) * 1e3
        late = np.asarray([r.tick_start_s - r.deadline_s for r in ticks]) * 1e3
        overruns = ticks[-1].overruns - ticks[0].overruns if ticks else 0
        own = None
        if reference is not None:
            from bench_loop import late_ticks_explained

            n_late, shared = late_ticks_explained(ticks, reference, LOOP_PERIOD_S)
            own = n_late - shared
        return {"ticks": len(ticks), "overruns": int(overruns), "late_over_2ms": int((late > 2.0).sum()),
                "late_over_2ms_without_a_platform_stall": own,
                "period_dev_p50_ms": float(np.percentile(dev, 50)),
                "period_dev_p99_ms": float(np.percentile(dev, 99)),
                "period_dev_max_ms": float(dev.max())}


def reference_window(lateness: np.ndarray | None, t0: float, t1: float) -> dict[str, float] | None:
    """The platform reference pacer's deadlines in [t0, t1): how often the bare OS/VM was late."""
    if lateness is None:
        return None
    late = lateness[(lateness[:, 0] >= t0) & (lateness[:, 0] < t1), 1] * 1e3
    return {"deadlines": int(late.size), "late_over_2ms": int((late > 2.0).sum()),
            "lateness_p99_ms": float(np.percentile(late, 99)) if late.size else float("nan")}


def station_frame(i: int, images: dict[str, np.ndarray]) -> dict:
    from controller.types import Frame, SideMetrics, TactileMetrics
    from storage.features import station_frame as build

    def side(k: float) -> SideMetrics:
        return SideMetrics(0.2 * k, 0.1, 0.0, 0.0, 0.5, 0.1, 0.01, False, i, i / FPS)

    cams = {c: Frame(img, i, time.monotonic()) for c, img in images.items()}
    st = np.full(7, i * 1e-3, np.float32)
    return build(state=st, action=st, leader_command=np.zeros(6, np.float32),
                 metrics=TactileMetrics(side(1.0), side(1.2)), reflex_state="holding", cameras=cams,
                 t_s=time.monotonic())


def run_ours(seconds: float, root: Path, own_process: bool = True, repeats: int = 3) -> dict:
    """Alternating windows, one loop and one bare pacer throughout: alone, recording, alone, ...,
    recording, alone (``repeats`` recording windows of ``seconds`` each, every one its own episode,
    and ``repeats + 1`` alone windows of the same length).

    The producer builds the same 30 fps frames in every window and hands them to the writer only
    while recording, so the difference between the windows is the recorder's alone. A bare pacing
    process (``bench_loop.reference_pacer``) runs through all windows and shows how often the OS /
    hypervisor alone made a deadline late in each. Each recording window is compared with the two
    alone windows around it (``paired_comparison``), so a load change of the shared machine between
    windows shows up as scatter between the pairs instead of as a recorder effect.
    """
    import multiprocessing as mp

    from bench_loop import reference_pacer

    from storage.features import reflex_state_names, station_features
    from storage.video import VideoConfig
    from storage.writer import DatasetWriter

    gen = streams()
    probe = LoopProbe()
    ctx = mp.get_context("spawn")
    ref_recv, ref_send = ctx.Pipe(duplex=False)
    # slack: a loaded machine stretches the windows (worker start, saves)
    total_s = (2 * repeats + 1) * seconds + 15.0 * repeats + 15.0
    pacer_ready, pacer_stop = ctx.Event(), ctx.Event()
    reference = ctx.Process(target=reference_pacer, daemon=True,
                            args=(total_s, LOOP_PERIOD_S, 0.002, True, ref_send, pacer_ready, pacer_stop))
    reference.start()
    probe.start()
    writer = DatasetWriter(root, station_features(), enums={"reflex.state": reflex_state_names()},
                           video=VideoConfig(own_process=own_process))
    add_s: list[float] = []
    refused = 0
    frame_index = 0
    offered = saved = report_refused = 0
    max_depth: list[object] = []
    durable: list[float] = []

    def produce(window_s: float, record: bool) -> tuple[float, float]:
        nonlocal refused, frame_index
        t0 = time.monotonic()
        for i in range(int(window_s * FPS)):
            delay = t0 + i / FPS - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            frame = station_frame(frame_index, {c: g.frame(frame_index) for c, g in gen.items()})
            frame_index += 1
            if record:
                a = time.perf_counter()
                refused += not writer.add_frame(frame).accepted
                add_s.append(time.perf_counter() - a)
        return t0, time.monotonic()

    pacer_ready.wait(60.0)
    time.sleep(0.5)
    spans: list[tuple[str, tuple[float, float]]] = [("alone", produce(seconds, False))]
    record_wall_s = 0.0
    for _ in range(repeats):
        writer.start_episode("benchmark")
        frame_index = 0
        n_before = len(add_s)
        span = produce(seconds, True)
        record_wall_s += span[1] - span[0]
        stop = time.perf_counter()
        report = writer.save_episode()
        durable.append(time.perf_counter() - stop)
        offered += len(add_s) - n_before
        saved += report.length
        report_refused += report.refused_frames
        max_depth.append(report.max_queue_depth)
        spans.append(("recording", span))
        spans.append(("alone", produce(seconds, False)))
    pacer_stop.set()
    probe.stop()
    writer.close()
    lateness = np.array(ref_recv.recv()).reshape(-1, 2) if ref_recv.poll(total_s + 30.0) else None
    reference.join(5.0)
    add = np.asarray(add_s) * 1e3
    size = sum(p.stat().st_size for p in root.rglob("*.mp4"))
    windows = [{"kind": kind, "t0_s": span[0], "t1_s": span[1], "loop": probe.window(*span, lateness),
                "platform_reference": reference_window(lateness, *span)} for kind, span in spans]
    return {"encoders": "own process" if own_process else "threads of the loop's process",
            "repeats": repeats, "window_s": seconds,
            "frames_offered": offered, "frames_saved": saved, "refused_frames": refused,
            "report_refused_frames": report_refused, "max_queue_depth_per_episode": max_depth,
            "record_wall_s": record_wall_s, "stop_to_durable_s": max(durable),
            "stop_to_durable_s_per_episode": durable,
            "add_frame_ms_p50": float(np.percentile(add, 50)),
            "add_frame_ms_p99": float(np.percentile(add, 99)),
            "add_frame_ms_max": float(add.max()),
            "windows": windows, "paired": paired_comparison(windows),
            "video_mb": size / 1e6}


def _rate(window: dict, key: str) -> float | None:
    """Late deadlines per deadline in one window: the loop's (``key`` of its figures) or, for
    ``key="pacer"``, the bare pacer's."""
    if key == "pacer":
        ref = window["platform_reference"]
        return None if ref is None else ref["late_over_2ms"] / max(1, ref["deadlines"])
    value = window["loop"][key]
    return None if value is None else value / max(1, window["loop"]["ticks"])


def paired_comparison(windows: list[dict]) -> dict:
    """Each recording window against the mean of the alone windows just before and after it.

    Per pair: ``loop_excess`` = (loop late rate - pacer late rate) while recording minus the same
    while alone, i.e. how much later recording made the loop beyond what the platform did to a bare
    pacer in the same windows (> 0: recording made the loop later); ``loop_own`` = the same for the
    loop's late ticks that no pacer stall overlaps. Summary: the mean over the pairs, how many pairs
    were worse while recording, and the one-sided Wilcoxon signed-rank p-value (scipy) for "recording
    makes the loop later" (with n pairs the smallest possible p is 1/2^n: 0.125 at 3, 0.031 at 5).
    """
    pairs = []
    for i, window in enumerate(windows):
        if window["kind"] != "recording" or i == 0 or i + 1 >= len(windows):
            continue
        around = (windows[i - 1], windows[i + 1])
        pair: dict[str, float | None] = {"index": i}
        for name, key in (("loop", "late_over_2ms"), ("pacer", "pacer"),
                          ("loop_own", "late_over_2ms_without_a_platform_stall")):
            rec = _rate(window, key)
            alone = [_rate(w, key) for w in around]
            pair[f"{name}_late_rate_recording"] = rec
            pair[f"{name}_late_rate_alone"] = (None if rec is None or None in alone
                                               else (alone[0] + alone[1]) / 2.0)  # type: ignore[operator]
        if pair["pacer_late_rate_alone"] is not None:
            pair["loop_excess"] = ((pair["loop_late_rate_recording"] - pair["pacer_late_rate_recording"])
                                   - (pair["loop_late_rate_alone"] - pair["pacer_late_rate_alone"]))
        else:
            pair["loop_excess"] = None
        own = (pair["loop_own_late_rate_recording"], pair["loop_own_late_rate_alone"])
        pair["loop_own"] = None if None in own else own[0] - own[1]  # type: ignore[operator]
        pairs.append(pair)
    out: dict[str, object] = {"pairs": pairs}
    # "after_first": without the writer's first episode, which also pays one-time start-up work
    # (measured separately so a warm-up effect and a steady one are not mixed up).
    for suffix, chosen in (("", pairs), ("_after_first", pairs[1:])):
        for name in ("loop_excess", "loop_own"):
            values = [p[name] for p in chosen if p[name] is not None]
            summary: dict[str, object] = {"n": len(values)}
            if values:
                summary.update({"mean": float(np.mean(values)),
                                "worse_while_recording": sum(v > 0 for v in values),
                                "wilcoxon_p_greater": _wilcoxon_greater(values)})
            out[name + suffix] = summary
    return out


def _wilcoxon_greater(values: list[float]) -> float | None:
    """One-sided signed-rank p-value that the paired differences are > 0 (None if all are 0)."""
    from scipy.stats import wilcoxon

    if not any(values):
        return None
    return float(wilcoxon(values, zero_method="zsplit", alternative="greater").pvalue)


def run_lerobot(seconds: float, root: Path) -> dict:
    """Runs inside the lerobot 0.6.1 venv: the same frames through LeRobotDataset's own recorder."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    gen = streams()
    n = int(seconds * FPS)
    feats = {"observation.state": {"dtype": "float32", "shape": (7,), "names": None},
             "action": {"dtype": "float32", "shape": (7,), "names": None}}
    for cam, g in gen.items():
        feats[f"observation.images.{cam}"] = {"dtype": "video", "shape": g.shape,
                                               "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create("local/bench", fps=FPS, features=feats, root=root, use_videos=True)
    add_s = []
    for i in range(n):
        frame = {"task": "benchmark", "observation.state": np.full(7, i * 1e-3, np.float32),
                 "action": np.full(7, i * 1e-3, np.float32)}
        for cam, g in gen.items():
            frame[f"observation.images.{cam}"] = g.frame(i)[..., ::-1].copy()  # ours got BGR Frames
        a = time.perf_counter()
        ds.add_frame(frame)
        add_s.append(time.perf_counter() - a)
    stop = time.perf_counter()
    ds.save_episode()
    ds.finalize()  # lerobot's parquet files have no footer (not durable) until finalize
    durable_s = time.perf_counter() - stop
    add = np.asarray(add_s) * 1e3
    return {"frames": n, "stop_to_durable_s": durable_s, "add_frame_ms_p50": float(np.percentile(add, 50)),
            "add_frame_ms_p99": float(np.percentile(add, 99))}


def loop_ratios(ours: dict) -> dict[str, float | None]:
    """Late ticks (> 2 ms) per tick while recording over the same while alone, all windows of a
    kind pooled, for the loop and for the bare pacer in the same windows (> 1: deadlines were later
    while recording), and the same for the late ticks no pacer stall explains."""
    def pooled(kind: str, key: str) -> float | None:
        late = ticks = 0
        for w in ours["windows"]:
            if w["kind"] != kind:
                continue
            if key == "pacer":
                ref = w["platform_reference"]
                if ref is None:
                    return None
                late, ticks = late + ref["late_over_2ms"], ticks + ref["deadlines"]
            else:
                late, ticks = late + (w["loop"][key] or 0), ticks + w["loop"]["ticks"]
        return late / max(1, ticks)

    def ratio(key: str) -> float | None:
        alone, recording = pooled("alone", key), pooled("recording", key)
        return None if not alone or recording is None else recording / alone

    return {"loop_late_per_tick_recording_over_alone": ratio("late_over_2ms"),
            "loop_own_late_per_tick_recording_over_alone": ratio("late_over_2ms_without_a_platform_stall"),
            "pacer_late_recording_over_alone": ratio("pacer")}


def summary_lines(result: dict) -> str:
    lines = []
    for name in ("ours", "ours_in_process"):
        ours = result.get(name)
        if not ours:
            continue
        lines.append(f"{name} [{ours['encoders']}]: refused {ours['refused_frames']}/"
                     f"{ours['frames_offered']}, stop->durable max {ours['stop_to_durable_s']:.2f} s "
                     f"over {ours['repeats']} episodes; windows of {ours['window_s']:g} s:")
        for i, w in enumerate(ours["windows"]):
            ref = w["platform_reference"] or {}
            lines.append(f"  {i:2d} {w['kind']:<9} loop late {w['loop']['late_over_2ms']:3d}/"
                         f"{w['loop']['ticks']:<4d} (no pacer stall: "
                         f"{w['loop']['late_over_2ms_without_a_platform_stall']}), overruns "
                         f"{w['loop']['overruns']}, pacer late {ref.get('late_over_2ms')}/"
                         f"{ref.get('deadlines')}")
        paired = ours["paired"]
        for key, what in (("loop_excess", "loop late rate minus pacer late rate"),
                          ("loop_own", "loop late rate without a pacer stall"),
                          ("loop_excess_after_first", "the same without the first episode")):
            summary = paired[key]
            if not summary.get("n"):
                continue
            p = summary["wilcoxon_p_greater"]
            lines.append(f"  paired, recording minus alone, {what}: mean {summary['mean']:+.4f} per tick, "
                         f"worse while recording in {summary['worse_while_recording']} of {summary['n']} "
                         f"pairs, one-sided Wilcoxon p {'n/a (all 0)' if p is None else f'{p:.3f}'}")
    lines.append(f"ratios: {json.dumps(result.get('ratios'))}")
    if "ratios_in_process" in result:
        lines.append(f"ratios, encoders in the loop's process: {json.dumps(result['ratios_in_process'])}")
    if "durable_ratio_lerobot_over_ours" in result:
        lines.append(f"lerobot stop->durable / ours: {result['durable_ratio_lerobot_over_ours']:.1f}x")
    return "\n".join(lines)


def lerobot_python() -> Path | None:
    sys.path.insert(0, str(REPO / "tests" / "lerobot_compat"))
    from venv_helper import venv_python

    return venv_python(build=False)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0,
                        help="length of each window (alone and recording alike)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="recording windows, each between two loop-alone windows")
    parser.add_argument("--no-lerobot", action="store_true")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--compare-in-process", action="store_true",
                        help="also record with the encoders on threads of this process "
                             "(the pre-#19 baseline)")
    parser.add_argument("--lerobot-child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.lerobot_child:
        print(json.dumps(run_lerobot(args.seconds, args.lerobot_child)))
        return 0
    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine_reference import measure_reference

    reference = measure_reference()
    print(reference.line(), flush=True)
    work = Path(tempfile.mkdtemp(prefix="bench-recording-"))
    try:
        result = {"benchmark": "bench_recording", "seconds": args.seconds,
                  "machine_reference": reference.as_dict(), "ours": run_ours(args.seconds, work / "ours",
                                                                    repeats=args.repeats)}
        result["ratios"] = loop_ratios(result["ours"])
        if args.compare_in_process:
            result["ours_in_process"] = run_ours(args.seconds, work / "ours_in_process", own_process=False,
                                                 repeats=args.repeats)
            result["ratios_in_process"] = loop_ratios(result["ours_in_process"])
        python = None if args.no_lerobot else lerobot_python()
        if python is not None:
            proc = subprocess.run([str(python), __file__, "--seconds", str(args.seconds), "--lerobot-child",
                                   str(work / "lerobot")], capture_output=True, text=True,
                                  env={"HF_HUB_OFFLINE": "1", "SVT_LOG": "1", "PATH": "/usr/bin:/bin"})
            try:
                result["lerobot"] = json.loads(proc.stdout.strip().splitlines()[-1])
                result["durable_ratio_lerobot_over_ours"] = (result["lerobot"]["stop_to_durable_s"]
                                                             / result["ours"]["stop_to_durable_s"])
            except (IndexError, ValueError):
                result["lerobot"] = {"error": (proc.stdout + proc.stderr)[-2000:]}
        elif not args.no_lerobot:
            result["lerobot"] = "skipped: lerobot venv not built (bash tests/lerobot_compat/build_venv.sh)"
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = json.dumps(result, indent=2)
    print(text)
    print(summary_lines(result))
    if args.json:
        args.json.write_text(text)
    ours = result["ours"]
    ok = ours["refused_frames"] == 0 and ours["stop_to_durable_s"] <= 1.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
