"""Headless speed of the simulated station (prints real-time factors).

Two measurements of the same full pick-and-place episode (default: reflex mode, seed 0, plastic cup,
all four image streams at their default resolution: RGB 640x480 @ 30 fps, tactile 320x240 @ 30 fps):

1. closed loop — the whole collection episode as ``reflex-station collect`` runs it: physics, the
   four streams rendered, every tactile frame processed by ``controller.tactile``, the 25 Hz reflex
   loop, teleoperation and the 30 Hz frame records. The time inside the tactile pipeline and the
   controller is reported separately.
2. simulator only — the episode's recorded follower commands replayed open-loop into a fresh
   station with the same seed, every stream read at its own frame rate (so every frame is rendered):
   the cost of the simulation and its sensors alone.
3. physics only — the same replay with no stream read (nothing rendered): the lumped physics,
   beside a physics engine's figure (hardware.md §5.1).

Each is measured three ways in the same process: images drawn in this process, all four streams
drawn in a render process (``controller.sim.render_process``, what ``collect`` uses), and only the two
RGB cameras drawn there.

Prints the machine reference (``benchmarks/machine_reference.py``) before and after: compare factors
from different days as ratios to it.

With a render process, its CPU time per episode is printed beside this process's: on an idle 2-core
machine the two run side by side, so the larger of the two CPU figures bounds the wall-clock factor.
``--spin-s 0`` makes both sides block at once instead of busy-polling first (``render_process.SPIN_S``),
so that each CPU figure is that side's own work alone (what to compare on a shared machine).

Usage: python benchmarks/bench_sim.py [--mode reflex|manual] [--seed S] [--repeat N] [--cv-threads N]
                                      [--spin-s S]
The best of ``--repeat`` runs is reported (the machine is shared; the minimum is the least disturbed).
OpenCV runs single-threaded by default, as the station does (``--cv-threads 0`` keeps OpenCV's pool):
the per-frame operations are too small to gain from threads and only contend on a small CPU.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine_reference import measure_reference
from controller.sim.episode import EpisodeConfig, EpisodeRunner
from controller.sim.render_process import ALL_STREAMS, CAMERAS_ONLY, SPIN_S, RenderProcess
from controller.sim.station import SimStation, StationHardware
from controller.tactile import TactileProcessor
from controller.types import ControlMode


class _Timer:
    def __init__(self) -> None:
        self.seconds = 0.0


def closed_loop(mode: ControlMode, seed: int, hardware=None, renderer=None):
    """One full episode; returns (result, commands, tactile pipeline CPU seconds, the station
    hardware, this process's CPU seconds, the render process's CPU seconds or None)."""
    runner = EpisodeRunner(EpisodeConfig(mode=mode, seed=seed, render_images=True), hardware=hardware,
                           renderer=renderer)
    follower = runner.station.follower
    commands: list[tuple[float, str, tuple]] = []
    clock = runner.station.clock
    original_joints, original_gripper = follower.command_joints, follower.command_gripper

    def log_joints(joints):
        commands.append((clock(), "joints", tuple(joints)))
        original_joints(joints)

    def log_gripper(opening, effort):
        commands.append((clock(), "gripper", (opening, effort)))
        original_gripper(opening, effort)

    follower.command_joints = log_joints  # type: ignore[method-assign]
    follower.command_gripper = log_gripper  # type: ignore[method-assign]
    pipeline = _Timer()
    cpu0 = time.process_time()
    process = TactileProcessor.process

    def timed_process(self, frame):
        t = time.process_time()
        try:
            return process(self, frame)
        finally:
            pipeline.seconds += time.process_time() - t

    worker0 = renderer.worker_cpu_s() if renderer is not None else 0.0
    TactileProcessor.process = timed_process  # type: ignore[method-assign]
    try:
        result = runner.run()
    finally:
        TactileProcessor.process = process  # type: ignore[method-assign]
    cpu = time.process_time() - cpu0
    worker = renderer.worker_cpu_s() - worker0 if renderer is not None else None
    return result, commands, pipeline.seconds, runner.hardware, cpu, worker


def simulator_only(
    seed: int, commands, duration_s: float, start_s: float, hardware=None, renderer=None,
    read_streams: bool = True,
) -> tuple[float, float, int]:
    """Replay ``commands`` into a fresh station, reading every stream at its frame rate (with
    ``read_streams`` False: none, so nothing is rendered — the physics and the exposures alone)."""
    station = SimStation(seed=seed, hardware=hardware)
    station.connect_all()
    station.follower.enable()
    station.advance_to(start_s)
    if renderer is not None:
        station.render_ahead(renderer)
    streams = station.streams
    # Read each frame once it has surely arrived (its latency plus ten mean jitters), so every
    # exposed frame is read and rendered.
    next_read = [s.phase_s + s.latency_s + 10.0 * s.timing.jitter_mean_s if read_streams else math.inf
                 for s in streams]
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    rendered0 = sum(stream.rendered for stream in streams)
    hz = station.world.config.physics_hz
    index = 0
    t_end = start_s + duration_s
    events = sorted({round(t, 6) for t, _, _ in commands if t >= start_s} | {t_end})
    for t in events:
        while True:
            due = min(next_read)
            if due > t:
                break
            # The first physics step at or after the frame's arrival, so each frame is read (rendered).
            station.advance_to(math.ceil(due * hz - 1e-9) / hz)
            for i, stream in enumerate(streams):
                if next_read[i] <= due + 1e-12:
                    stream.latest_frame()
                    next_read[i] += stream.period_s
        station.advance_to(t)
        while index < len(commands) and commands[index][0] <= t + 1e-9:
            _, kind, args = commands[index]
            if commands[index][0] >= start_s:
                if kind == "joints":
                    station.follower.command_joints(args)
                else:
                    station.follower.command_gripper(*args)
            index += 1
    frames = sum(stream.rendered for stream in streams) - rendered0
    return time.perf_counter() - wall0, time.process_time() - cpu0, frames


def report(label: str, mode: str, seed: int, best_loop, best_sim) -> None:
    result, pipeline_s, loop_cpu, worker_cpu = best_loop
    sim_wall, frames, sim_span, sim_cpu = best_sim
    print(f"== images rendered {label}")
    print(
        f"episode: {mode}, seed {seed}, {result.outcome.label.value}, "
        f"{result.duration_s:.2f} s simulated, {result.frames} frames at 30 Hz"
    )
    print(
        f"closed loop (physics + 4 streams + tactile pipeline + reflex + teleop): {result.wall_s:.3f} s wall "
        f"-> {result.speed_factor:.1f}x real time"
    )
    print(f"  CPU time of this process: {loop_cpu:.3f} s -> {result.duration_s / loop_cpu:.1f}x")
    print(f"    of which tactile pipeline (every tactile frame, both sensors): {pipeline_s:.3f} s CPU")
    if worker_cpu is not None:
        print(f"  CPU time of the render process: {worker_cpu:.3f} s -> "
              f"{result.duration_s / worker_cpu:.1f}x")
    print(
        f"simulator only (physics + all 4 streams rendered, {frames} frames): {sim_wall:.3f} s wall for "
        f"{sim_span:.2f} s -> {sim_span / sim_wall:.1f}x real time"
    )
    print(f"  CPU time of this process: {sim_cpu:.3f} s -> {sim_span / sim_cpu:.1f}x")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--mode", choices=("reflex", "manual"), default="reflex")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--cv-threads", type=int, default=1, help="cv2.setNumThreads (0: OpenCV's default)")
    parser.add_argument("--spin-s", type=float, default=SPIN_S,
                        help="render-process busy-poll before blocking (0: CPU figures are work alone)")
    args = parser.parse_args(argv)
    if args.cv_threads > 0:
        import cv2

        cv2.setNumThreads(args.cv_threads)
    mode = ControlMode(args.mode)
    print(measure_reference().line(), flush=True)
    hardware = StationHardware()
    print(f"busy-poll before blocking: {args.spin_s * 1e3:g} ms (the render process and this one)")
    with (RenderProcess(hardware.config, ALL_STREAMS, spin_s=args.spin_s) as all_streams,
          RenderProcess(hardware.config, CAMERAS_ONLY, spin_s=args.spin_s) as cameras):
        for renderer in (all_streams, cameras):  # warm-up: each worker builds its renderers
            closed_loop(mode, args.seed, hardware, renderer)
        for label, process in (("in this process", None),
                               ("in a render process: all four streams", all_streams),
                               ("in a render process: the two RGB cameras", cameras)):
            best_loop = best_sim = None
            for _ in range(max(1, args.repeat)):
                result, commands, pipeline_s, hardware, loop_cpu, worker_cpu = closed_loop(
                    mode, args.seed, hardware, process)
                sim_start = min(t for t, _, _ in commands)
                span = result.duration_s - sim_start
                sim_wall, sim_cpu, frames = simulator_only(args.seed, commands, span, sim_start, hardware,
                                                           process)
                if best_loop is None or result.wall_s < best_loop[0].wall_s:
                    best_loop = (result, pipeline_s, loop_cpu, worker_cpu)
                if best_sim is None or sim_wall < best_sim[0]:
                    best_sim = (sim_wall, frames, span, sim_cpu)
            assert best_loop is not None and best_sim is not None
            report(label, args.mode, args.seed, best_loop, best_sim)
        # The lumped physics alone (arm, gripper, cup, table, exposures; nothing rendered): the
        # figure to set beside a physics engine's (hardware.md §5.1: a lumped-cup MuJoCo scene ran
        # at about 110x real time on a 2-core machine).
        result, commands, _, hardware, _, _ = closed_loop(mode, args.seed, hardware, None)
        sim_start = min(t for t, _, _ in commands)
        span = result.duration_s - sim_start
        best = None
        for _ in range(max(1, args.repeat)):
            wall, cpu, _ = simulator_only(args.seed, commands, span, sim_start, hardware, None,
                                          read_streams=False)
            best = (wall, cpu) if best is None or wall < best[0] else best
        assert best is not None
        print("== physics only (500 Hz world + 250 Hz arm + stream exposures, no images)")
        print(f"  {best[0]:.3f} s wall for {span:.2f} s -> {span / best[0]:.1f}x real time; "
              f"CPU {best[1]:.3f} s -> {span / best[1]:.1f}x")
    print(measure_reference().line())
    return 0


if __name__ == "__main__":
    sys.exit(main())
