"""Wall time of each step of the experiment plan (issue: the paper's experiments end to end).

Runs a plan with ``experiment.runner.Experiment`` (the same code as ``reflex-station experiment``)
into ``--out`` (resumable: a rerun reports the steps already done from their records) and prints the
wall time of every step, the plan's unit counts, and the machine reference measured before and after
the run (this VM's speed varies several-fold from day to day; compare figures only within one run).

    python benchmarks/bench_experiment.py --plan quick                 # the --quick plan, minutes
    python benchmarks/bench_experiment.py --plan default --out DIR     # the paper's plan (hours)
    python benchmarks/bench_experiment.py --plan default --scale 0.1   # every count × 0.1, extrapolated

``--scale F`` runs the default plan with every count scaled by F (episodes, pool sizes, training
steps, trials; at least 2 where the plan needs 2) and prints each step's measured wall time beside a
linear extrapolation to the full plan (measured / F for collect, train and evaluate; label, pools and
report as measured). Fixed start-up costs (process start, torch import, the frame cache) are scaled
up with the rest, so the extrapolation overestimates; it is an estimate, printed as one, never a
measurement of the full plan. The target (one seed per row, ``cpu`` preset, this 2-core machine) is
the whole default plan in under 2.5 hours.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine_reference import measure_reference
from experiment.plan import ExperimentPlan, default_plan, load_plan, quick_plan
from experiment.runner import STEPS, Experiment

TARGET_S = 2.5 * 3600
SCALED_STEPS = ("collect", "train", "evaluate")


def scaled(plan: ExperimentPlan, factor: float) -> ExperimentPlan:
    def n(value: int, least: int = 2) -> int:
        return max(least, round(value * factor))

    c, p, t, e = plan.collect, plan.pools, plan.train, plan.evaluate
    manual = n(c.manual_episodes)
    return replace(
        plan, name=f"{plan.name}×{factor:g}",
        collect=replace(c, reflex_episodes=n(c.reflex_episodes), manual_episodes=manual),
        pools=replace(p, visual_n=min(manual, n(p.visual_n)), contact_n=min(manual, n(p.contact_n))),
        train=replace(t, steps=n(t.steps, 1)),
        evaluate=replace(e, trials=n(e.trials, 1)),
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plan", default="quick", help="quick, default, or a plan TOML file")
    ap.add_argument("--scale", type=float, default=None, help="scale every count of the plan by this")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: a temporary one)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    plan = {"quick": quick_plan, "default": default_plan}.get(args.plan, lambda: load_plan(args.plan))()
    if args.scale is not None:
        if not 0 < args.scale <= 1:
            ap.error("--scale must be in (0, 1]")
        plan = scaled(plan, args.scale)
    plan.validate()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-experiment-"))
    before = measure_reference()
    print(f"plan {plan.name}: {plan.collect.reflex_episodes} reflex + {plan.collect.manual_episodes} manual "
          f"demos, {len(plan.train.variants)} variants × {len(plan.train.seeds)} seeds × {plan.train.steps} "
          f"steps ({plan.train.preset}, batch {plan.train.batch}), {plan.evaluate.trials} trials × "
          f"{len(plan.evaluate.conditions)} conditions × {len(plan.evaluate.arbiter)} gripper modes, "
          f"{plan.workers} workers → {out}")
    print(f"before: {before.line()}")
    log = io.StringIO()
    t0 = time.monotonic()
    experiment = Experiment(plan, out, stream=log)
    experiment.run_all()
    wall = time.monotonic() - t0
    after = measure_reference()
    rows = {step: float((experiment.record(step) or {}).get("wall_s", math.nan)) for step in STEPS}
    print(f"after:  {after.line()}")
    print(f"{'step':<10}{'wall s':>10}" + (f"{'full plan, extrapolated s':>28}" if args.scale else ""))
    estimate = 0.0
    for step, seconds in rows.items():
        line = f"{step:<10}{seconds:>10.1f}"
        if args.scale:
            full = seconds / args.scale if step in SCALED_STEPS else seconds
            estimate += full
            line += f"{full:>28.0f}"
        print(line)
    print(f"{'total':<10}{sum(rows.values()):>10.1f}   (this process: {wall:.1f} s; steps done earlier "
          "are reported from their records)")
    figures = {"plan": plan.name, "out": str(out), "steps_wall_s": rows, "total_wall_s": sum(rows.values()),
               "machine_reference_before": before.as_dict(), "machine_reference_after": after.as_dict()}
    if args.scale:
        verdict = "under" if estimate < TARGET_S else "over"
        print(f"full default plan, linear extrapolation from ×{args.scale:g}: {estimate / 3600:.2f} h "
              f"({verdict} the 2.5 h target; an estimate that scales start-up costs too)")
        figures |= {"scale": args.scale, "extrapolated_full_s": estimate}
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
