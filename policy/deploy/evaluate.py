"""``reflex-station evaluate``: policy trials in the simulated station, one table, Wilson intervals.

    reflex-station evaluate --checkpoint C --trials 20 --condition id|ood|disturbance \\
        --arbiter on|off --seed S [--schedule act|pi05] [--out DIR]

Conditions (paper, Setup "Evaluation conditions"): ``id`` the plastic cup with randomized placement,
``ood`` the unseen paper cup, ``disturbance`` the plastic cup with the randomized lateral stick push.
``--arbiter off`` runs policy-only (the policy's gripper output drives the gripper), ``on`` runs
policy + arbiter (Algorithm 1: the reflex keeps gripper authority). Trial i's scene comes from
``trial_episode_config(seed, i, condition)`` alone — never from the policy or the gripper mode — so
two runs with the same ``--seed`` give paired rows.

Each trial's row shows the simulator's suggested outcome (stable / loose / drop), the evidence and the
tactile summary (contact-qualified and teacher-near frames while the cup is held). The summary gives
each rate with a 95 % Wilson interval (``statsmodels`` ``proportion_confint(method="wilson")``).
With ``--out DIR`` (a station data directory) every trial is recorded as an episode (mode ``policy``
or ``policy_arbiter``, the checkpoint id in its metadata) into ``DIR/datasets/NAME`` and indexed in
``DIR/index.sqlite``, where it enters the blind labeling queue like any other; the table goes to
``DIR/trials.csv`` and ``DIR/summary.json``.

Command line: ``server.commands.evaluate``.
Exit status: 0 done, 2 bad arguments or an unloadable checkpoint (one line on stderr), 1 a trial
failed to run (episodes already saved stay saved).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from controller.cli_types import positive_float as _positive_float
from controller.cli_types import positive_int as _positive_int
from controller.cli_types import seed as _seed

COMMAND = "evaluate"
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
CONDITIONS = ("id", "ood", "disturbance")
TASKS = {
    "plastic_cup": "pick up the plastic cup and place it on the target",
    "paper_cup": "pick up the paper cup and place it on the target",
}


def trial_episode_config(seed: int, trial: int, condition: str) -> Any:
    """The scene of trial ``trial``: the one place that maps (seed, trial, condition) to a scene.

    Today the scene seed is ``seed + trial`` fed to ``EpisodeConfig`` (as ``collect`` does), whose
    scenario, cup and disturbance draws do not depend on the gripper mode; re-point this function when
    the simulator's seed streams change, and every caller stays paired."""
    from controller.sim.episode import EpisodeConfig

    object_name = "paper_cup" if condition == "ood" else "plastic_cup"
    return EpisodeConfig(seed=seed + trial, object_name=object_name, disturbance=condition == "disturbance")


@dataclass(frozen=True, slots=True)
class EvaluateOptions:
    checkpoint: str
    trials: int
    condition: str
    arbiter: bool
    seed: int
    schedule: str = "act"
    out: Path | None = None
    dataset: str | None = None
    db: str | None = None
    device: str = "cpu"
    g_close_mm: float | None = None
    g_open_mm: float | None = None
    duration_s: float = 20.0
    render_process: bool = True
    tactile_video: bool = True
    report: Path | None = None
    """Where trials.csv / summary.json go (default: ``out``)."""
    progress: Path | None = None
    """JSONL file appended after each trial (the jobs service reads it)."""

    @property
    def mode_name(self) -> str:
        return "policy_arbiter" if self.arbiter else "policy"

    @property
    def dataset_name(self) -> str:
        return self.dataset or f"eval_{self.condition}"


@dataclass(frozen=True, slots=True)
class TrialRow:
    trial: int
    seed: int
    result: Any
    stats: Any
    episode_index: int | None

    def as_dict(self) -> dict[str, Any]:
        o, g, s = self.result.outcome, self.result.regime, self.stats
        return {
            "trial": self.trial,
            "seed": self.seed,
            "mode": self.result.mode,
            "object": self.result.object_name,
            "disturbance": self.result.disturbance,
            "label": o.label.value,
            "reasons": ";".join(o.reasons),
            "deformed": o.deformed,
            "dent_visible": o.dent_visible,
            "max_force_n": round(o.max_force_n, 4),
            "max_slide_mm": round(o.max_slide_mm, 3),
            "max_tilt_deg": round(o.max_tilt_deg, 3),
            "lifted": o.lifted,
            "cq_frames": g.cq_frames,
            "near_frames": g.near_frames,
            "near_fraction_of_cq": round(g.near_fraction_of_cq, 4),
            "longest_near_run": g.longest_near_run,
            "reflex_latches": s.reflex_latches,
            "reflex_releases": s.reflex_releases,
            "arm_refused": s.arm_refused,
            "gripper_refused": s.gripper_refused,
            "faults": ";".join(s.faults),
            "policy_queries": s.policy_queries,
            "mean_inference_ms": None
            if math.isnan(s.mean_inference_s)
            else round(1e3 * s.mean_inference_s, 3),
            "duration_s": round(self.result.duration_s, 3),
            "wall_s": round(self.result.wall_s, 3),
            "episode_index": self.episode_index,
        }


COLUMNS = (
    "trial",
    "seed",
    "mode",
    "object",
    "disturbance",
    "label",
    "reasons",
    "deformed",
    "dent_visible",
    "max_force_n",
    "max_slide_mm",
    "max_tilt_deg",
    "lifted",
    "cq_frames",
    "near_frames",
    "near_fraction_of_cq",
    "longest_near_run",
    "reflex_latches",
    "reflex_releases",
    "arm_refused",
    "gripper_refused",
    "faults",
    "policy_queries",
    "mean_inference_ms",
    "duration_s",
    "wall_s",
    "episode_index",
)


def wilson(count: int, n: int, alpha: float = 0.05) -> dict[str, Any]:
    """Rate with its Wilson score interval (statsmodels)."""
    from statsmodels.stats.proportion import proportion_confint

    if n == 0:
        return {"count": 0, "n": 0, "rate": None, "ci95": None}
    low, high = proportion_confint(count, n, alpha=alpha, method="wilson")
    return {"count": count, "n": n, "rate": count / n, "ci95": [float(low), float(high)]}


def summarize(rows: Sequence[TrialRow]) -> dict[str, Any]:
    n = len(rows)
    labels = [r.result.outcome.label.value for r in rows]
    near = [r.result.regime.near_fraction_of_cq for r in rows]
    return {
        "trials": n,
        "stable": wilson(labels.count("stable"), n),
        "loose": wilson(labels.count("loose"), n),
        "drop": wilson(labels.count("drop"), n),
        "retained": wilson(n - labels.count("drop"), n),
        "irreversible_deformation": wilson(sum(1 for r in rows if r.result.outcome.deformed), n),
        "mean_near_fraction_of_cq": sum(near) / n if n else None,
        "trials_with_reflex_latch": sum(1 for r in rows if r.stats.reflex_latches > 0),
        "trials_with_policy_fault": sum(1 for r in rows if r.stats.faults),
        "arm_targets_refused": sum(r.stats.arm_refused for r in rows),
        "simulated_s": round(sum(r.result.duration_s for r in rows), 3),
        "wall_s": round(sum(r.result.wall_s for r in rows), 3),
    }


def _print_header(stream: TextIO) -> None:
    print(
        f"{'trial':>5} {'seed':>6} {'mode':<14} {'label':<7} {'maxF N':>7} {'slide':>6} {'tilt':>6} "
        f"{'near%':>6} {'latch':>5} {'inf ms':>7}  reasons",
        file=stream,
    )


def _print_row(row: TrialRow, stream: TextIO) -> None:
    d = row.as_dict()
    inf = "-" if d["mean_inference_ms"] is None else f"{d['mean_inference_ms']:.2f}"
    print(
        f"{row.trial:>5} {row.seed:>6} {d['mode']:<14} {d['label']:<7} {d['max_force_n']:>7.3f} "
        f"{d['max_slide_mm']:>6.1f} {d['max_tilt_deg']:>6.1f} {100 * d['near_fraction_of_cq']:>6.1f} "
        f"{d['reflex_latches']:>5} {inf:>7}  {d['reasons'] or '-'}"
        + (f"  faults: {d['faults']}" if d["faults"] else ""),
        file=stream,
        flush=True,
    )


def _fmt(rate: dict[str, Any]) -> str:
    if rate["rate"] is None:
        return "-"
    lo, hi = rate["ci95"]
    return f"{rate['count']}/{rate['n']} = {100 * rate['rate']:.0f}% [95% CI {100 * lo:.0f}-{100 * hi:.0f}%]"


def _rollout_config(options: EvaluateOptions) -> Any:
    from controller.arbiter import ArbiterConfig, RuntimeMode
    from controller.sim.policy_episode import RolloutConfig

    arbiter = ArbiterConfig()
    changes = {}
    if options.g_close_mm is not None:
        changes["g_close_mm"] = options.g_close_mm
    if options.g_open_mm is not None:
        changes["g_open_mm"] = options.g_open_mm
    if changes:
        from dataclasses import replace

        arbiter = replace(arbiter, **changes)
    arbiter.validate()
    mode = RuntimeMode.POLICY_ARBITER if options.arbiter else RuntimeMode.POLICY_ONLY
    return RolloutConfig(
        mode=mode, arbiter=arbiter, duration_s=options.duration_s, camera_images=options.out is not None
    )


def _progress(path: Path, options: EvaluateOptions, rows: Sequence[TrialRow], wall_s: float) -> None:
    done = len(rows)
    stable = sum(1 for r in rows if r.result.outcome.label.value == "stable")
    drops = sum(1 for r in rows if r.result.outcome.label.value == "drop")
    record = {
        "step": done,
        "total_steps": options.trials,
        "wall_s": round(wall_s, 3),
        "eta_s": round(wall_s / done * (options.trials - done), 3),
        "seed": options.seed,
        "stable_rate": stable / done,
        "drop_rate": drops / done,
        "label": rows[-1].result.outcome.label.value,
    }
    with path.open("a") as fh:
        fh.write(json.dumps(record) + "\n")
        fh.flush()


def run_trials(options: EvaluateOptions, policy: Any, stream: TextIO, recorder: Any = None) -> list[TrialRow]:
    """Run the trials (recording each into ``recorder`` when given), printing one row per trial."""
    from controller.config_loader import to_mapping
    from controller.policy_runtime import schedule_for
    from controller.sim.policy_episode import PolicyEpisodeRunner

    schedule = schedule_for(options.schedule)
    rollout = _rollout_config(options)
    checkpoint_id = str(policy.spec.checkpoint_id)
    print(
        f"evaluate: {options.trials} trial(s) of {checkpoint_id}, condition {options.condition}, "
        f"{options.mode_name}, schedule {options.schedule} ({schedule.rate_hz:g} Hz), seeds "
        f"{options.seed}..{options.seed + options.trials - 1}",
        file=stream,
    )
    _print_header(stream)
    started = time.perf_counter()
    rows: list[TrialRow] = []
    hardware = None
    with contextlib.ExitStack() as stack:
        renderer = None
        if options.render_process and rollout.camera_images and (os.cpu_count() or 1) >= 2:
            from controller.sim.render_process import RenderProcess
            from controller.station_config import StationConfig

            renderer = stack.enter_context(RenderProcess(StationConfig()))
        for i in range(options.trials):
            config = trial_episode_config(options.seed, i, options.condition)
            runner = PolicyEpisodeRunner(
                config, policy, schedule, rollout, hardware=hardware, renderer=renderer
            )
            episode_index = None
            if recorder is not None:
                recorder.start(
                    TASKS.get(config.object_name, f"pick up the {config.object_name} and place it"),
                    options.mode_name,
                    operator=f"policy:{checkpoint_id}",
                    object_name=config.object_name,
                    condition=options.condition,
                    seed=config.seed,
                    station_config=to_mapping(runner.station.config),
                    extra={
                        "checkpoint_id": checkpoint_id,
                        "schedule": options.schedule,
                        "trial": i,
                        "arbiter": to_mapping(rollout.arbiter) if options.arbiter else None,
                    },
                )
                try:
                    result = runner.run(recorder.add)
                except BaseException:
                    recorder.discard()
                    raise
                outcome = result.outcome
                saved = recorder.save(
                    {
                        "suggested_outcome": outcome.label.value,
                        "suggested_deformation": bool(outcome.deformed),
                    }
                )
                episode_index = saved.episode_index
            else:
                result = runner.run()
            hardware = runner.hardware
            row = TrialRow(i, config.seed, result, runner.stats, episode_index)
            rows.append(row)
            _print_row(row, stream)
            if options.progress is not None:
                _progress(options.progress, options, rows, time.perf_counter() - started)
    summary = summarize(rows)
    print(
        f"summary ({options.mode_name}, {options.condition}): stable {_fmt(summary['stable'])}; "
        f"drop {_fmt(summary['drop'])}; irreversible deformation {_fmt(summary['irreversible_deformation'])}",
        file=stream,
    )
    return rows


def write_outputs(out: Path, options: EvaluateOptions, checkpoint_id: str, rows: Sequence[TrialRow]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "trials.csv.tmp"
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow(row.as_dict())
    tmp.replace(out / "trials.csv")
    payload = {
        "command": {
            "checkpoint": options.checkpoint,
            "checkpoint_id": checkpoint_id,
            "trials": options.trials,
            "condition": options.condition,
            "arbiter": options.arbiter,
            "mode": options.mode_name,
            "seed": options.seed,
            "schedule": options.schedule,
        },
        "summary": summarize(rows),
        "trials": [row.as_dict() for row in rows],
        "note": "labels are the simulator's suggestion (controller.sim.outcome); humans still label",
    }
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(out / "summary.json")


# --- command line ---------------------------------------------------------------------------------





def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint",
        required=True,
        help="checkpoint or run directory of the built-in trainer, or replay:DATASET_DIR[#EPISODE] "
        "to replay a recorded episode's actions (open-loop baseline)",
    )
    parser.add_argument("--trials", type=_positive_int, default=20, help="number of trials (>= 1)")
    parser.add_argument(
        "--condition",
        choices=CONDITIONS,
        default="id",
        help="id: plastic cup; ood: the unseen paper cup; disturbance: plastic cup + stick push",
    )
    parser.add_argument(
        "--arbiter",
        choices=("on", "off"),
        default="on",
        help="on: policy + arbiter (the reflex keeps the gripper); off: policy-only",
    )
    parser.add_argument("--seed", type=_seed, default=0, help="scene seed of trial 0 (trial i: seed + i)")
    parser.add_argument(
        "--schedule",
        choices=("act", "pi05"),
        default="act",
        help="act: 15 Hz full update with temporal ensembling; pi05: 10-step chunk at 20 Hz",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="station data directory: episodes to DIR/datasets/NAME + DIR/index.sqlite, "
        "the table to DIR/trials.csv and DIR/summary.json",
    )
    parser.add_argument(
        "--dataset", default=None, help="dataset name under DIR/datasets (default eval_<condition>)"
    )
    parser.add_argument(
        "--db", default=None, metavar="URL", help="index URL (default sqlite:///DIR/index.sqlite)"
    )
    parser.add_argument("--device", default="cpu", help="torch device for a trained checkpoint (default cpu)")
    parser.add_argument(
        "--threads", type=int, default=0, help="torch CPU threads for the policy (0: torch's default)"
    )
    parser.add_argument(
        "--g-close-mm",
        type=_positive_float,
        default=None,
        help="arbiter close threshold on the policy's gripper output (default 55)",
    )
    parser.add_argument(
        "--g-open-mm", type=_positive_float, default=None, help="arbiter open threshold (default 65)"
    )
    parser.add_argument(
        "--duration-s",
        type=_positive_float,
        default=20.0,
        help="longest trial in simulated seconds (default 20)",
    )
    parser.add_argument(
        "--no-render-process",
        dest="render_process",
        action="store_false",
        help="draw the images in this process",
    )
    parser.add_argument(
        "--report", type=Path, default=None, help="directory for trials.csv and summary.json (default: --out)"
    )
    parser.add_argument(
        "--progress", type=Path, default=None, help="append one JSON line per finished trial to this file"
    )
    parser.add_argument(
        "--no-tactile-video",
        dest="tactile_video",
        action="store_false",
        help="do not record the tactile image streams",
    )


def _options(args: argparse.Namespace) -> EvaluateOptions:
    return EvaluateOptions(
        checkpoint=args.checkpoint,
        trials=args.trials,
        condition=args.condition,
        arbiter=args.arbiter == "on",
        seed=args.seed,
        schedule=args.schedule,
        out=args.out,
        dataset=args.dataset,
        db=args.db,
        device=args.device,
        g_close_mm=args.g_close_mm,
        g_open_mm=args.g_open_mm,
        duration_s=args.duration_s,
        render_process=args.render_process,
        tactile_video=args.tactile_video,
        report=args.report,
        progress=args.progress,
    )


def _check(options: EvaluateOptions) -> str | None:
    if options.dataset is not None and (
        not all(c.isalnum() or c in "_-." for c in options.dataset) or options.dataset.startswith(".")
    ):
        return f"--dataset must be letters, digits, '_', '-' or '.', got {options.dataset!r}"
    if options.duration_s <= 5.0:
        return "--duration-s must be > 5 s"
    if options.out is not None:
        if options.out.exists() and not options.out.is_dir():
            return f"--out {options.out} exists and is not a directory"
        try:
            options.out.mkdir(parents=True, exist_ok=True)
            probe = options.out / ".evaluate-write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            return f"--out {options.out} is not writable: {exc.strerror or exc}"
    for flag, path in (("--report", options.report), ("--progress", options.progress)):
        if path is None:
            continue
        target = path if flag == "--report" else path.parent
        try:
            target.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return f"{flag} {path}: {exc.strerror or exc}"
    try:
        _rollout_config(options)
    except ValueError as exc:
        return str(exc)
    return None
