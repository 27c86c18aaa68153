"""Two-phase commit of one episode into the live layout (used by the writer and by fsck --repair).

``prepare_commit`` writes every final file of the episode into ``<staging>/commit/`` — data parquet
(closed, with footer), remuxed MP4s, the one-row episodes parquet, the sidecar record and the new
tasks.parquet / stats.json / info.json — fsyncs them, and finally writes ``COMMIT.json``. Until that
manifest exists the live dataset is untouched. ``apply_commit`` then only links and renames:

1. publish videos, data parquet, sidecar record and episodes parquet under new names (hard links,
   never over an existing file) and fsync their directories;
2. ``os.replace`` tasks.parquet and stats.json, then info.json — the commit point — fsyncing meta/;
3. remove the staging directory.

Every intermediate state is loadable by lerobot 0.6.1: published-but-uncounted files only add rows
after ``total_frames`` / episodes after ``total_episodes``, which lerobot never reaches, and an extra
task row is unused. ``apply_commit`` is idempotent, so a crash at any step is finished by fsck.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from storage import layout
from storage.atomic import (
    dumps_json,
    fsync_dir,
    make_dirs,
    publish_no_clobber,
    sync_new_dirs,
    write_file_durable,
)
from storage.dataset import DatasetState, info_dict, load_info, read_json
from storage.errors import DatasetError, storage_error
from storage.features import info_features
from storage.staging import COMMIT_DIR, COMMIT_MANIFEST
from storage.stats import Stats, aggregate, numeric_stats, to_json
from storage.tables import data_table, episode_row, tasks_table, write_parquet
from storage.video import remux


@dataclass
class EpisodeBundle:
    """Everything needed to commit one recorded episode."""

    episode_index: int
    task: str
    length: int
    columns: dict[str, np.ndarray]
    video_sources: dict[str, Path]
    video_stats: dict[str, Stats]
    record: dict[str, Any]


def episode_stats(state: DatasetState, bundle: EpisodeBundle, task_index: int) -> dict[str, Stats]:
    """Stats of every feature (user, video, and lerobot's five defaults) in info.json order."""
    n = bundle.length
    frame_index = np.arange(n)
    defaults = {
        "timestamp": (frame_index / state.fps).astype(np.float32),
        "frame_index": frame_index,
        "episode_index": np.full(n, bundle.episode_index),
        "index": np.arange(state.total_frames, state.total_frames + n),
        "task_index": np.full(n, task_index),
    }
    out: dict[str, Stats] = {}
    for key, spec in state.features.items():
        out[key] = bundle.video_stats[key] if spec.is_video else numeric_stats(bundle.columns[key])
    for key, values in defaults.items():
        out[key] = numeric_stats(values)
    return out


def video_info(state: DatasetState) -> dict[str, Any]:
    return {k: v.get("info") for k, v in state.info["features"].items() if v.get("dtype") == "video"}


def prepare_commit(state: DatasetState, staging: Path, bundle: EpisodeBundle) -> Path:
    """Write the episode's final files and manifest into ``<staging>/commit``; returns the manifest."""
    e = bundle.episode_index
    if e != state.total_episodes:
        raise DatasetError(f"episode {e} cannot follow {state.total_episodes} saved episodes")
    if bundle.length <= 0:
        raise DatasetError("an episode needs at least one frame")
    commit = staging / COMMIT_DIR
    if commit.exists():
        shutil.rmtree(commit)  # an earlier attempt that failed before its manifest: nothing live
    try:
        commit.mkdir()
    except OSError as exc:
        raise storage_error(exc, f"creating {commit}") from exc

    tasks = list(state.tasks)
    new_task = bundle.task not in tasks
    if new_task:
        tasks.append(bundle.task)
    task_index = tasks.index(bundle.task)
    ep_stats = episode_stats(state, bundle, task_index)

    data_loc, meta_loc = state.next_data_loc(), state.next_meta_loc()
    video_locs = {k: state.next_video_loc(k) for k in state.video_keys}
    publish: list[tuple[str, str]] = []
    replace: list[tuple[str, str]] = []

    for key in state.video_keys:
        dst = commit / f"{key}.mp4"
        try:
            written = remux(bundle.video_sources[key], dst, max_frames=bundle.length)
        except OSError as exc:
            raise storage_error(exc, f"writing {dst}") from exc
        if written != bundle.length:
            raise DatasetError(f"{key}: video has {written} frames, episode has {bundle.length}")
        write_file_durable(dst, lambda p: None)  # fsync what remux wrote
        publish.append((dst.name, layout.video_path(key, video_locs[key])))

    table = data_table(state.features, bundle.columns, fps=state.fps, episode_index=e,
                       first_index=state.total_frames, task_index=task_index)
    write_file_durable(commit / "data.parquet", lambda p: write_parquet(table, p))
    publish.append(("data.parquet", layout.data_path(data_loc)))

    write_file_durable(commit / "episode.json", lambda p: p.write_bytes(dumps_json(bundle.record)))
    publish.append(("episode.json", layout.sidecar_episode_path(e)))

    row = episode_row(
        episode_index=e, tasks=[bundle.task], length=bundle.length, data_loc=(data_loc.chunk, data_loc.file),
        from_index=state.total_frames, video_locs={k: (v.chunk, v.file) for k, v in video_locs.items()},
        video_duration_s=bundle.length / state.fps, stats=ep_stats, stats_order=list(ep_stats),
        video_keys=state.video_keys, meta_loc=(meta_loc.chunk, meta_loc.file))
    write_file_durable(commit / "episode.parquet", lambda p: write_parquet(row, p))
    publish.append(("episode.parquet", layout.episodes_path(meta_loc)))

    if new_task:
        write_file_durable(commit / "tasks.parquet", lambda p: write_parquet(tasks_table(tasks), p))
        replace.append(("tasks.parquet", layout.TASKS_PATH))
    merged = ep_stats if not state.stats or state.total_episodes == 0 else {
        k: aggregate([state.stats[k], s]) if k in state.stats else s for k, s in ep_stats.items()}
    write_file_durable(commit / "stats.json", lambda p: p.write_bytes(dumps_json(to_json(merged))))
    replace.append(("stats.json", layout.STATS_PATH))

    info = info_dict(fps=state.fps, features_info=info_features(state.features, video_info(state)),
                     total_episodes=e + 1, total_frames=state.total_frames + bundle.length,
                     total_tasks=len(tasks), robot_type=state.info.get("robot_type"),
                     has_video=bool(state.video_keys))
    write_file_durable(commit / "info.json", lambda p: p.write_bytes(dumps_json(info)))
    replace.append(("info.json", layout.INFO_PATH))  # last: the commit point

    manifest = {"episode_index": e, "length": bundle.length, "publish": publish, "replace": replace}
    path = commit / COMMIT_MANIFEST
    write_file_durable(path, lambda p: p.write_bytes(dumps_json(manifest)))
    fsync_dir(commit)
    return path


def committed_files(manifest: Mapping[str, Any]) -> list[str]:
    return [live for _, live in manifest["publish"]]


def apply_commit(root: Path, staging: Path) -> int:
    """Finish (or resume) a prepared commit; returns its episode index. Idempotent."""
    commit = staging / COMMIT_DIR
    manifest = read_json(commit / COMMIT_MANIFEST)
    e = int(manifest["episode_index"])
    total = int(load_info(root)["total_episodes"])
    if total == e + 1 and not (commit / "info.json").exists():
        _remove_staging(staging)
        return e
    if total != e:
        raise DatasetError(f"{staging}: prepared commit of episode {e} but the dataset has {total} episodes")
    created: list[Path] = []
    parents: set[Path] = set()
    for name, live in manifest["publish"]:
        dst = root / live
        created += make_dirs(dst.parent)
        src = commit / name
        if not src.exists():
            if dst.exists():
                continue
            raise DatasetError(f"{src}: staged file missing and {live} absent")
        publish_no_clobber(src, dst)
        parents.add(dst.parent)
    try:
        sync_new_dirs(created)
        for d in sorted(parents):
            fsync_dir(d)
        for name, live in manifest["replace"]:
            src = commit / name
            if src.exists():
                os.replace(src, root / live)
                fsync_dir((root / live).parent)
    except OSError as exc:
        raise storage_error(exc, f"committing episode {e}") from exc
    _remove_staging(staging)
    return e


def _remove_staging(staging: Path) -> None:
    shutil.rmtree(staging, ignore_errors=True)
    with contextlib.suppress(OSError):
        fsync_dir(staging.parent)

