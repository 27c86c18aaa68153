"""Jobs benchmark: submit-to-start latency per backend, and the 25 Hz loop with a training job.

1. Latency: ``--jobs`` jobs of the ``pace`` test program (``tests/job_programs/pace.py``, one step,
   no sleep) are submitted one after another to the jobs service; per job it reports submit →
   ``running`` in the index (the scheduler's part) and submit → the child's first progress line
   (the interpreter is up and working). Local backend always; Ray against a loopback Ray head
   started here (``--no-ray`` skips it; the head's start-up is not counted).
2. Loop: the real ``ControlLoop`` (``benchmarks/bench_loop.py``'s rig: the real reflex, prebuilt
   tactile metrics, the step log on) beside the bare reference pacer in its own process, for
   ``--seconds`` without a job and then ``--seconds`` while a training job runs as a local child
   (nice +10): ``train`` when ``policy`` is installed, else ``lerobot-train`` when its venv is built,
   else an ``export`` (named in the output). Late ticks (> 2 ms) are reported against the pacer's
   late deadlines in the same window: with the job, the loop should stay at the pacer's ratio.

    python benchmarks/bench_jobs.py --seconds 30 --jobs 5
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the tiny dataset and the pace program of the jobs tests

from benchmarks.bench_loop import Rig, describe_ms, late_ticks_explained, reference_pacer  # noqa: E402
from benchmarks.machine_reference import measure_reference  # noqa: E402


def _service(data: Path, **config):  # type: ignore[no-untyped-def]
    from jobs_helpers import test_kinds

    from server.jobs.service import JobsConfig, JobService

    return JobService(
        f"sqlite:///{data}/index.sqlite", data, JobsConfig(poll_period_s=0.05, **config), kinds=test_kinds()
    )


def _wait(predicate, timeout_s: float = 300.0, period_s: float = 0.005):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period_s)
    raise TimeoutError("job did not get there in time")


def latency(service, n: int) -> tuple[list[float], list[float]]:  # type: ignore[no-untyped-def]
    to_running, to_first_line = [], []
    for _ in range(n):
        t0 = time.monotonic()
        job = service.submit("pace", {"steps": 1, "period_s": 0.0}, "bench")
        progress = Path(job["run_dir"]) / "progress.jsonl"
        _wait(lambda j=job: service.get(j["id"])["state"] != "queued")
        to_running.append(time.monotonic() - t0)
        _wait(lambda p=progress: p.exists() and p.stat().st_size > 0)
        to_first_line.append(time.monotonic() - t0)
        _wait(lambda j=job: service.get(j["id"])["state"] in ("succeeded", "failed"))
    return to_running, to_first_line


def _ms(values: list[float]) -> str:
    return (
        f"median {statistics.median(values) * 1e3:.0f} ms, min {min(values) * 1e3:.0f} ms, "
        f"max {max(values) * 1e3:.0f} ms (n={len(values)})"
    )


def loop_window(seconds: float):  # type: ignore[no-untyped-def]
    """Run the loop and the reference pacer for ``seconds``: (records, reference (deadline, lateness))."""
    from controller.loop import ControlLoop, LoopConfig
    from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds
    from controller.steplog import read_step_log

    ctx = mp.get_context("spawn")
    tmp = tempfile.TemporaryDirectory(prefix="bench_jobs_")
    log_path = Path(tmp.name) / "steplog.csv"
    config = LoopConfig(log_path=log_path, ring_size=int(seconds * 30) + 100)
    rig = Rig(time.monotonic)
    loop = ControlLoop(
        config,
        ReflexController(ReflexConfig(), ReflexThresholds.default()),
        tactile=rig.tactile,
        intent=rig.intent,
        gripper=rig.gripper,
        actuate=rig.actuate,
    )
    recv, send = ctx.Pipe(duplex=False)
    ref = ctx.Process(
        target=reference_pacer,
        args=(seconds, config.period_s, config.spin_s, config.realtime, send),
        daemon=True,
    )
    ref.start()
    time.sleep(0.5)
    try:
        loop.start()
        time.sleep(seconds)
        loop.stop()
        reference = np.array(recv.recv()).reshape(-1, 2) if recv.poll(30.0) else np.zeros((0, 2))
        ref.join(5.0)
    finally:
        loop.close()
    records = read_step_log(log_path)[1]
    tmp.cleanup()
    return records, reference, config.period_s


def training_job(service, data: Path) -> tuple[str, dict]:  # type: ignore[no-untyped-def]
    from jobs_helpers import DATASET

    try:
        import policy.train  # noqa: F401

        return "train", {"dataset": DATASET, "steps": 100_000, "seeds": [1], "device": "cpu"}
    except ImportError:
        pass
    if service.lerobot_python:
        return "lerobot-train", {
            "dataset": DATASET,
            "steps": 100_000,
            "batch": 2,
            "chunk_size": 5,
            "device": "cpu",
            "log_freq": 1,
        }
    return "export", {"dataset": DATASET}


def report_loop(name: str, records, reference, period_s: float) -> tuple[int, int]:  # type: ignore[no-untyped-def]
    late_ms = np.array([r.tick_start_s - r.deadline_s for r in records]) * 1e3
    late, shared = late_ticks_explained(records, reference, period_s)
    ref_late = int((reference[:, 1] > 0.002).sum()) if reference.size else 0
    print(f"{name}: {describe_ms('loop start lateness', late_ms)}")
    print(
        f"{name}: loop late ticks {late} (of which {shared} beside a pacer stall), pacer late deadlines "
        f"{ref_late} of {len(reference)}; ratio loop/pacer {late / max(1, ref_late):.2f}"
    )
    return late, ref_late


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="each loop window (default 30)")
    parser.add_argument("--jobs", type=int, default=5, help="jobs per backend for the latency (default 5)")
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray backend")
    args = parser.parse_args(argv)
    from jobs_helpers import index_dataset, write_tiny_dataset

    print(measure_reference().line())
    with tempfile.TemporaryDirectory(prefix="bench_jobs_data_") as tmp:
        data = Path(tmp)
        from jobs_helpers import DATASET

        index_dataset(data, write_tiny_dataset(data / "datasets" / DATASET, episodes=4, frames=14))
        local = _service(data)
        running, first = latency(local, args.jobs)
        print(f"local backend: submit -> running {_ms(running)}; submit -> first progress line {_ms(first)}")
        if not args.no_ray:
            from server.jobs.ray_head import LocalRayHead

            with LocalRayHead(num_cpus=1) as head:
                ray = _service(
                    data, backend="ray", ray_address=head.address, ray_token_file=head.temp_dir / "token"
                )
                running, first = latency(ray, args.jobs)
                ray.close()
            print(
                f"ray backend (loopback head, 1 CPU): submit -> submitted {_ms(running)}; "
                f"submit -> first progress line {_ms(first)}"
            )

        bare = report_loop("without a job", *loop_window(args.seconds))
        kind, params = training_job(local, data)
        job = local.submit(kind, params, "bench")
        # Measure while it trains: after its first progress line (lerobot-train first exports and
        # starts lerobot, about a minute here).
        def training() -> bool:
            now = local.get(job["id"])
            return now["progress"] is not None or now["state"] not in ("queued", "running")

        t_wait = time.monotonic()
        _wait(training, 900, 0.5)
        time.sleep(2.0)
        progress = local.get(job['id'])['progress']
        print(f"{kind} job trains after {time.monotonic() - t_wait:.0f} s: {progress}")
        with_job = report_loop(f"with a {kind} job", *loop_window(args.seconds))
        state = local.get(job["id"])
        local.cancel(job["id"])
        local.close()
        print(f"{kind} job during the window: {state['state']}, progress {state['progress']}")
        if bare[1] and with_job[1]:
            ratio = (with_job[0] / with_job[1]) / max(1e-9, bare[0] / bare[1])
            print(f"late-tick ratio (loop/pacer) with the job / without: {ratio:.2f} "
                  "(1.0: the job adds no late ticks beyond what the platform imposes)")
        else:
            print(f"the pacer had no late deadline in a window, so no ratio: loop late ticks {with_job[0]} "
                  f"with the job vs {bare[0]} without, in windows of {args.seconds:g} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
