"""``reflex-station collect``: scripted episodes in the simulated station, faster than real time.

    reflex-station collect --mode reflex|manual --episodes N --seed S \\
        [--object plastic_cup|paper_cup] [--disturbance] [--out DIR]

Episode i runs with seed ``S + i`` (so any single episode can be re-run alone). For each episode a
line of the outcome table is printed as soon as it finishes; a summary follows. With ``--out DIR`` (a
station data directory, the same layout ``reflex-station serve --data-dir`` uses) every episode is
recorded into the LeRobot v3.0 dataset ``DIR/datasets/NAME`` (``--dataset``, appended across runs)
and indexed in ``DIR/index.sqlite`` (``--db``), and the per-episode results are appended to
``DIR/episodes.csv`` (one row per episode, tagged with the run's id) and ``DIR/summary.json`` (one
entry per run plus the totals over every run in the folder): like the dataset, an earlier run's
results are never overwritten. The outcome is the simulator's suggested label
(``controller.sim.outcome``); it is stored as a suggestion, humans still label.

Recording: ``collect_episodes(..., recorder=...)`` hands every episode's ``FrameRecord`` stream (30 Hz:
follower state, realized action, leader command, four images, tactile metrics, controller state) to a
recorder, which is where a dataset writer plugs in.

Argument errors (non-positive episode count, negative seed, unknown mode or object, an ``--out`` that
cannot be written) print one line on stderr and exit with status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol, TextIO

from controller.cli_types import positive_int as _positive_int
from controller.cli_types import seed as _seed

COMMAND = "collect"
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2

MODES = ("reflex", "manual")


class EpisodeSink(Protocol):
    """Receives one episode's frames (a dataset writer); ``close`` gets the episode's result."""

    def __call__(self, record: Any) -> None: ...

    def close(self, result: Any) -> None: ...


@dataclass(frozen=True, slots=True)
class CollectOptions:
    mode: str
    episodes: int
    seed: int
    object_name: str
    disturbance: bool
    out: Path | None
    dataset: str | None = None
    db: str | None = None
    tactile_video: bool = True
    render_process: bool = True
    """Draw the images in a second process (``controller.sim.render_process``) when the machine has
    two or more cores: same frames, less wall time."""

    @property
    def dataset_name(self) -> str:
        if self.dataset:
            return self.dataset
        return f"sim_{self.mode}_{self.object_name}" + ("_disturbance" if self.disturbance else "")


def _objects() -> tuple[str, ...]:
    from controller.sim.cup import CUPS

    return tuple(sorted(CUPS))




def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--mode",
        required=True,
        choices=MODES,
        help="reflex: the tactile reflex owns the gripper; manual: a simulated human "
        "presses the gripper buttons",
    )
    parser.add_argument("--episodes", type=_positive_int, default=1, help="number of episodes (>= 1)")
    parser.add_argument("--seed", type=_seed, default=0, help="seed of the first episode (episode i: seed+i)")
    parser.add_argument(
        "--object",
        dest="object_name",
        default="plastic_cup",
        choices=_objects(),
        help="plastic_cup (nominal, ID) or paper_cup (unseen, OOD)",
    )
    parser.add_argument(
        "--disturbance",
        action="store_true",
        help="randomized lateral stick push once place begins (Experiment 3)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="station data directory: the dataset goes to DIR/datasets/NAME, the index to "
        "DIR/index.sqlite, the outcome table to DIR/episodes.csv and DIR/summary.json",
    )
    parser.add_argument(
        "--dataset",
        type=_dataset_name,
        default=None,
        help="dataset name under DIR/datasets (default sim_<mode>_<object>[_disturbance]); "
        "an existing dataset is appended to",
    )
    parser.add_argument(
        "--db", default=None, metavar="URL", help="index database URL (default sqlite:///DIR/index.sqlite)"
    )
    parser.add_argument(
        "--no-render-process",
        dest="render_process",
        action="store_false",
        help="draw the images in this process instead of a second one (same frames, slower on 2+ cores)",
    )
    parser.add_argument(
        "--no-tactile-video",
        dest="tactile_video",
        action="store_false",
        help="do not record the two tactile image streams (metrics are still recorded)",
    )


def _dataset_name(text: str) -> str:
    if not text or not all(c.isalnum() or c in "_-." for c in text) or text.startswith("."):
        raise argparse.ArgumentTypeError(f"must be letters, digits, '_', '-' or '.', got {text!r}")
    return text


def _check_out(out: Path | None) -> str | None:
    """Why ``out`` cannot be used as the output directory, or None. Creates it and writes a probe
    file, because only trying tells (permission bits do not stop root, read-only mounts do)."""
    if out is None:
        return None
    if out.exists() and not out.is_dir():
        return f"--out {out} exists and is not a directory"
    probe = out / ".collect-write-test"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        return f"--out {out} is not writable: {exc.strerror or exc}"
    return None


_RUN_COLUMNS = ("run_id", "mode", "object", "disturbance", "dataset", "episode_index")
"""Which run and dataset episode a row belongs to (rows of several runs share one file)."""

_COLUMNS = (
    "seed",
    "label",
    "reasons",
    "deformed",
    "dent_visible",
    "max_force_n",
    "max_slide_mm",
    "max_tilt_deg",
    "near_fraction_of_cq",
    "longest_near_run",
    "duration_s",
    "wall_s",
    "speed_factor",
)


def _row(result: Any) -> dict[str, Any]:
    d = result.as_dict()
    return {key: (";".join(d[key]) if key == "reasons" else d[key]) for key in _COLUMNS}


def _print_header(stream: TextIO) -> None:
    print(
        f"{'ep':>3} {'seed':>6} {'label':<7} {'maxF N':>7} {'slide':>6} {'tilt':>6} {'deform':<6} "
        f"{'near%':>6} {'x RT':>6}  reasons",
        file=stream,
    )


def _print_row(index: int, result: Any, stream: TextIO) -> None:
    o, g = result.outcome, result.regime
    deform = "irrev" if o.deformed else ("dent" if o.dent_visible else "-")
    print(
        f"{index:>3} {result.seed:>6} {o.label.value:<7} {o.max_force_n:>7.3f} {o.max_slide_mm:>6.1f} "
        f"{o.max_tilt_deg:>6.1f} {deform:<6} {100 * g.near_fraction_of_cq:>6.1f} "
        f"{result.speed_factor:>6.1f}  "
        f"{','.join(o.reasons) or '-'}",
        file=stream,
        flush=True,
    )


def summarize(results: Sequence[Any]) -> dict[str, Any]:
    n = len(results)
    counts = {
        label: sum(1 for r in results if r.outcome.label.value == label)
        for label in ("stable", "loose", "drop")
    }
    sim_s = sum(r.duration_s for r in results)
    wall_s = sum(r.wall_s for r in results)
    stable = [r for r in results if r.outcome.label.value == "stable"]
    return {
        "episodes": n,
        "counts": counts,
        "rates": {k: (v / n if n else 0.0) for k, v in counts.items()},
        "irreversible_deformation": sum(1 for r in results if r.outcome.deformed),
        "visible_deformation": sum(1 for r in results if r.outcome.dent_visible),
        "retained": sum(1 for r in results if r.outcome.label.value != "drop"),
        "mean_near_fraction_of_cq": sum(r.regime.near_fraction_of_cq for r in results) / n if n else 0.0,
        "mean_near_fraction_of_cq_stable": (
            sum(r.regime.near_fraction_of_cq for r in stable) / len(stable) if stable else None
        ),
        "episodes_with_10_frame_near_run": sum(1 for r in results if r.regime.has_run(10)),
        "simulated_s": round(sim_s, 3),
        "wall_s": round(wall_s, 3),
        "speed_factor": round(sim_s / wall_s, 2) if wall_s > 0 else None,
    }


def collect_episodes(
    options: CollectOptions,
    stream: TextIO | None = None,
    recorder: Callable[[int, Any], EpisodeSink | None] | None = None,
    step_log_for: Callable[[int], Path | None] | None = None,
) -> list[Any]:
    """Run the episodes, printing the table to ``stream``; ``recorder(index, runner)`` may return a
    sink that receives each frame of that episode; ``step_log_for(index)`` names the CSV step log of
    that episode's control loop."""
    from controller.sim.episode import EpisodeConfig, EpisodeRunner
    from controller.types import ControlMode

    stream = stream or sys.stdout
    mode = ControlMode(options.mode)
    print(
        f"collect: {options.episodes} {options.mode} episode(s), object {options.object_name}, "
        f"disturbance {'on' if options.disturbance else 'off'}, seeds {options.seed}.."
        f"{options.seed + options.episodes - 1}",
        file=stream,
    )
    _print_header(stream)
    results = []
    hardware = None
    with contextlib.ExitStack() as stack:
        renderer = None
        if options.render_process and (os.cpu_count() or 1) >= 2:
            from controller.sim.render_process import RenderProcess
            from controller.station_config import StationConfig

            renderer = stack.enter_context(RenderProcess(StationConfig()))
            renderer.prepare(options.object_name)  # builds while this process calibrates
        for i in range(options.episodes):
            config = EpisodeConfig(
                mode=mode, seed=options.seed + i, object_name=options.object_name,
                disturbance=options.disturbance,
                step_log_path=step_log_for(i) if step_log_for is not None else None,
            )
            runner = EpisodeRunner(config, hardware=hardware, renderer=renderer)
            sink = recorder(i, runner) if recorder is not None else None
            result = runner.run(sink)
            if sink is not None:
                sink.close(result)
            hardware = runner.hardware
            results.append(result)
            _print_row(i, result, stream)
    summary = summarize(results)
    counts = summary["counts"]
    print(
        f"summary: stable {counts['stable']}/{len(results)}, loose {counts['loose']}, drop {counts['drop']}, "
        f"deformation: visible dent {summary['visible_deformation']}, "
        f"irreversible {summary['irreversible_deformation']}, "
        f"speed {summary['speed_factor']}x real time",
        file=stream,
    )
    return results


def new_run_id() -> str:
    """UTC time to the microsecond: sorts like the runs and never repeats within one folder."""
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")


def write_outputs(
    out: Path,
    options: CollectOptions,
    results: Sequence[Any],
    run_id: str | None = None,
    episode_indices: Sequence[int] | None = None,
) -> None:
    """Append this run's rows to ``episodes.csv`` and its entry to ``summary.json`` (atomically)."""
    out.mkdir(parents=True, exist_ok=True)
    run_id = run_id or new_run_id()
    indices = list(episode_indices) if episode_indices is not None else [None] * len(results)
    csv_path = out / "episodes.csv"
    fields = [*_RUN_COLUMNS, *_COLUMNS]
    if csv_path.exists() and csv_path.stat().st_size > 0:
        with csv_path.open(newline="") as fh:
            header = next(csv.reader(fh), [])
        if header != fields:  # an older layout: keep it as it is, start the current one beside it
            csv_path.rename(out / f"episodes.before-{run_id}.csv")
    new_file = not csv_path.exists()
    with csv_path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        if new_file:
            writer.writeheader()
        for result, index in zip(results, indices, strict=True):
            writer.writerow({
                "run_id": run_id, "mode": options.mode, "object": options.object_name,
                "disturbance": options.disturbance,
                "dataset": options.dataset_name if index is not None else "",
                "episode_index": "" if index is None else index,
                **_row(result),
            })
        fh.flush()
        os.fsync(fh.fileno())
    run = {
        "run_id": run_id,
        "command": {
            "mode": options.mode,
            "episodes": options.episodes,
            "seed": options.seed,
            "object": options.object_name,
            "disturbance": options.disturbance,
        },
        "summary": summarize(results),
        "episodes": [
            {**r.as_dict(), "episode_index": index} for r, index in zip(results, indices, strict=True)
        ],
    }
    summary_path = out / "summary.json"
    runs = [*_earlier_runs(summary_path), run]
    payload = {
        "runs": runs,
        "total": _totals(runs),
        "note": "labels are the simulator's suggestion (controller.sim.outcome); humans still label; "
        "visible_deformation counts episodes with a visible dent (elastic or not), "
        "irreversible_deformation those whose dent stays",
    }
    tmp = summary_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    os.replace(tmp, summary_path)


def _earlier_runs(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):  # unreadable: keep its bytes beside the new file, never lose them
        path.rename(path.with_name(f"summary.unreadable-{new_run_id()}.json"))
        return []
    if isinstance(old, dict) and isinstance(old.get("runs"), list):
        return old["runs"]
    if isinstance(old, dict) and "summary" in old:  # the one-run layout of earlier versions
        return [{"run_id": None, **{k: v for k, v in old.items() if k != "note"}}]
    return []


def _totals(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    summaries = [r.get("summary") or {} for r in runs]
    counts = {
        c: sum((s.get("counts") or {}).get(c, 0) for s in summaries) for c in ("stable", "loose", "drop")
    }
    return {
        "runs": len(runs),
        "episodes": sum(s.get("episodes", 0) for s in summaries),
        "counts": counts,
        "irreversible_deformation": sum(s.get("irreversible_deformation", 0) for s in summaries),
        "visible_deformation": sum(s.get("visible_deformation", 0) for s in summaries),
    }


class DatasetSink:
    """Adapter from one episode's ``FrameRecord`` stream to ``storage.episode_recorder``."""

    def __init__(self, recorder: Any, runner: Any, options: CollectOptions) -> None:
        from controller.config_loader import to_mapping

        self._recorder = recorder
        cfg = runner.config
        ood = cfg.object_name != "plastic_cup"
        condition = "disturbance" if cfg.disturbance else ("ood" if ood else "id")
        self.episode_index = recorder.start(
            TASKS.get(cfg.object_name, f"pick up the {cfg.object_name} and place it"),
            cfg.mode.value,
            operator=f"scripted-{cfg.mode.value}",
            object_name=cfg.object_name,
            condition=condition,
            seed=cfg.seed,
            station_config=to_mapping(runner.station.config),
        )

    def __call__(self, record: Any) -> None:
        self._recorder.add(record)

    def close(self, result: Any) -> None:
        outcome = result.outcome
        from storage.steplogs import episode_log_name

        self._recorder.save(
            {"suggested_outcome": outcome.label.value, "suggested_deformation": bool(outcome.deformed),
             "step_log": episode_log_name(self.episode_index)}
        )


TASKS = {
    "plastic_cup": "pick up the plastic cup and place it on the target",
    "paper_cup": "pick up the paper cup and place it on the target",
}


def run(args: argparse.Namespace, stream: TextIO | None = None, errors: TextIO | None = None) -> int:
    errors = errors or sys.stderr
    options = CollectOptions(
        args.mode,
        args.episodes,
        args.seed,
        args.object_name,
        args.disturbance,
        args.out,
        getattr(args, "dataset", None),
        getattr(args, "db", None),
        getattr(args, "tactile_video", True),
        getattr(args, "render_process", True),
    )
    problem = _check_out(options.out)
    if problem is not None:
        print(f"reflex-station {COMMAND}: error: {problem}", file=errors)
        return EXIT_USAGE
    started = time.perf_counter()
    from controller.sim.episode import EpisodeError
    from controller.sim.render_process import RenderProcessError

    try:
        results = _collect(options, stream, errors)
    except (EpisodeError, RenderProcessError) as exc:
        # Episodes already saved stay saved; the one that was running is discarded.
        print(f"reflex-station {COMMAND}: error: {exc}", file=errors)
        return EXIT_FAILED
    if results is None:
        return EXIT_USAGE
    results, indices = results
    if options.out is not None:
        try:
            write_outputs(options.out, options, results, episode_indices=indices)
        except OSError as exc:
            print(f"reflex-station {COMMAND}: error: cannot write {options.out}: {exc}", file=errors)
            return EXIT_USAGE
        print(
            f"appended to {options.out / 'episodes.csv'} and {options.out / 'summary.json'} "
            f"({time.perf_counter() - started:.1f} s)",
            file=stream or sys.stdout,
        )
    return EXIT_OK


def _collect(
    options: CollectOptions, stream: TextIO | None, errors: TextIO
) -> tuple[list[Any], list[int] | None] | None:
    """The episodes' results and dataset episode indices; None (after printing why) when the dataset
    cannot be opened."""
    if options.out is None:
        return collect_episodes(options, stream), None
    else:
        from storage.episode_recorder import EpisodeRecorder
        from storage.errors import DatasetError
        from storage.index.db import default_url

        root = options.out / "datasets" / options.dataset_name
        try:
            recorder = EpisodeRecorder(
                root, options.db or default_url(options.out), tactile_video=options.tactile_video
            )
        except DatasetError as exc:
            print(f"reflex-station {COMMAND}: error: {root}: {exc}", file=errors)
            return None
        from storage.steplogs import episode_log_name

        sinks: list[DatasetSink] = []

        def sink(_i: int, runner: Any) -> DatasetSink:
            sinks.append(DatasetSink(recorder, runner, options))
            return sinks[-1]

        def step_log(_i: int) -> Path:
            path = root / episode_log_name(recorder.next_episode_index)
            path.parent.mkdir(parents=True, exist_ok=True)
            return path

        with recorder:
            results = collect_episodes(options, stream, recorder=sink, step_log_for=step_log)
        print(f"recorded {len(results)} episode(s) into {root}", file=stream or sys.stdout)
    return results, [s.episode_index for s in sinks]


def register(subparsers: Any) -> None:
    """Hook for ``server.cli`` (``SUBCOMMAND_MODULES``)."""
    parser = subparsers.add_parser(
        COMMAND,
        help="run scripted pick-and-place episodes in the simulated station (headless)",
        description="Run scripted pick-and-place episodes in the simulated station faster than real time "
        "and print each episode's suggested outcome (stable / loose / drop).",
    )
    add_arguments(parser)
    parser.set_defaults(handler=run)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"reflex-station {COMMAND}")
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
