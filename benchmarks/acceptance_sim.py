"""Observed outcome mix of the simulated station — observations, not targets (issue 14): nothing in
the simulator is tuned toward them, and no run passes or fails on them.

* reflex and manual mode on the same seeds (paired scenes, ``controller.sim.seeds``), nominal plastic
  cup: the stable / loose / drop mix with 95 % Wilson intervals, irreversible deformation and visible
  dents, how much of the contact-qualified time the stable episodes spend near the reflex's
  stable-hold level (teacher band 2.41 ± 0.7 on F_n,min), and the paired discordant seeds;
* optional extra conditions (``--extra N``): paper cup (OOD) and the Experiment 3 stick push, both
  modes, N episodes each (paired too).

The paper's figures printed beside them are of *trained policies* evaluated on the real robot (App.
"Contact-screened manual data"); the simulator's are of *collection* by the reflex and by the human
model. They are context, not a target.

The RGB cameras are not read here (``render_images=False``): they are rendered lazily and nothing in
the physics, the tactile pipeline or the controller depends on them, so the outcomes are identical;
the tactile images are always rendered and processed. benchmarks/bench_sim.py measures speed with all
four streams.

Usage: python benchmarks/acceptance_sim.py [--episodes 50] [--extra 0] [--seed 0] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from statsmodels.stats.proportion import proportion_confint

from benchmarks.machine_reference import measure_reference
from controller.sim.episode import EpisodeConfig, EpisodeResult, EpisodeRunner
from controller.types import ControlMode
from server.commands.collect import summarize


def run_many(
    mode: ControlMode,
    count: int,
    seed0: int,
    hardware,
    object_name: str = "plastic_cup",
    disturbance: bool = False,
) -> tuple[list[EpisodeResult], object]:
    results = []
    for i in range(count):
        runner = EpisodeRunner(
            EpisodeConfig(
                mode=mode,
                seed=seed0 + i,
                object_name=object_name,
                disturbance=disturbance,
                render_images=False,
            ),
            hardware=hardware,
        )
        results.append(runner.run())
        hardware = runner.hardware
        if (i + 1) % 10 == 0:
            print(
                f"  {mode.value} {object_name}{' +push' if disturbance else ''}: {i + 1}/{count}", flush=True
            )
    return results, hardware


def _near_stats(results: list[EpisodeResult]) -> dict[str, float | None]:
    if not results:
        return {
            "mean_near_fraction_of_cq": None,
            "median_near_fraction_of_cq": None,
            "mean_near_time_s": None,
            "share_with_10_frame_run": None,
        }
    fractions = [r.regime.near_fraction_of_cq for r in results]
    return {
        "mean_near_fraction_of_cq": round(statistics.fmean(fractions), 4),
        "median_near_fraction_of_cq": round(statistics.median(fractions), 4),
        "mean_near_time_s": round(statistics.fmean(r.regime.near_time_s for r in results), 3),
        "share_with_10_frame_run": round(sum(r.regime.has_run(10) for r in results) / len(results), 4),
    }


def _wilson(k: int, n: int) -> str:
    lo, hi = proportion_confint(k, n, alpha=0.05, method="wilson")
    return f"{k}/{n} ({100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}])"


def _paired(reflex: list[EpisodeResult], manual: list[EpisodeResult]) -> dict[str, int]:
    """Seeds where exactly one mode was stable (the discordant pairs of a paired comparison)."""
    by_seed = {r.seed: r for r in manual}
    pairs = [(r, by_seed[r.seed]) for r in reflex if r.seed in by_seed]
    stable = [(a.outcome.label.value == "stable", b.outcome.label.value == "stable") for a, b in pairs]
    only_reflex = sum(a and not b for a, b in stable)
    only_manual = sum(b and not a for a, b in stable)
    print(f"  paired seeds: {len(pairs)}; stable only with the reflex {only_reflex}, "
          f"only manual {only_manual}")
    return {"pairs": len(pairs), "stable_only_reflex": only_reflex, "stable_only_manual": only_manual}


def report(name: str, results: list[EpisodeResult]) -> dict[str, object]:
    summary = summarize(results)
    stable = [r for r in results if r.outcome.label.value == "stable"]
    reasons: dict[str, int] = {}
    for r in results:
        for reason in r.outcome.reasons:
            reasons[reason] = reasons.get(reason, 0) + 1
    block = {
        "summary": summary,
        "near_teacher_all": _near_stats(results),
        "near_teacher_stable": _near_stats(stable),
        "reasons": dict(sorted(reasons.items())),
        "max_force_n_median": round(statistics.median(r.outcome.max_force_n for r in results), 4),
    }
    c = summary["counts"]
    n = summary["episodes"]
    print(
        f"{name}: stable {_wilson(c['stable'], n)}, loose {_wilson(c['loose'], n)}, "
        f"drop {_wilson(c['drop'], n)}; "
        f"irreversible deformation {summary['irreversible_deformation']}, visible dent "
        f"{summary['visible_deformation']}, retained {summary['retained']}/{n}"
    )
    block["wilson_95"] = {
        label: [round(v, 4) for v in proportion_confint(c[label], n, alpha=0.05, method="wilson")]
        for label in ("stable", "loose", "drop")
    }
    ns = block["near_teacher_stable"]
    if ns["mean_near_fraction_of_cq"] is not None:
        print(
            f"  stable episodes: CQ frames near teacher {100 * ns['mean_near_fraction_of_cq']:.1f} % (mean), "
            f"{ns['mean_near_time_s']:.2f} s near the band, >=10-frame run in "
            f"{100 * ns['share_with_10_frame_run']:.0f} %"
        )
    print(f"  reasons: {block['reasons']}")
    return block


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=50, help="paired seeds per mode")
    parser.add_argument("--extra", type=int, default=0, help="episodes per extra condition (paper cup, push)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    reference = measure_reference()
    print(reference.line(), flush=True)
    started = time.perf_counter()
    hardware = None
    out: dict[str, object] = {"machine_reference": reference.as_dict()}
    reflex, hardware = run_many(ControlMode.REFLEX, args.episodes, args.seed, hardware)
    manual, hardware = run_many(ControlMode.MANUAL, args.episodes, args.seed, hardware)
    print()
    out["reflex_nominal"] = report("reflex, nominal", reflex)
    out["manual_nominal"] = report("manual, nominal", manual)
    out["paired_nominal"] = _paired(reflex, manual)
    print(
        "  paper, for context (trained ACT policies on the real robot, App. contact-screened table): "
        "reflex-data 19/20 stable, CQ near teacher 68.7 %; manual-data 6/20, 24.6 %"
    )
    if args.extra > 0:
        print()
        for condition, kwargs, offset in (("paper cup (OOD)", {"object_name": "paper_cup"}, 1000),
                                          ("lateral push (Exp. 3)", {"disturbance": True}, 2000)):
            runs = {}
            for mode in (ControlMode.REFLEX, ControlMode.MANUAL):
                runs[mode], hardware = run_many(mode, args.extra, args.seed + offset, hardware, **kwargs)
                key = f"{mode.value}_{'paper_cup' if 'object_name' in kwargs else 'disturbance'}"
                out[key] = report(f"{mode.value}, {condition}", runs[mode])
            _paired(runs[ControlMode.REFLEX], runs[ControlMode.MANUAL])
    print()
    print(measure_reference().line())
    print(f"total wall time {time.perf_counter() - started:.0f} s")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
