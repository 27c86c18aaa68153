"""Acceptance numbers of the simulated station (issue: "The simulated station and the hardware
interfaces"), computed, not asserted — the fast pytest versions live in tests/test_sim_episode.py.

* reflex mode, nominal plastic cup, 50 seeded episodes: share stable (target >= 95 %) and the number
  with irreversible deformation (target 0);
* manual mode, default human model, 100 seeded episodes: the outcome mix (target: stable between 30 %
  and 70 %, the rest loose / drop / deformed) and how much of the contact-qualified time the stable
  episodes spend near the reflex's stable-hold level (teacher band 2.41 ± 0.7 on F_n,min), against the
  reflex episodes;
* optional extra conditions (``--extra N``): paper cup (OOD) and the Experiment 3 stick push, both
  modes, N episodes each.

The RGB cameras are not read here (``render_images=False``): they are rendered lazily and nothing in
the physics, the tactile pipeline or the controller depends on them, so the outcomes are identical;
the tactile images are always rendered and processed. benchmarks/bench_sim.py measures speed with all
four streams.

Usage: python benchmarks/acceptance_sim.py [--reflex 50] [--manual 100] [--extra 0] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.collect import summarize
from controller.sim.episode import EpisodeConfig, EpisodeResult, EpisodeRunner
from controller.types import ControlMode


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
        f"{name}: stable {c['stable']}/{n} ({100 * c['stable'] / n:.0f} %), loose {c['loose']}, "
        f"drop {c['drop']}, "
        f"irreversible deformation {summary['irreversible_deformation']}, visible dent "
        f"{summary['visible_deformation']}, retained {summary['retained']}/{n}"
    )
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
    parser.add_argument("--reflex", type=int, default=50)
    parser.add_argument("--manual", type=int, default=100)
    parser.add_argument("--extra", type=int, default=0, help="episodes per extra condition (paper cup, push)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    started = time.perf_counter()
    hardware = None
    out: dict[str, object] = {}
    reflex, hardware = run_many(ControlMode.REFLEX, args.reflex, args.seed, hardware)
    manual, hardware = run_many(ControlMode.MANUAL, args.manual, args.seed, hardware)
    print()
    out["reflex_nominal"] = report("reflex, nominal", reflex)
    out["manual_nominal"] = report("manual, nominal", manual)
    n_reflex = len(reflex)
    stable_share = sum(r.outcome.label.value == "stable" for r in reflex) / n_reflex if n_reflex else 0.0
    deformed = sum(r.outcome.deformed for r in reflex)
    manual_stable = sum(r.outcome.label.value == "stable" for r in manual) / len(manual) if manual else 0.0
    rs = out["reflex_nominal"]["near_teacher_stable"]["mean_near_fraction_of_cq"]  # type: ignore[index]
    ms = out["manual_nominal"]["near_teacher_stable"]["mean_near_fraction_of_cq"]  # type: ignore[index]
    checks = {
        "reflex_stable_ge_95pct": stable_share >= 0.95,
        "reflex_zero_irreversible": deformed == 0,
        "manual_stable_30_to_70pct": 0.30 <= manual_stable <= 0.70,
        "manual_stable_less_near_teacher": (rs is not None and ms is not None and ms < 0.75 * rs),
    }
    out["checks"] = checks
    if args.extra > 0:
        print()
        for mode in (ControlMode.REFLEX, ControlMode.MANUAL):
            paper, hardware = run_many(mode, args.extra, args.seed + 1000, hardware, "paper_cup")
            out[f"{mode.value}_paper_cup"] = report(f"{mode.value}, paper cup (OOD)", paper)
            pushed, hardware = run_many(mode, args.extra, args.seed + 2000, hardware, disturbance=True)
            out[f"{mode.value}_disturbance"] = report(f"{mode.value}, lateral push (Exp. 3)", pushed)
    print()
    for name, ok in checks.items():
        print(f"  [{'ok' if ok else 'MISS'}] {name}")
    print(f"total wall time {time.perf_counter() - started:.0f} s")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
