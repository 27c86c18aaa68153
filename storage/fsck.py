"""``reflex-station fsck DATASET [--repair]``: find and fix what an interrupted recorder left behind.

Checks: interrupted episodes in ``.staging`` (a prepared commit, or a recording), files in the live
layout that no committed episode references (including rows of an uncommitted episode), referenced
files that are missing, parquet files without a readable footer, frame counts (data rows, ``index``
continuity, video frames and their pts = n/fps), info.json totals, stats.json completeness, and
left-over temporary files.

Repair: finishes a prepared commit (roll forward); recovers a recording that has at least
``--min-frames`` complete frames (rows and every camera) by committing them, else discards it; moves
unreferenced files to ``.orphans/`` (never deletes data); recomputes stale stats.json and totals.
Referenced-but-broken files cannot be repaired and keep the exit code at 1.
Exit codes: 0 clean (or everything repaired), 1 problems found (or left), 2 not a dataset.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from storage import layout
from storage.atomic import dumps_json, replace_atomic, replace_json_atomic
from storage.commit import EpisodeBundle, apply_commit, prepare_commit
from storage.dataset import DatasetState, load_state, read_episode_rows, read_json
from storage.errors import DatasetError, DatasetLockedError, NotADatasetError
from storage.staging import (
    COMMIT_DIR,
    COMMIT_MANIFEST,
    RECORDING,
    ROWS,
    read_rows,
    staged_episode_dirs,
    video_staging_name,
)
from storage.stats import STAT_KEYS, ImageStats, aggregate_all, to_json
from storage.tables import stats_from_row
from storage.video import decode_rgb, probe, remux

EXIT_CLEAN = 0
EXIT_PROBLEMS = 1
EXIT_NOT_A_DATASET = 2
TOLERANCE_S = 1e-4


@dataclass
class FsckReport:
    root: Path
    problems: list[str] = field(default_factory=list)
    unrepairable: list[str] = field(default_factory=list)
    actions: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return not self.problems and not self.unrepairable

    def lines(self) -> list[str]:
        out = [f"fsck {self.root}"]
        out += [f"  note: {n}" for n in self.notes]
        out += [f"  problem: {p}" for p in self.problems]
        out += [f"  unrepairable: {p}" for p in self.unrepairable]
        out += [f"  repaired: {a}" for a in self.actions]
        if self.clean and not self.actions:
            out.append("  clean")
        return out


def _referenced(state: DatasetState) -> set[str]:
    refs = set()
    for row in state.episodes:
        e = int(row["episode_index"])
        refs.add(layout.data_path(layout.FileLoc(int(row["data/chunk_index"]), int(row["data/file_index"]))))
        refs.add(layout.episodes_path(layout.FileLoc(int(row["meta/episodes/chunk_index"]),
                                                     int(row["meta/episodes/file_index"]))))
        for key in state.video_keys:
            refs.add(layout.video_path(key, layout.FileLoc(int(row[f"videos/{key}/chunk_index"]),
                                                           int(row[f"videos/{key}/file_index"]))))
        # Sidecar records are optional (an adopted lerobot dataset has none for its old episodes).
        if (state.root / layout.sidecar_episode_path(e)).is_file():
            refs.add(layout.sidecar_episode_path(e))
    return refs


def _live_files(root: Path) -> list[str]:
    patterns = ["data/*/*.parquet", "meta/episodes/*/*.parquet", "videos/*/*/*.mp4",
                "meta/reflex_station/episodes/*/*.json"]
    return sorted(str(p.relative_to(root)) for pat in patterns for p in root.glob(pat))


def _temp_files(root: Path) -> list[Path]:
    return [p for d in (root / "meta", root / "meta" / "reflex_station") if d.is_dir()
            for p in d.glob(".*.tmp-*")]


def _is_locked(root: Path) -> bool:
    path = root / layout.LOCK_PATH
    if not path.exists():
        return False
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def check(root: str | os.PathLike[str], *, deep: bool = True) -> FsckReport:
    """Report every problem (``deep`` also reads every parquet footer and probes every video)."""
    root = Path(root)
    report = FsckReport(root)
    state = load_state(root)
    report.problems += state.problems
    for staging in staged_episode_dirs(root):
        prepared = (staging / COMMIT_DIR / COMMIT_MANIFEST).is_file()
        kind = "save interrupted after its commit was prepared" if prepared else "recording interrupted"
        report.problems.append(f"{staging.relative_to(root)}: {kind}")
    refs = _referenced(state)
    live = set(_live_files(root))
    for path in sorted(live - refs):
        report.problems.append(f"{path}: not referenced by any saved episode")
    for path in sorted(refs - live - {p for p in refs if p.endswith(".json")}):
        report.unrepairable.append(f"{path}: referenced by a saved episode but missing")
    for tmp in _temp_files(root):
        report.problems.append(f"{tmp.relative_to(root)}: left-over temporary file")
    lengths = [int(r["length"]) for r in state.episodes]
    if sum(lengths) != state.total_frames:
        report.problems.append(
            f"info.json total_frames {state.total_frames} != sum of episode lengths {sum(lengths)}")
    if int(state.info.get("total_tasks", 0)) != len(state.tasks):
        report.problems.append(
            f"info.json total_tasks {state.info.get('total_tasks')} != {len(state.tasks)} tasks")
    if not deep:
        return report
    _check_stats(state, report)
    _check_files(state, sorted(refs & live) + ([layout.TASKS_PATH] if state.tasks else []), report)
    _check_frames(state, report)
    return report


def _check_stats(state: DatasetState, report: FsckReport) -> None:
    if state.total_episodes == 0:
        return
    if state.stats is None:
        report.problems.append("meta/stats.json missing (lerobot-train needs it)")
        return
    for key in state.info["features"]:
        s = state.stats.get(key)
        if s is None or any(k not in s for k in STAT_KEYS):
            report.problems.append(f"meta/stats.json lacks stats of {key!r}")
            return
    count = int(np.asarray(state.stats["index"]["count"]).reshape(-1)[0])
    if count != state.total_frames:
        report.problems.append(f"meta/stats.json covers {count} frames, the dataset has {state.total_frames}")


def _check_files(state: DatasetState, paths: Sequence[str], report: FsckReport) -> None:
    for rel in paths:
        if rel.endswith(".parquet"):
            try:
                pq.read_metadata(state.root / rel)
            except (pa.ArrowInvalid, OSError) as exc:
                report.unrepairable.append(f"{rel}: unreadable parquet (no footer?): {exc}")


def _check_frames(state: DatasetState, report: FsckReport) -> None:
    expected_index = 0
    fps = state.fps
    for row in state.episodes:
        e, n = int(row["episode_index"]), int(row["length"])
        lo, hi = int(row["dataset_from_index"]), int(row["dataset_to_index"])
        if lo != expected_index or hi != expected_index + n:
            report.unrepairable.append(
                f"episode {e}: index range [{lo}, {hi}) should be [{expected_index}, {expected_index + n})")
        loc = layout.FileLoc(int(row["data/chunk_index"]), int(row["data/file_index"]))
        data = state.root / layout.data_path(loc)
        try:
            table = pq.read_table(data, columns=["episode_index", "index", "frame_index"],
                                  filters=[("episode_index", "=", e)])
        except (pa.ArrowInvalid, OSError):
            expected_index += n
            continue
        idx = table.column("index").to_numpy()
        fi = table.column("frame_index").to_numpy()
        if len(idx) != n or not np.array_equal(idx, np.arange(expected_index, expected_index + n)) \
                or not np.array_equal(fi, np.arange(n)):
            report.unrepairable.append(
                f"episode {e}: {len(idx)} data rows for length {n} or indices not contiguous")
        for key in state.video_keys:
            rel = layout.video_path(key, layout.FileLoc(int(row[f"videos/{key}/chunk_index"]),
                                                        int(row[f"videos/{key}/file_index"])))
            if not (state.root / rel).is_file():
                continue
            try:
                pts = np.asarray(probe(state.root / rel).pts_s)
            except Exception as exc:
                report.unrepairable.append(f"{rel}: unreadable video: {exc}")
                continue
            start = float(row[f"videos/{key}/from_timestamp"])
            want = start + np.arange(n) / fps
            inside = pts[(pts >= start - TOLERANCE_S) & (pts < start + n / fps - TOLERANCE_S)]
            if len(inside) != n or np.abs(inside - want).max(initial=0) > TOLERANCE_S:
                report.unrepairable.append(
                    f"episode {e} {key}: {len(inside)} video frames at n/fps for length {n}")
        expected_index += n


# --- repair ------------------------------------------------------------------------------------------

def repair(root: str | os.PathLike[str], *, min_frames: int | None = None,
           locked: bool = False) -> FsckReport:
    """Repair what can be repaired; returns the report of the state AFTER repair plus the actions."""
    root = Path(root)
    lock_fd = None if locked else _lock(root)
    actions: list[str] = []
    try:
        for staging in staged_episode_dirs(root):
            actions.append(_repair_staging(root, staging, min_frames))
        state = load_state(root)
        refs = _referenced(state)
        orphans = sorted(set(_live_files(root)) - refs)
        if orphans:
            dest = _orphan_dir(root)
            for rel in orphans:
                target = dest / rel
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(root / rel, target)
                actions.append(f"moved unreferenced {rel} to {target.relative_to(root)}")
        for tmp in _temp_files(root):
            tmp.unlink()
            actions.append(f"removed {tmp.relative_to(root)}")
        actions += _repair_totals_and_stats(root)
    finally:
        if lock_fd is not None:
            os.close(lock_fd)
    report = check(root)
    report.actions = actions
    return report


def _lock(root: Path) -> int:
    load_state(root, with_stats=False)  # refuse non-datasets before creating a lock file in them
    fd = os.open(root / layout.LOCK_PATH, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise DatasetLockedError(f"{root}: a writer has the dataset open; stop it before repairing") from None
    return fd


def _orphan_dir(root: Path) -> Path:
    base = root / ".orphans"
    n = 0
    while (base / f"{n:03d}").exists():
        n += 1
    return base / f"{n:03d}"


def _repair_staging(root: Path, staging: Path, min_frames: int | None) -> str:
    rel = staging.relative_to(root)
    if (staging / COMMIT_DIR / COMMIT_MANIFEST).is_file():
        e = apply_commit(root, staging)
        return f"{rel}: finished the interrupted save of episode {e}"
    state = load_state(root)
    try:
        record = read_json(staging / RECORDING)
    except (OSError, ValueError):
        shutil.rmtree(staging)
        return f"{rel}: discarded (no readable recording.json)"
    e = int(record.get("episode_index", -1))
    if e != state.total_episodes:
        shutil.rmtree(staging)
        return f"{rel}: discarded (episode {e} does not follow the {state.total_episodes} saved episodes)"
    columns, n_rows = read_rows(staging / ROWS)
    need = state.fps if min_frames is None else max(1, min_frames)
    tmp = staging / "recovered"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    n = n_rows
    video_sources: dict[str, Path] = {}
    for key in state.video_keys:
        src = staging / video_staging_name(key)
        dst = tmp / f"{key}.mp4"
        if not src.is_file() or n == 0:
            n = 0
            break
        try:
            remux(src, dst, max_frames=n)
            decodable = sum(1 for _ in decode_rgb(dst))
        except av.error.FFmpegError:  # nothing readable: the recorder died before its first fragment
            decodable = 0
        n = min(n, decodable)
        video_sources[key] = dst
    if n < need:
        shutil.rmtree(staging)
        return f"{rel}: discarded the interrupted episode ({n} complete frames, fewer than {need})"
    columns = {k: v[:n] for k, v in columns.items()}
    video_stats = {}
    for key in state.video_keys:
        h, w = state.features[key].shape[:2]
        acc = ImageStats(h, w)
        for i, (_, img) in enumerate(decode_rgb(video_sources[key])):
            if i >= n:
                break
            if acc.wants(i):
                acc.update(img)
        video_stats[key] = acc.result()
    rec = {"episode_index": e, "task": record["task"], "length": n, "metadata": record.get("metadata", {}),
           "report": {"recovered": True, "recovered_frames": n, "rows_on_disk": n_rows},
           "video": record.get("video")}
    bundle = EpisodeBundle(e, record["task"], n, columns, video_sources, video_stats, rec)
    prepare_commit(state, staging, bundle)
    apply_commit(root, staging)
    return f"{rel}: recovered episode {e} with {n} frames ({n_rows} rows were on disk)"


def _repair_totals_and_stats(root: Path) -> list[str]:
    actions = []
    state = load_state(root)
    lengths = [int(r["length"]) for r in state.episodes]
    if sum(lengths) != state.total_frames or int(state.info.get("total_tasks", 0)) != len(state.tasks):
        info = dict(state.info)
        info.update(total_frames=sum(lengths), total_tasks=len(state.tasks))
        replace_json_atomic(root / layout.INFO_PATH, info)
        actions.append("rewrote info.json totals")
    if state.total_episodes == 0:
        return actions
    report = FsckReport(root)
    _check_stats(load_state(root), report)
    if report.problems:
        rows = read_episode_rows(root, with_stats=True)[: state.total_episodes]
        per_episode = [stats_from_row(r) for r in rows]
        if all(per_episode):
            merged = aggregate_all(per_episode)
            replace_atomic(root / layout.STATS_PATH, lambda p: p.write_bytes(dumps_json(to_json(merged))))
            actions.append("recomputed meta/stats.json from the episodes' stats")
    return actions


# --- command line ----------------------------------------------------------------------------------

def run(dataset: str, do_repair: bool, min_frames: int | None = None, out: Any = None) -> int:
    out = out or sys.stdout
    root = Path(dataset)
    try:
        if do_repair:
            report = repair(root, min_frames=min_frames)
        else:
            report = check(root)
            if _is_locked(root):
                report.notes.append("a writer has this dataset open: staging may be a recording in progress")
    except NotADatasetError as exc:
        print(f"fsck: error: {exc}", file=sys.stderr)
        return EXIT_NOT_A_DATASET
    except DatasetError as exc:
        print(f"fsck: error: {exc}", file=sys.stderr)
        return EXIT_PROBLEMS
    for line in report.lines():
        print(line, file=out)
    return EXIT_CLEAN if report.clean else EXIT_PROBLEMS


def _handler(args: argparse.Namespace) -> int:
    return run(args.dataset, args.repair, args.min_frames)


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "fsck", help="check (and --repair) a recorded dataset after a crash",
        description="Check a LeRobot v3.0 / Reflex Station dataset for interrupted episodes, "
        "unreferenced or missing files, footer-less parquet and frame-count mismatches. "
        "Exit 0: clean (or repaired); 1: problems found (or left after repair); 2: not a dataset.")
    _arguments(parser)
    parser.set_defaults(handler=_handler)


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset root directory")
    parser.add_argument("--repair", action="store_true",
                        help="finish or recover the interrupted episode (or discard it), move unreferenced "
                        "files to .orphans/, fix stale stats and totals")
    parser.add_argument("--min-frames", type=int, default=None,
                        help="recover an interrupted recording only with at least this many complete frames "
                        "(default: one second of frames)")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="reflex-station fsck")
    _arguments(parser)
    args = parser.parse_args(argv)
    return _handler(args)


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
