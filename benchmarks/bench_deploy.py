"""Deployment benchmark: policy inference per query, policy → follower command latency, and the 25 Hz
loop's late ticks with a policy running against without one.

1. Inference: ``predict_chunk`` wall time per query on a station-sized observation (7-D state and
   480x640 RGB for each camera the policy reads), for the replay baseline and for every
   ``--checkpoint`` given (any ``evaluate --checkpoint`` form: a trainer run via
   ``policy.inference.load_policy`` — pass one per preset, e.g. a ``cpu`` and a ``paper`` run — or
   ``lerobot:DIR``, served from the lerobot environment over the socket). With each schedule's
   query rate this is the policy's CPU share:
   ACT (15 Hz, a query per tick) and π0.5 (20 Hz, one query per 10 actions = 2 queries/s).
2. Command latency: the policy thread publishes an action (stamped on the monotonic clock); the
   paced 25 Hz loop's ``DeployController`` sends its arm targets to the follower sink, which stamps
   the arrival. Expected: up to one loop period (40 ms), about 20 ms on average.
   The socket transport of an out-of-process policy is timed separately (state only, and with one
   station-sized image).
3. Late ticks: three windows of the real paced loop — reflex alone, a policy rollout (policy thread
   + deploy controller, ACT schedule), reflex alone again — with a bare sleep+spin pacer in its own
   process over all three (``bench_loop.reference_pacer``), so platform stalls are told apart from
   what the policy costs. Reported per window: loop ticks late by > 2 ms, reference deadlines late by
   > 2 ms, their ratio, and how many late loop ticks overlap a reference stall.

    python benchmarks/bench_deploy.py --seconds 10
    python benchmarks/bench_deploy.py --checkpoint runs/cpu --checkpoint runs/paper
    python benchmarks/bench_deploy.py --checkpoint lerobot:path/to/pretrained_model

Figures depend on the machine several-fold; read them beside the reference line printed first.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_loop import Rig, late_ticks_explained, percentile, reference_pacer
from benchmarks.machine_reference import measure_reference
from controller.arbiter import RuntimeMode
from controller.deploy import DeployConfig, DeployController
from controller.loop import ControlLoop, LoopConfig
from controller.policy_runtime import (
    ACT_SCHEDULE,
    PI05_SCHEDULE,
    PolicyRunner,
    PolicyThread,
    ReplayPolicy,
    observation,
)
from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds
from controller.types import Frame


def synthetic_demo(seconds: float = 12.0, fps: float = 30.0) -> np.ndarray:
    """A recorded-looking 7-D action stream: joints drifting, the gripper closing and reopening."""
    t = np.arange(int(seconds * fps)) / fps
    joints = np.stack([0.2 * np.sin(t / 3), 1.2 + 0.1 * t / seconds, -1.2 + 0 * t, 0 * t,
                       0.3 + 0 * t, 0 * t], axis=1)
    gripper = np.where((t > 3) & (t < 9), 50.0, 70.0)[:, None]
    return np.concatenate([joints, gripper], axis=1).astype(np.float32)


def station_observation(keys: tuple[str, ...], rng: np.random.Generator) -> dict[str, np.ndarray]:
    frames = {k.rsplit(".", 1)[-1]: Frame(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), 0, 0.0)
              for k in keys}
    return observation(rng.standard_normal(7), frames, keys, 1.0)


def bench_inference(name: str, policy, queries: int) -> None:
    rng = np.random.default_rng(0)
    keys = tuple(policy.spec.camera_keys)
    times = []
    for _ in range(queries + 3):
        obs = station_observation(keys, rng)
        t0 = time.perf_counter()
        policy.predict_chunk(obs)
        times.append(time.perf_counter() - t0)
    ms = np.array(times[3:]) * 1e3  # the first queries warm caches / allocators
    p50 = percentile(ms, 50)
    print(f"inference {name} (chunk {policy.spec.chunk_size}, cameras {len(keys)}): p50 {p50:.3f} ms, "
          f"p90 {percentile(ms, 90):.3f} ms, max {ms.max():.3f} ms over {ms.size} queries; "
          f"CPU share at ACT 15 q/s {100 * p50 * 15 / 1e3:.1f} %, at pi05 2 q/s {100 * p50 * 2 / 1e3:.1f} %")


def bench_socket(queries: int) -> None:
    """Round trip of the policy-server socket (replay served by this interpreter: the transport only)."""
    import tempfile

    from policy.deploy.remote import RemotePolicy

    with tempfile.TemporaryDirectory() as tmp:
        np.savez(Path(tmp) / "demo.npz", actions=synthetic_demo())
        with RemotePolicy.spawn(sys.executable, ["--replay-npz", str(Path(tmp) / "demo.npz")]) as remote:
            for label, keys in (("state only", ()), ("+ one 480x640 image", ("observation.images.front",))):
                # The client sends the keys its spec names; widen it so the image crosses the socket.
                remote.spec = dataclasses.replace(remote.spec, camera_keys=keys)
                rng = np.random.default_rng(2)
                times = []
                for _ in range(queries + 3):
                    obs = station_observation(keys, rng)
                    t0 = time.perf_counter()
                    remote.predict_chunk(obs)
                    times.append(time.perf_counter() - t0)
                ms = np.array(times[3:]) * 1e3
                print(f"policy-server socket round trip, {label}: p50 {percentile(ms, 50):.2f} ms, "
                      f"p90 {percentile(ms, 90):.2f} ms over {ms.size}")


def run_window(seconds: float, policy, config: LoopConfig) -> dict:
    """One paced window on the wall clock; with ``policy`` a rollout runs (ACT schedule)."""
    rig = Rig(time.monotonic)
    reflex_cfg = ReflexConfig()
    latencies: list[float] = []
    thread = None
    if policy is None:
        controller = ReflexController(reflex_cfg, ReflexThresholds.default())
        actuate_arm = None
    else:
        rng = np.random.default_rng(1)
        keys = tuple(policy.spec.camera_keys)
        thread = PolicyThread(PolicyRunner(policy, ACT_SCHEDULE), lambda t: station_observation(keys, rng))
        controller = DeployController(DeployConfig(mode=RuntimeMode.POLICY_ARBITER), reflex_cfg,
                                      ReflexThresholds.default(), feed=thread.feed, enabled=lambda: True)

        def actuate_arm(_joints) -> None:
            action = thread.feed().action
            last = controller.last
            if action is not None and last is not None and action.seq == last.policy_seq:
                latencies.append(time.monotonic() - action.t_s)

    loop = ControlLoop(config, controller, tactile=rig.tactile, intent=rig.intent, gripper=rig.gripper,
                       actuate=rig.actuate, actuate_arm=actuate_arm)
    if thread is not None:
        thread.start()
    loop.start()
    time.sleep(seconds)
    loop.stop()
    if thread is not None:
        thread.stop()
    if loop.error is not None:
        raise RuntimeError(f"loop failed: {loop.error!r}")
    stats = thread.stats() if thread is not None else None
    return {"records": loop.history(), "stats": loop.stats, "latency_s": np.array(latencies), "policy": stats}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each loop window (default 10)")
    parser.add_argument("--queries", type=int, default=50, help="inference queries per policy (default 50)")
    parser.add_argument("--checkpoint", action="append", default=[], help="trained checkpoint (repeatable)")
    parser.add_argument("--no-realtime", action="store_true", help="do not try SCHED_FIFO")
    parser.add_argument("--rollout-replay", action="store_true",
                        help="use the replay baseline in the loop windows even when checkpoints are given")
    args = parser.parse_args(argv)

    print(measure_reference().line())
    replay = ReplayPolicy(synthetic_demo(), fps=30.0, step_s=ACT_SCHEDULE.period_s, chunk_size=20,
                          checkpoint_id="replay:synthetic")
    bench_inference("replay baseline", replay, args.queries)
    bench_socket(args.queries)
    loaded = []
    for ckpt in args.checkpoint:
        from policy.deploy.checkpoints import load_checkpoint

        policy = load_checkpoint(ckpt, ACT_SCHEDULE.period_s, "cpu")
        loaded.append(policy)
        bench_inference(f"{policy.spec.checkpoint_id}", policy, args.queries)
    rollout_policy = replay if args.rollout_replay or not loaded else loaded[0]
    print(f"rollout policy for the loop windows: {rollout_policy.spec.checkpoint_id} "
          f"(ACT schedule, {ACT_SCHEDULE.rate_hz:g} Hz); pi05 schedule period "
          f"{PI05_SCHEDULE.period_s * 1e3:.0f} ms x {PI05_SCHEDULE.n_action_steps}")

    config = LoopConfig(realtime=not args.no_realtime, ring_size=int(args.seconds * 30) + 100)
    ctx = mp.get_context("spawn")
    ref_recv, ref_send = ctx.Pipe(duplex=False)
    total_s = 3 * args.seconds + 1.0
    reference = ctx.Process(target=reference_pacer, args=(total_s, config.period_s, config.spin_s,
                                                          config.realtime, ref_send), daemon=True)
    reference.start()
    time.sleep(0.5)
    windows = []
    for name, policy in (("alone", None), ("policy", rollout_policy), ("alone again", None)):
        t0 = time.monotonic()
        result = run_window(args.seconds, policy, config)
        windows.append((name, t0, time.monotonic(), result))
    baseline = np.array(ref_recv.recv()).reshape(-1, 2) if ref_recv.poll(60.0) else None
    reference.join(5.0)

    for name, t0, t1, result in windows:
        records = result["records"]
        late_ms = np.array([r.tick_start_s - r.deadline_s for r in records]) * 1e3
        late = int((late_ms > 2.0).sum())
        line = (f"window {name:<12} ticks {len(records)}, late > 2 ms {late}, p99 lateness "
                f"{percentile(late_ms, 99):.2f} ms, overruns {result['stats'].overruns}")
        if baseline is not None:
            ref = baseline[(baseline[:, 0] >= t0) & (baseline[:, 0] < t1)]
            ref_late = int((ref[:, 1] > 0.002).sum())
            _, shared = late_ticks_explained(records, baseline, config.period_s)
            ratio = late / ref_late if ref_late else (math.inf if late else 1.0)
            line += (f"; reference late {ref_late} of {len(ref)}, ratio loop/reference {ratio:.2f}, "
                     f"late ticks sharing a reference stall {shared}")
        print(line)
        stats = result["policy"]
        if stats is not None:
            lat = result["latency_s"] * 1e3
            print(f"  policy: {stats.actions} actions at {stats.rate_hz:.2f} Hz, mean inference "
                  f"{1e3 * stats.mean_inference_s:.3f} ms, error {stats.error}")
            if lat.size:
                print(f"  command latency policy output -> follower: p50 {percentile(lat, 50):.2f} ms, "
                      f"p90 {percentile(lat, 90):.2f} ms, max {lat.max():.2f} ms over {lat.size} actions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
