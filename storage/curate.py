"""Export a screened selection of episodes as a new LeRobot v3.0 dataset (``export_selection``).

The selected source episodes are replayed, in the order given, through ``DatasetWriter`` into a
fresh dataset with the source's features, fps, robot type, enums and video settings: parquet values
are copied exactly, camera frames are decoded and re-encoded (one generation of lossy video coding),
and each episode keeps its task and recording metadata plus ``extra["curated_from"]`` naming its
source dataset and episode. ``meta/curated_selection.json`` records the selection rule and the
source-to-new episode mapping; lerobot ignores unknown files under ``meta/``.

The dataset is built in a hidden sibling directory and renamed onto ``dest_root`` only when complete,
so ``dest_root`` is either absent or a whole curated dataset, never a partial one.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any

from storage.atomic import fsync_dir, replace_json_atomic
from storage.errors import DatasetError
from storage.features import DEFAULT_FEATURES
from storage.metadata import EpisodeMetadata
from storage.reader import DatasetReader
from storage.video import VideoConfig
from storage.writer import DatasetWriter

SELECTION_PATH = "meta/curated_selection.json"
SELECTION_FORMAT = "reflex-station-curated-selection"
SELECTION_VERSION = 1
_VIDEO_FIELDS = ("codec", "crf", "preset", "gop", "pix_fmt", "queue_frames", "threads")


@dataclass(frozen=True, slots=True)
class CuratedExport:
    root: Path
    source_root: Path
    source_episode_indices: tuple[int, ...]  # source index of new episode 0, 1, ...
    frames: int


def _video_config(sidecar: Mapping[str, Any] | None) -> VideoConfig:
    """The source's encoder settings (so the curated videos match it), defaults where unknown."""
    saved = (sidecar or {}).get("video") or {}
    known = {k: saved[k] for k in _VIDEO_FIELDS if saved.get(k) is not None}
    config = replace(VideoConfig(), **known)
    config.validate()
    return config


def _wait_for_room(writer: DatasetWriter, limit: int, sleep: Callable[[float], None]) -> None:
    # Offline copy: wait for the encoders instead of letting add_frame refuse (and count) frames.
    while any(depth >= limit for depth in writer.recording_status().queue_depths.values()):
        sleep(0.002)


def export_selection(
    source_root: Path | str,
    episode_indices: Sequence[int],
    dest_root: Path | str,
    rule: Mapping[str, Any],
    *,
    now: datetime | None = None,
    sleep: Callable[[float], None] = time.sleep,
    drop_video_keys: Sequence[str] = (),
    on_progress: Callable[[int, int], None] | None = None,
) -> CuratedExport:
    """Write ``episode_indices`` of ``source_root`` as a new dataset at ``dest_root`` with ``rule``.

    ``drop_video_keys``: camera streams left out (with their seq/time columns), e.g. the tactile
    videos for a tactile-free policy. ``on_progress(frames_done, frames_total)`` after each episode.
    """
    source = Path(source_root).resolve()
    dest = Path(dest_root).resolve()
    indices = [int(i) for i in episode_indices]
    if not indices:
        raise DatasetError("a curated dataset needs at least one episode")
    if len(set(indices)) != len(indices):
        raise DatasetError(f"episode indices repeat: {indices}")
    if dest.exists():
        raise DatasetError(f"{dest} exists; a curated dataset is written to a new directory")
    if source == dest or source in dest.parents:
        raise DatasetError(f"{dest} is inside the source dataset {source}")
    try:
        json.dumps(dict(rule))
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"the selection rule is not JSON: {exc}") from None

    reader = DatasetReader(source)
    episodes = [reader.episode(i) for i in indices]  # raises EpisodeIndexError for unknown indices
    deleted = [e.index for e in episodes if e.deleted]
    if deleted:
        raise DatasetError(f"episodes {deleted} are soft-deleted in {source}")
    unknown = sorted(set(drop_video_keys) - set(reader.video_keys))
    if unknown:
        raise DatasetError(f"cannot drop {unknown}: not video streams of {source}")
    dropped = set(drop_video_keys)
    for key in drop_video_keys:
        spec = reader.features[key]
        dropped.update(k for k in (spec.seq_key, spec.time_key) if k)
    features = {k: v for k, v in reader.features.items() if k not in dropped}
    video_keys = [k for k in reader.video_keys if k not in dropped]
    columns = [k for k in features if k not in DEFAULT_FEATURES and k not in video_keys]
    total_frames = sum(e.length for e in episodes)
    sidecar = reader.sidecar or {}
    video = _video_config(sidecar)

    dest.parent.mkdir(parents=True, exist_ok=True)
    work = dest.parent / f".{dest.name}.partial-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)  # a leftover of an earlier crashed export by this pid
    frames = 0
    try:
        with DatasetWriter(work, features, fps=reader.fps, robot_type=reader.info.get("robot_type"),
                           video=video, enums=sidecar.get("enums") or {}) as writer:
            for new_index, episode in enumerate(episodes):
                meta = episode.metadata or EpisodeMetadata()
                origin = {"dataset": str(source), "episode_index": episode.index}
                meta = replace(meta, extra={**meta.extra, "curated_from": origin})
                writer.start_episode(episode.task, meta)
                values = reader.frames(episode.index)
                streams = {key: reader.video_frames(episode.index, key) for key in video_keys}
                for t in range(episode.length):
                    frame: dict[str, Any] = {key: values[key][t] for key in columns}
                    for key, stream in streams.items():
                        frame[key] = next(stream)
                    _wait_for_room(writer, video.queue_frames, sleep)
                    result = writer.add_frame(frame)
                    if not result.accepted:
                        raise DatasetError(f"episode {episode.index} frame {t} was refused by {result}")
                report = writer.save_episode()
                if (report.episode_index, report.length) != (new_index, episode.length):
                    raise DatasetError(f"episode {episode.index}: saved as #{report.episode_index} with "
                                       f"{report.length} of {episode.length} frames")
                frames += episode.length
                if on_progress is not None:
                    on_progress(frames, total_frames)
        record = {
            "format": SELECTION_FORMAT,
            "version": SELECTION_VERSION,
            "created_at": now.isoformat() if now is not None else None,
            "rule": dict(rule),
            "source_dataset": str(source),
            "source_codebase_version": reader.info.get("codebase_version"),
            "dropped_video_keys": sorted(drop_video_keys),
            "episodes": [{"episode_index": new, "source_episode_index": e.index, "length": e.length,
                          "task": e.task} for new, e in enumerate(episodes)],
        }
        replace_json_atomic(work / SELECTION_PATH, record)
        os.rename(work, dest)  # fails if dest appeared meanwhile: never merges into another dataset
        fsync_dir(dest.parent)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return CuratedExport(dest, source, tuple(indices), frames)


def read_selection_record(root: Path | str) -> dict[str, Any]:
    """The ``meta/curated_selection.json`` of a curated dataset."""
    path = Path(root) / SELECTION_PATH
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{root} is not a curated dataset (no {SELECTION_PATH})") from None
