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
intervals (statsmodels ``proportion_confint(method="wilson")``), how many paired seeds changed label
against the default cell of the same mode, and the machine reference.

Episodes run in worker processes (``--workers``; tasks of ``--chunk`` seeds of one cell) and each
episode's result is cached under ``--cache`` keyed by a hash of ``controller/``'s sources and the
episode's full configuration, so a cut-short run resumes where it stopped and a changed simulator
never reuses stale results.

Usage: python benchmarks/sim_sensitivity.py [--episodes 20] [--workers 2] [--only PARAM] [--json OUT]
       [--cache DIR | --no-cache]
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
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
DEFAULT_CACHE = Path.home() / ".cache" / "reflex-station" / "sim_sensitivity"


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


def code_fingerprint() -> str:
    """Hash of the simulator's and controller's sources: a cached episode is reused only while the
    code that produced it is unchanged."""
    root = Path(__file__).resolve().parents[1] / "controller"
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def episode_key(fingerprint: str, cell: Cell, seed: int) -> str:
    """Cache key of one episode: the code and the full episode configuration (its repr)."""
    text = f"{fingerprint}|{_config(cell, seed)!r}"
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@dataclass(frozen=True, slots=True)
class Task:
    cell: Cell
    seeds: tuple[int, ...]
    fingerprint: str
    cache_dir: Path | None
    report_only: bool = False


def _worker_init(nice: int) -> None:
    if nice:
        os.nice(nice)  # once per worker process (os.nice is an increment)


def run_task(task: Task) -> list[dict[str, object]]:
    """Episodes of one cell (a chunk of its seeds): cached ones are read, the rest run and stored.
    The chunk shares one ``StationHardware`` (same results as without: docs/simulation.md)."""
    hardware = None
    out = []
    for seed in task.seeds:
        path = None
        if task.cache_dir is not None:
            path = task.cache_dir / f"{episode_key(task.fingerprint, task.cell, seed)}.json"
            if path.exists():
                try:
                    out.append(json.loads(path.read_text()) | {"cached": True})
                    continue
                except (OSError, ValueError):
                    pass  # a torn file from a killed run: run the episode again
        if task.report_only:
            continue
        cpu0, wall0 = time.process_time(), time.perf_counter()
        runner = EpisodeRunner(_config(task.cell, seed), hardware=hardware)
        result = runner.run()
        hardware = runner.hardware
        row = {"parameter": task.cell.parameter, "value": task.cell.value, "mode": task.cell.mode,
               "seed": seed, "label": result.outcome.label.value,
               "reasons": list(result.outcome.reasons),
               "cpu_s": round(time.process_time() - cpu0, 3),
               "wall_s": round(time.perf_counter() - wall0, 3),
               "sim_s": round(result.duration_s, 3)}
        if path is not None:
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps(row) + "\n")
            os.replace(tmp, path)  # atomic: a kill never leaves a half-written entry
        out.append(row | {"cached": False})
    return out


def _share(k: int, n: int) -> str:
    lo, hi = proportion_confint(k, n, alpha=0.05, method="wilson")
    return f"{k}/{n} ({100 * k / n:.0f} %, {100 * lo:.0f}–{100 * hi:.0f})"


def _tasks(cells: list[Cell], episodes: int, chunk: int, fingerprint: str,
           cache_dir: Path | None, report_only: bool = False) -> list[Task]:
    tasks = []
    for cell in cells:
        for start in range(0, episodes, chunk):
            seeds = tuple(range(start, min(episodes, start + chunk)))
            tasks.append(Task(cell, seeds, fingerprint, cache_dir, report_only))
    return tasks


def table(cells: list[Cell], rows: list[dict[str, object]]) -> list[str]:
    """The markdown table: outcome mix per cell with Wilson intervals, and per cell the paired seeds
    whose label differs from the default cell of the same mode."""
    by_cell: dict[tuple[str, float, str], dict[int, dict[str, object]]] = {}
    for row in rows:
        key = (str(row["parameter"]), float(row["value"]), str(row["mode"]))
        by_cell.setdefault(key, {})[int(row["seed"])] = row
    lines = ["| parameter | value | mode | stable (95 % Wilson) | loose | drop | differs from default |",
             "|---|---|---|---|---|---|---|"]
    for cell in cells:
        got = by_cell.get((cell.parameter, cell.value, cell.mode), {})
        n = len(got)
        if n == 0:
            continue
        counts = dict.fromkeys(LABELS, 0)
        for row in got.values():
            counts[str(row["label"])] += 1
        base = by_cell.get(("default", 0.0, cell.mode), {})
        if cell.parameter == "default":
            differs = "—"
        else:
            paired = [s for s in got if s in base]
            changed = sum(1 for s in paired if got[s]["label"] != base[s]["label"])
            differs = f"{changed}/{len(paired)}"
        value = "default" if cell.parameter == "default" else f"{cell.value:g}"
        lines.append(f"| {cell.parameter} | {value} | {cell.mode} | {_share(counts['stable'], n)} | "
                     f"{_share(counts['loose'], n)} | {_share(counts['drop'], n)} | {differs} |")
    return lines


def reasons(cells: list[Cell], rows: list[dict[str, object]]) -> list[str]:
    out = []
    for cell in cells:
        tally: dict[str, int] = {}
        for row in rows:
            if (row["parameter"], row["value"], row["mode"]) == (cell.parameter, cell.value, cell.mode):
                for reason in row["reasons"]:  # type: ignore[union-attr]
                    tally[str(reason)] = tally.get(str(reason), 0) + 1
        if tally:
            out.append(f"  {cell.parameter}={cell.value:g} {cell.mode}: {tally}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=20, help="episodes (seeds 0..N-1) per cell")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (1: in this process)")
    parser.add_argument("--chunk", type=int, default=5, help="seeds per task (share one hardware)")
    parser.add_argument("--json", type=Path, default=None, help="write every episode's row here")
    parser.add_argument("--only", default=None, help="sweep only this parameter (e.g. fn_gain)")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE,
                        help="per-episode result cache (resume a cut-short run; keyed by code and config)")
    parser.add_argument("--no-cache", action="store_true")
    parser.add_argument("--report-only", action="store_true",
                        help="run nothing: print the table of the cached episodes (cells may be short)")
    parser.add_argument("--nice", type=int, default=0, help="extra niceness of the worker processes")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.workers < 1 or args.chunk < 1:
        parser.error("--episodes, --workers and --chunk must be >= 1")
    if args.report_only and args.no_cache:
        parser.error("--report-only reads the cache: it cannot go with --no-cache")
    cells = [c for c in _cells() if args.only is None or c.parameter == args.only]
    if not cells:
        known = ", ".join(sorted({c.parameter for c in _cells()}))
        parser.error(f"unknown parameter {args.only!r} (known: {known})")
    cache_dir = None if args.no_cache else args.cache
    if cache_dir is not None:
        cache_dir.mkdir(parents=True, exist_ok=True)
    fingerprint = code_fingerprint()
    print(f"{dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC, {args.episodes} paired seeds per cell, "
          f"{len(cells)} cells, {args.workers} workers, code {fingerprint}, cache {cache_dir}")
    print(measure_reference().line(), flush=True)
    started = time.perf_counter()
    tasks = _tasks(cells, args.episodes, args.chunk, fingerprint, cache_dir, args.report_only)
    rows: list[dict[str, object]] = []

    def collect(done: list[dict[str, object]]) -> None:
        if not done:
            return
        rows.extend(done)
        ran = [r for r in done if not r["cached"]]
        first = done[0]
        print(f"  {first['parameter']}={first['value']:g} {first['mode']} seeds "
              f"{done[0]['seed']}..{done[-1]['seed']}: {[r['label'] for r in done]} "
              f"({len(ran)} run, {len(done) - len(ran)} cached; "
              f"{sum(float(r['cpu_s']) for r in ran):.1f} s CPU)", flush=True)
        if args.json is not None:
            args.json.write_text(json.dumps(rows, indent=1) + "\n")

    if args.workers == 1:
        for task in tasks:
            collect(run_task(task))
    else:
        with Pool(args.workers, initializer=_worker_init, initargs=(args.nice,)) as pool:
            for done in pool.imap_unordered(run_task, tasks, chunksize=1):
                collect(done)
    elapsed = time.perf_counter() - started
    print()
    print("\n".join(table(cells, rows)))
    print()
    print("loose / drop reasons:")
    print("\n".join(reasons(cells, rows)) or "  none")
    ran = [r for r in rows if not r["cached"]]
    cpu = sum(float(r["cpu_s"]) for r in ran)
    sim = sum(float(r["sim_s"]) for r in ran)
    print(f"{len(rows)} episodes ({len(ran)} run, {len(rows) - len(ran)} from the cache); "
          f"episode CPU {cpu:.0f} s for {sim:.0f} s simulated; total wall time {elapsed:.0f} s")
    print(measure_reference().line())
    return 0


if __name__ == "__main__":
    sys.exit(main())
