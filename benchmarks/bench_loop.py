"""Loop-timing benchmark: the real 25 Hz loop under CPU load from other processes.

Runs ``ControlLoop`` with the real ``ReflexController``, a tactile provider returning prebuilt metrics
of a scripted grasp cycle (close → onset → hold → slip → release, restamped each tick as acquisition
would), the CSV step log enabled and one latest-only subscriber, while ``--load`` busy worker
processes (numpy matrix products) keep every core saturated. Reports tick-period deviation from the
nominal period, start lateness against the absolute deadlines, compute time and overruns, then
replays the log to check determinism at scale.

Targets (25 Hz): period p99 |deviation| <= 2 ms and zero overruns.

A reference process runs the same sleep+spin pacing with no work, in the same time window and half a
period out of phase, so stalls imposed by the OS or hypervisor can be told apart from loop overhead.
On the shared 2-vCPU Firecracker development VM the reference itself is late by > 2 ms on 1-4 % of
its deadlines (stalls of 10-80 ms, also with no load at all and even while busy-spinning), so the
p99 target is not reachable there. The loop matches the reference: 60 s on 2026-12-13, 38 of 1500
loop ticks late by > 2 ms against 36 of 1500 reference deadlines (p99 lateness 10.9 vs 11.7 ms);
its median lateness is 3 µs with SCHED_FIFO and the 2 ms spin.

    python benchmarks/bench_loop.py --seconds 60
    python benchmarks/bench_loop.py --seconds 20 --spin-ms 0 --no-realtime   # compare settings
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.loop import ControlLoop, LoopConfig
from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds
from controller.replay import replay_log
from controller.steplog import read_step_log
from controller.types import (
    ControlMode,
    GripperCommand,
    GripperState,
    OperatorIntent,
    SideMetrics,
    TactileMetrics,
)

CYCLE_STEPS = 200  # 8 s grasp cycle at 25 Hz


def busy_worker(stop: mp.synchronize.Event, seed: int) -> None:
    """CPU load: back-to-back numpy products until told to stop."""
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((160, 160))
    while not stop.is_set():
        for _ in range(20):
            a = np.tanh(a @ a.T * 1e-3)


def prebuilt_cycle() -> list[TactileMetrics]:
    """One grasp cycle of metrics: no contact, F_n ramp to the hold band, slip burst, let go."""
    cycle = []
    for k in range(CYCLE_STEPS):
        if 20 <= k < 40:
            fn = 2.4 * (k - 20) / 20
        elif 40 <= k < 150:
            fn = 2.4 + 0.2 * np.sin(k / 7.0)
        else:
            fn = 0.0
        change = 1.0 if 100 <= k < 103 else 0.02
        left = SideMetrics(fn, fn / 10, 0.05, -0.02, 0.3 * fn, 0.1, change, change > 0.3, k, 0.0)
        right = SideMetrics(1.05 * fn, fn / 11, -0.04, 0.01, 0.25 * fn, -0.1, 0.02, False, k, 0.0)
        cycle.append(TactileMetrics(left, right))
    return cycle


class Rig:
    """Latest-value providers: prebuilt metrics restamped with the acquisition time, a toy gripper."""

    def __init__(self, clock) -> None:
        self.clock = clock
        self.cycle = prebuilt_cycle()
        self.k = -1
        self.opening_mm = 70.0

    def tactile(self) -> TactileMetrics:
        self.k += 1
        m = self.cycle[self.k % CYCLE_STEPS]
        t = self.clock()
        return TactileMetrics(dataclasses.replace(m.left, t_s=t), dataclasses.replace(m.right, t_s=t))

    def intent(self) -> OperatorIntent:
        closed = 10 <= self.k % CYCLE_STEPS < 150
        return OperatorIntent(ControlMode.REFLEX, 5.0 if closed else 60.0)

    def gripper(self) -> GripperState:
        return GripperState(self.opening_mm, 0.3, self.clock())

    def actuate(self, command: GripperCommand) -> None:
        self.opening_mm += max(-3.0, min(3.0, command.position_mm - self.opening_mm))


def cpu_jiffies() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from /proc/stat: time the hypervisor took from this VM."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    return (fields[7] if len(fields) > 7 else 0), sum(fields)


def percentile(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else float("nan")


def reference_pacer(seconds: float, period_s: float, spin_s: float, realtime: bool,
                    out: mp.connection.Connection, ready: mp.synchronize.Event | None = None,
                    stop: mp.synchronize.Event | None = None) -> None:
    """Platform reference, run in its own process alongside the loop, half a period out of phase.

    The same absolute-deadline sleep+spin wait with no work and no other Python threads: its lateness
    is what the OS and hypervisor alone impose in the same time window; the loop cannot beat it.
    """
    if realtime:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(LoopConfig().realtime_priority))
    lateness = []
    if ready is not None:
        ready.set()  # interpreter up: the caller's measurement may start
    t0 = time.monotonic() + period_s / 2
    for k in range(int(seconds / period_s)):
        if stop is not None and stop.is_set():
            break
        deadline = t0 + k * period_s
        remaining = deadline - time.monotonic()
        if remaining > spin_s:
            time.sleep(remaining - spin_s)
        while time.monotonic() < deadline:
            pass
        lateness.append((deadline, time.monotonic() - deadline))
    out.send(lateness)
    out.close()


def late_ticks_explained(records, reference: np.ndarray, period_s: float) -> tuple[int, int]:
    """(late ticks, of which overlap a stall of the reference pacer within one period): a late tick
    that the bare pacer shared was the OS / hypervisor's doing. ``reference``: (deadline, lateness)."""
    stalls = reference[reference[:, 1] > 0.002]
    late = [r for r in records if r.tick_start_s - r.deadline_s > 0.002]
    shared = sum(1 for r in late if np.any((stalls[:, 0] < r.tick_start_s + period_s)
                                            & (stalls[:, 0] + stalls[:, 1] > r.deadline_s - period_s)))
    return len(late), shared


def describe_ms(name: str, values_ms: np.ndarray) -> str:
    return (f"{name}: p50 {percentile(values_ms, 50):.3f} ms, p90 {percentile(values_ms, 90):.3f} ms, "
            f"p99 {percentile(values_ms, 99):.3f} ms, max {values_ms.max():.3f} ms, "
            f"> 2 ms in {int((values_ms > 2.0).sum())} of {values_ms.size}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="run length (default 60)")
    parser.add_argument("--load", type=int, default=os.cpu_count() or 2,
                        help="busy worker processes (default: one per core)")
    parser.add_argument("--spin-ms", type=float, default=LoopConfig().spin_s * 1e3,
                        help="final busy-wait before each deadline in ms")
    parser.add_argument("--no-realtime", action="store_true", help="do not try SCHED_FIFO")
    parser.add_argument("--log", type=Path, default=None, help="keep the step log here")
    parser.add_argument("--no-log", action="store_true", help="run without the CSV step log (diagnosis)")
    parser.add_argument("--no-subscriber", action="store_true", help="run without the telemetry reader")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the concurrent bare-pacing reference process")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine_reference import measure_reference

    machine = measure_reference()  # before the load workers start: the machine itself
    print(machine.line(), flush=True)

    ctx = mp.get_context("spawn")
    stop_load = ctx.Event()
    workers = [ctx.Process(target=busy_worker, args=(stop_load, i), daemon=True) for i in range(args.load)]
    for w in workers:
        w.start()
    time.sleep(1.0)  # let the load ramp up before measuring

    tmp = tempfile.TemporaryDirectory(prefix="bench_loop_")
    log_path = args.log or Path(tmp.name) / "steplog.csv"
    config = LoopConfig(log_path=None if args.no_log else log_path, spin_s=args.spin_ms / 1e3,
                        realtime=not args.no_realtime, ring_size=int(args.seconds * 30) + 100)
    rig = Rig(time.monotonic)
    controller = ReflexController(ReflexConfig(), ReflexThresholds.default())
    loop = ControlLoop(config, controller, tactile=rig.tactile, intent=rig.intent, gripper=rig.gripper,
                       actuate=rig.actuate)
    sub = loop.subscribe()
    received = [0]

    def telemetry() -> None:  # a consumer like the browser telemetry: reads the latest, formats it
        while (record := sub.get(timeout_s=1.0)) is not None or not sub.closed:
            if record is not None:
                received[0] += 1
                _ = f"{record.step} {record.state} {record.command.position_mm:.2f}"

    reader = threading.Thread(target=telemetry, daemon=True)
    if not args.no_subscriber:
        reader.start()
    reference = None
    ref_recv, ref_send = ctx.Pipe(duplex=False)
    if not args.no_reference:
        reference = ctx.Process(target=reference_pacer, args=(args.seconds, config.period_s, config.spin_s,
                                                              config.realtime, ref_send), daemon=True)
    baseline = None
    try:
        if reference is not None:
            reference.start()
            time.sleep(0.5)  # its interpreter start-up would otherwise fall inside the measurement
        jiffies_before = cpu_jiffies()
        loop.start()
        time.sleep(args.seconds)
        stats = loop.stats
        jiffies_after = cpu_jiffies()
        loop.stop()
        if reader.is_alive():
            reader.join(5.0)
        if reference is not None:
            baseline = np.array(ref_recv.recv()).reshape(-1, 2) if ref_recv.poll(30.0) else None
            reference.join(5.0)
    finally:
        loop.close()
        stop_load.set()
        for w in workers:
            w.join(5.0)

    if loop.error is not None:
        print(f"loop failed: {loop.error!r}", file=sys.stderr)
        return 1
    records = loop.history() if args.no_log else read_step_log(log_path)[1]
    periods = np.array([r.period_s for r in records[1:]])
    dev_ms = np.abs(periods - config.period_s) * 1e3
    late_ms = np.array([r.tick_start_s - r.deadline_s for r in records]) * 1e3
    compute_ms = np.array([r.compute_s for r in records]) * 1e3
    states = sorted({r.state for r in records})
    replay = replay_log(log_path) if not args.no_log else None

    print(f"config: period {config.period_s * 1e3:.1f} ms, spin {config.spin_s * 1e3:.2f} ms, "
          f"realtime requested {config.realtime} active {stats.realtime}, load workers {args.load} "
          f"on {os.cpu_count()} cores, {args.seconds:g} s, log {'off' if args.no_log else 'on'}")
    if jiffies_before and jiffies_after:
        steal = jiffies_after[0] - jiffies_before[0]
        total = max(1, jiffies_after[1] - jiffies_before[1])
        print(f"cpu steal reported during the run (hypervisor): {100 * steal / total:.2f} % of CPU time")
    print(f"ticks: {len(records)}, subscriber received {received[0]} (dropped {sub.dropped}), "
          f"states {states}")
    print(f"period mean: {periods.mean() * 1e3:.4f} ms")
    print(describe_ms(f"period |deviation| from {config.period_s * 1e3:.0f} ms", dev_ms))
    print(describe_ms("start lateness vs absolute deadline", late_ms))
    print(f"compute per tick: p50 {percentile(compute_ms, 50):.3f} ms, "
          f"p99 {percentile(compute_ms, 99):.3f} ms, max {compute_ms.max():.3f} ms")
    print(f"overruns: {stats.overruns} (late ticks {stats.late_ticks}, "
          f"skipped periods {stats.skipped_periods})")
    print(replay.summary() if replay else "replay: skipped (no log)")
    figures: dict[str, object] = {
        "benchmark": "bench_loop", "seconds": args.seconds, "load_workers": args.load,
        "machine_reference": machine.as_dict(), "ticks": len(records), "overruns": stats.overruns,
        "period_dev_p99_ms": percentile(dev_ms, 99), "late_over_2ms": int((late_ms > 2.0).sum()),
        "lateness_p99_ms": percentile(late_ms, 99), "compute_p99_ms": percentile(compute_ms, 99),
        "replay_ok": None if replay is None else replay.ok}
    if baseline is not None:
        print(describe_ms("platform reference (bare sleep+spin pacer, own process, same window), "
                          "lateness", baseline[:, 1] * 1e3))
        late, shared = late_ticks_explained(records, baseline, config.period_s)
        print(f"late loop ticks (> 2 ms) overlapping a reference stall within one period: "
              f"{shared} of {late}")
        pacer_late = int((baseline[:, 1] > 0.002).sum())
        figures.update({"pacer_late_over_2ms": pacer_late, "pacer_deadlines": len(baseline),
                        "pacer_lateness_p99_ms": percentile(baseline[:, 1] * 1e3, 99),
                        "late_without_a_platform_stall": late - shared,
                        "late_ratio_loop_over_pacer": (late / len(records)) / (pacer_late / len(baseline))
                        if pacer_late else None})
        ratio = figures["late_ratio_loop_over_pacer"]
        print("late ticks per tick, loop / bare pacer (in-run baseline): "
              + ("n/a (pacer never late)" if ratio is None else f"{ratio:.2f}"))
    met = percentile(dev_ms, 99) <= 2.0 and stats.overruns == 0 and (replay is None or replay.ok)
    figures["targets_met"] = met
    print(f"targets (period p99 deviation <= 2 ms, zero overruns, replay OK): {'MET' if met else 'NOT MET'}")
    if args.json is not None:
        import json

        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    tmp.cleanup()
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
