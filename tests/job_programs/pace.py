"""A real small child program for the jobs tests: counts STEPS steps, one every PERIOD_S seconds.

Each step appends a progress record (the contract's shape) to RUN/progress.jsonl and rewrites a
checkpoint file (``checkpoint.json``: the last finished step), so ``--resume`` continues after the
last checkpoint. It starts a grandchild (``sleep``) and writes both pids to ``pids.json``, so a test
can check that cancelling ends the whole process tree. ``--fail-at N`` exits 1 with an error line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--period-s", type=float, required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--fail-at", type=int, default=-1)
    args = parser.parse_args()
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    grandchild = subprocess.Popen(["sleep", "300"])
    (run / "pids.json").write_text(json.dumps({"child": os.getpid(), "grandchild": grandchild.pid}))
    ckpt = run / "checkpoint.json"
    start = json.loads(ckpt.read_text())["step"] if args.resume and ckpt.exists() else 0
    print(f"pace: steps {start + 1}..{args.steps}", flush=True)
    t0 = time.monotonic()
    with (run / "progress.jsonl").open("a") as fh:
        for step in range(start + 1, args.steps + 1):
            time.sleep(args.period_s)
            if step == args.fail_at:
                print(f"pace: error: failing at step {step} as asked", file=sys.stderr, flush=True)
                grandchild.kill()
                return 1
            wall = time.monotonic() - t0
            fh.write(
                json.dumps(
                    {
                        "step": step,
                        "total_steps": args.steps,
                        "loss": 1.0 / step,
                        "seed": 0,
                        "eta_s": (args.steps - step) * args.period_s,
                        "wall_s": wall,
                    }
                )
                + "\n"
            )
            fh.flush()
            tmp = ckpt.with_suffix(".tmp")
            tmp.write_text(json.dumps({"step": step}))
            os.replace(tmp, ckpt)
    grandchild.kill()
    print("pace: done", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
