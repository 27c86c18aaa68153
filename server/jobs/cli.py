"""Child programs of jobs: ``reflex-station export-dataset`` and ``reflex-station lerobot-train-job``.

Both append progress records (``{"step", "total_steps", "wall_s", "eta_s", ...}``, one JSON line,
flushed) to ``--progress`` and follow ``server.cli``'s exit codes: 0 done, 2 bad input (one line on
stderr), 1 the work failed. They are ordinary commands too (a lab may run them by hand).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from server.cli import EXIT_OK, fail


class ProgressWriter:
    """Appends one flushed JSON line per record; adds wall time and a rate-based ETA."""

    def __init__(self, path: Path | None, total_steps: int, t0: float | None = None) -> None:
        self.path = path
        self.total_steps = total_steps
        self.t0 = time.monotonic() if t0 is None else t0
        self._fh: TextIO | None = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = path.open("a", encoding="utf-8")

    def write(self, step: int, **metrics: Any) -> dict[str, Any]:
        wall_s = time.monotonic() - self.t0
        total = max(self.total_steps, step)
        eta_s = (total - step) * wall_s / step if step > 0 else None
        record = {
            "step": int(step),
            "total_steps": int(total),
            **metrics,
            "eta_s": eta_s,
            "wall_s": round(wall_s, 3),
        }
        if self._fh is not None:
            self._fh.write(json.dumps(record) + "\n")
            self._fh.flush()
        return record

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


def _indices(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of episode indices: {text!r}") from None


def _export(
    source: Path,
    episodes: list[int],
    out: Path,
    drop: list[str],
    rule: dict[str, Any],
    progress: ProgressWriter,
) -> dict[str, Any]:
    from datetime import UTC, datetime

    from storage.curate import export_selection, read_selection_record

    if out.exists():
        # A re-run after the export finished but before the job was told (server died): the same
        # selection is already there, whole (export_selection renames a complete dataset into place).
        record = read_selection_record(out)
        done = [e["source_episode_index"] for e in record.get("episodes", [])]
        if Path(record.get("source_dataset", "")) == source.resolve() and done == episodes:
            frames = sum(int(e["length"]) for e in record["episodes"])
            progress.total_steps = frames
            progress.write(frames, episodes=len(done))
            return {"root": str(out), "episodes": len(done), "frames": frames, "reused": True}
        raise ValueError(f"{out} exists and holds another export")
    result = export_selection(
        source,
        episodes,
        out,
        rule,
        now=datetime.now(UTC),
        drop_video_keys=drop,
        on_progress=lambda done, total: _frames(progress, done, total),
    )
    return {"root": str(result.root), "episodes": len(result.source_episode_indices), "frames": result.frames}


def _frames(progress: ProgressWriter, done: int, total: int) -> None:
    progress.total_steps = total
    progress.write(done)


def _run_export(args: argparse.Namespace) -> int:
    from storage.errors import DatasetError

    try:
        rule = json.loads(args.rule_json) if args.rule_json else {}
    except ValueError as exc:
        return fail("export-dataset", f"--rule-json: {exc}")
    progress = ProgressWriter(Path(args.progress) if args.progress else None, 0)
    try:
        info = _export(
            Path(args.source), args.episodes, Path(args.out).resolve(), args.drop_video or [], rule, progress
        )
    except (DatasetError, ValueError, OSError) as exc:
        return fail("export-dataset", str(exc))
    finally:
        progress.close()
    if args.db:
        _index(Path(info["root"]), args.db)
    if args.progress:
        (Path(args.progress).parent / "export.json").write_text(json.dumps(info))
    print(f"exported {info['episodes']} episodes ({info['frames']} frames) to {info['root']}", flush=True)
    return EXIT_OK


def _index(root: Path, url: str) -> None:
    from storage.index import open_index, reindex
    from storage.index.reindex import reader_source

    with open_index(url) as db, db.transaction() as session:
        reindex(session, root, reader_source(root))


# ------------------------------------------------------------------------------------ lerobot-train


def lerobot_env() -> dict[str, str]:
    """The lerobot venv must not see this station's PYTHONPATH; nothing may be downloaded."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    env.pop("PYTHONPATH", None)
    return env


def _lerobot_argv(args: argparse.Namespace, lerobot_args: list[str]) -> list[str]:
    exe = Path(args.lerobot_python).with_name("lerobot-train")
    program = [str(exe)] if exe.is_file() else [args.lerobot_python, "-m", "lerobot.scripts.lerobot_train"]
    last = Path(args.output_dir) / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if args.resume and last.is_file():
        return [*program, f"--config_path={last}", "--resume=true"]
    if Path(args.output_dir).exists():
        # lerobot refuses an existing output dir unless resuming; without a checkpoint there is
        # nothing to resume, so a new attempt starts over.
        shutil.rmtree(args.output_dir)
    return [*program, *lerobot_args]


def _run_lerobot(args: argparse.Namespace) -> int:
    from server.jobs.progress import parse_lerobot_line
    from storage.errors import DatasetError

    lerobot_args = list(args.lerobot_args)
    if lerobot_args and lerobot_args[0] == "--":
        lerobot_args = lerobot_args[1:]
    if not Path(args.lerobot_python).is_file():
        return fail("lerobot-train-job", f"no python at {args.lerobot_python}")
    dataset_out = Path(args.dataset_out).resolve()
    progress = ProgressWriter(Path(args.progress) if args.progress else None, args.total_steps)
    try:
        export_progress = ProgressWriter(None, 0)
        info = _export(
            Path(args.source),
            args.episodes,
            dataset_out,
            args.drop_video or [],
            {"purpose": "lerobot-train", "dropped_video_keys": args.drop_video or []},
            export_progress,
        )
        print(
            f"training data: {info['episodes']} episodes, {info['frames']} frames at {dataset_out} "
            f"(dropped: {', '.join(args.drop_video or []) or 'nothing'})",
            flush=True,
        )
    except (DatasetError, ValueError, OSError) as exc:
        progress.close()
        return fail("lerobot-train-job", f"export failed: {exc}")
    argv = _lerobot_argv(args, lerobot_args)
    print("+ " + " ".join(argv), flush=True)
    # Same process group as this wrapper, so cancelling the job ends lerobot-train too.
    proc = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=lerobot_env(), text=True, bufsize=1
    )
    signal.signal(signal.SIGTERM, lambda *_: proc.terminate())
    last_step = 0
    assert proc.stdout is not None
    for line in proc.stdout:
        sys.stdout.write(line)
        sys.stdout.flush()
        record = parse_lerobot_line(line)
        if record is not None:
            last_step = min(int(record.pop("step")), args.total_steps)
            progress.write(last_step, **record)
    rc = proc.wait()
    if rc == 0:
        progress.write(args.total_steps)
    progress.close()
    return rc if rc >= 0 else 1


def register(subparsers: Any) -> None:
    exp = subparsers.add_parser(
        "export-dataset",
        help="export episodes of a dataset as a new LeRobot v3.0 dataset (an export job)",
        description="Copy the given episodes of SOURCE into a new dataset at OUT (atomic: OUT appears "
        "whole or not at all), optionally without some video streams, and index it.",
    )
    exp.add_argument("--source", required=True, help="source dataset root")
    exp.add_argument(
        "--episodes", required=True, type=_indices, help="comma-separated source episode indices"
    )
    exp.add_argument("--out", required=True, help="new dataset root (must not exist)")
    exp.add_argument("--drop-video", action="append", metavar="KEY", help="leave this video stream out")
    exp.add_argument("--rule-json", help="selection rule recorded in meta/curated_selection.json")
    exp.add_argument("--progress", help="append progress records (JSON lines) here")
    exp.add_argument("--db", help="index URL: index the new dataset when done")
    exp.set_defaults(handler=_run_export)

    lt = subparsers.add_parser(
        "lerobot-train-job",
        help="export training data and run the real lerobot-train on it (a job)",
        description="Export the episodes (without the dropped streams) to --dataset-out, then run "
        "lerobot-train from the lerobot environment's python with the arguments after '--', parsing "
        "its log into --progress.",
    )
    lt.add_argument("--source", required=True)
    lt.add_argument("--episodes", required=True, type=_indices)
    lt.add_argument("--dataset-out", required=True)
    lt.add_argument("--drop-video", action="append", metavar="KEY")
    lt.add_argument("--lerobot-python", required=True, help="python of an environment with lerobot")
    lt.add_argument("--output-dir", required=True, help="lerobot's --output_dir")
    lt.add_argument("--progress")
    lt.add_argument("--total-steps", type=int, required=True)
    lt.add_argument("--resume", action="store_true", help="continue from output-dir's last checkpoint")
    lt.add_argument("lerobot_args", nargs=argparse.REMAINDER, help="-- then lerobot-train's arguments")
    lt.set_defaults(handler=_run_lerobot)
