"""How the simulated station's outcome mix moves with the parameters nobody can source exactly.

One parameter at a time is moved off its default, the rest stay at the defaults; every cell runs the
same seeds (0..N-1), so cells are paired comparisons of the same scenes. Swept (issue 14):

* the manual-mode button step (1, 1.5, 2, 3 mm; manual mode only: the reflex does not use it);
* the cup's wall stiffness k0 (80, 110, 150 N/m);
* the F_n gain: the tactile renderer's indentation-to-image gain ``indent_depth_per_n`` (× 0.5,
  × 1, × 1.5; the mechanics are not changed, only what the sensor shows per newton);
* the gel's shear stiffness (200, 400, 800 N/m per patch);
* the slip floor ``slip_min_change_px`` of the tactile pipeline (0.15, 0.3, 0.6 px);
* the gel's normal stiffness in series with the wall (417 N/m, the renderer's dimple; 1500 N/m, a
  bonded-layer estimate: docs/simulation.md).

For each cell and mode it prints the share of stable / loose / drop episodes with 95 % Wilson
intervals (statsmodels ``proportion_confint(method="wilson")``) and the machine reference.

Usage: python benchmarks/sim_sensitivity.py [--episodes 8] [--workers 2] [--only PARAM] [--json OUT]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import time
from dataclasses import dataclass, replace
from multiprocessing import Pool
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from statsmodels.stats.proportion import proportion_confint

from benchmarks.machine_reference import measure_reference
from controller.reflex import ReflexConfig
from controller.sim.cup import PLASTIC_CUP
from controller.sim.episode import EpisodeConfig, EpisodeRunner
from controller.station_config import StationConfig
from controller.tactile import TactileConfig
from controller.types import ControlMode

LABELS = ("stable", "loose", "drop")


@dataclass(frozen=True, slots=True)
class Cell:
    parameter: str
    value: float
    mode: str


def _cells() -> list[Cell]:
    cells = [Cell("default", 0.0, m) for m in ("reflex", "manual")]
    cells += [Cell("manual_step_mm", v, "manual") for v in (1.0, 1.5, 3.0)]
    sweeps = {
        "wall_stiffness_n_per_m": (80.0, 150.0),
        "fn_gain": (0.5, 1.5),
        "gel_shear_n_per_m": (200.0, 800.0),
        "slip_floor_px": (0.15, 0.6),
        "gel_normal_n_per_m": (1500.0,),
    }
    for name, values in sweeps.items():
        cells += [Cell(name, v, m) for v in values for m in ("reflex", "manual")]
    return cells


def _config(cell: Cell, seed: int) -> EpisodeConfig:
    station = StationConfig()
    reflex = ReflexConfig()
    tactile = TactileConfig()
    cup = None
    p, v = cell.parameter, cell.value
    if p == "manual_step_mm":
        reflex = replace(reflex, manual_step_mm=v)
    elif p == "wall_stiffness_n_per_m":
        cup = replace(PLASTIC_CUP, stiffness_n_per_m=v)
    elif p == "fn_gain":
        sim = station.sim

        def scaled(sensor):
            r = sensor.renderer
            return replace(sensor, renderer=replace(r, indent_depth_per_n=r.indent_depth_per_n * v))

        station = replace(station, sim=replace(sim, tactile_left=scaled(sim.tactile_left),
                                               tactile_right=scaled(sim.tactile_right)))
    elif p == "gel_shear_n_per_m":
        world = station.sim.world
        station = replace(station, sim=replace(station.sim, world=replace(
            world, pad=replace(world.pad, shear_stiffness_n_per_m=v))))
    elif p == "slip_floor_px":
        tactile = replace(tactile, slip_min_change_px=v)
    elif p == "gel_normal_n_per_m":
        world = station.sim.world
        station = replace(station, sim=replace(station.sim, world=replace(
            world, pad=replace(world.pad, normal_stiffness_n_per_m=v))))
    return EpisodeConfig(mode=ControlMode(cell.mode), seed=seed, station=station, reflex=reflex,
                         tactile=tactile, cup=cup, render_images=False)


def run_cell(args: tuple[Cell, int]) -> dict[str, object]:
    cell, episodes = args
    os.nice(5)
    hardware = None
    counts = dict.fromkeys(LABELS, 0)
    reasons: dict[str, int] = {}
    started = time.perf_counter()
    for seed in range(episodes):
        runner = EpisodeRunner(_config(cell, seed), hardware=hardware)
        result = runner.run()
        hardware = runner.hardware
        counts[result.outcome.label.value] += 1
        for reason in result.outcome.reasons:
            reasons[reason] = reasons.get(reason, 0) + 1
    return {"parameter": cell.parameter, "value": cell.value, "mode": cell.mode, "episodes": episodes,
            "counts": counts, "reasons": reasons, "wall_s": round(time.perf_counter() - started, 1)}


def _share(k: int, n: int) -> str:
    lo, hi = proportion_confint(k, n, alpha=0.05, method="wilson")
    return f"{k}/{n} ({100 * k / n:.0f} %, {100 * lo:.0f}–{100 * hi:.0f})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=8, help="episodes (seeds 0..N-1) per cell")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--only", default=None, help="sweep only this parameter (e.g. fn_gain)")
    args = parser.parse_args(argv)
    print(f"{dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC, {args.episodes} paired seeds per cell")
    print(measure_reference().line(), flush=True)
    started = time.perf_counter()
    cells = [c for c in _cells() if args.only is None or c.parameter == args.only]
    rows = []
    print("| parameter | value | mode | stable (95 % Wilson) | loose | drop |")
    print("|---|---|---|---|---|---|", flush=True)
    with Pool(args.workers) as pool:
        # Each row is printed as its cell finishes (in order), so a cut-short run still reports.
        for row in pool.imap(run_cell, [(c, args.episodes) for c in cells], chunksize=1):
            rows.append(row)
            c, n = row["counts"], row["episodes"]
            value = "default" if row["parameter"] == "default" else f"{row['value']:g}"
            print(f"| {row['parameter']} | {value} | {row['mode']} | {_share(c['stable'], n)} | "
                  f"{_share(c['loose'], n)} | {_share(c['drop'], n)} |", flush=True)
            if args.json is not None:
                args.json.write_text(json.dumps(rows, indent=2) + "\n")
    print()
    for row in rows:
        print(f"  {row['parameter']}={row['value']:g} {row['mode']}: reasons {row['reasons']} "
              f"({row['wall_s']} s)")
    print(measure_reference().line())
    print(f"total wall time {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
