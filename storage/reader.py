"""Read datasets we (or lerobot) wrote: episodes with their metadata, frame rows, decoded video.

Only committed episodes (``0..info.total_episodes-1``) are visible. A delete moves the episode to the
trash (``storage.trash``), out of the files; one still pending (marked while an episode was being
recorded) is listed with ``deleted=True`` (filter with ``episodes(include_deleted=False)``) and lerobot
still sees it until the save after which it leaves — pass ``active_episode_indices()`` as lerobot's
``episodes=`` / ``--dataset.episodes`` to skip it meanwhile.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from storage import layout
from storage.dataset import load_state, read_episode_rows, read_json
from storage.errors import DatasetError, EpisodeIndexError
from storage.features import FeatureSpec
from storage.metadata import EpisodeMetadata
from storage.tables import stats_from_row, table_columns
from storage.video import decode_rgb
from storage.writer import load_deleted


@dataclass(frozen=True, slots=True)
class VideoRef:
    path: Path
    from_s: float
    to_s: float


@dataclass(frozen=True, eq=False)
class EpisodeInfo(Mapping[str, Any]):
    """One saved episode. ``metadata``/``report`` come from the sidecar record (None for episodes a
    plain lerobot recorder wrote).

    It is also a read-only mapping over ``record()`` — the flat, JSON-friendly view the SQLite index
    consumes: ``episode_index, length, task, tasks, duration_s, deleted, dropped_frames`` (frames the
    writer refused), ``camera_frames_dropped``, ``recovered`` and the metadata fields
    (``collection_mode, operator, object, condition, seed, software_version, station_config, extra``).
    """

    index: int
    length: int
    task: str
    tasks: tuple[str, ...]
    from_index: int
    to_index: int
    duration_s: float
    data_path: Path
    videos: dict[str, VideoRef]
    metadata: EpisodeMetadata | None
    report: dict[str, Any] | None
    deleted: bool
    deletion: dict[str, Any] | None

    def record(self) -> dict[str, Any]:
        report = self.report or {}
        cameras = report.get("cameras") or {}
        out: dict[str, Any] = {
            "episode_index": self.index, "length": self.length, "task": self.task, "tasks": list(self.tasks),
            "duration_s": self.duration_s, "deleted": self.deleted,
            "dropped_frames": int(report.get("refused_frames", 0)),
            "camera_frames_dropped": int(sum(int(c.get("dropped", 0)) for c in cameras.values())),
            "recovered": bool(report.get("recovered", False)),
        }
        if self.metadata is not None:
            out.update(self.metadata.to_json())
        return out

    def __getitem__(self, key: str) -> Any:
        return self.record()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.record())

    def __len__(self) -> int:
        return len(self.record())


class DatasetReader:
    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self._state = load_state(self.root)
        self._deleted = load_deleted(self.root)

    @property
    def fps(self) -> int:
        return self._state.fps

    @property
    def features(self) -> dict[str, FeatureSpec]:
        return dict(self._state.features)

    @property
    def video_keys(self) -> list[str]:
        return self._state.video_keys

    @property
    def total_episodes(self) -> int:
        return self._state.total_episodes

    @property
    def total_frames(self) -> int:
        return self._state.total_frames

    @property
    def tasks(self) -> list[str]:
        return list(self._state.tasks)

    @property
    def info(self) -> dict[str, Any]:
        return dict(self._state.info)

    @property
    def stats(self) -> dict[str, Any] | None:
        return self._state.stats

    @property
    def sidecar(self) -> dict[str, Any] | None:
        return self._state.sidecar

    def enum_names(self, key: str) -> list[str] | None:
        """Code → name list of an enum feature (e.g. ``reflex.state``), None if it is not one."""
        names = ((self._state.sidecar or {}).get("enums") or {}).get(key)
        return list(names) if names is not None else None

    def decode_enum(self, key: str, codes: np.ndarray) -> list[str]:
        names = self.enum_names(key)
        if names is None:
            raise DatasetError(f"{key!r} is not an enum feature")
        return [names[int(c)] for c in np.asarray(codes).reshape(-1)]

    def _row(self, episode: int) -> dict[str, Any]:
        if isinstance(episode, bool) or not isinstance(episode, int | np.integer) \
                or not 0 <= int(episode) < self.total_episodes:
            raise EpisodeIndexError(f"no episode {episode!r}: the dataset has {self.total_episodes} episodes")
        return self._state.episodes[int(episode)]

    def episode(self, episode: int) -> EpisodeInfo:
        row = self._row(episode)
        e = int(row["episode_index"])
        videos = {}
        for key in self.video_keys:
            loc = layout.FileLoc(int(row[f"videos/{key}/chunk_index"]), int(row[f"videos/{key}/file_index"]))
            videos[key] = VideoRef(self.root / layout.video_path(key, loc),
                                   float(row[f"videos/{key}/from_timestamp"]),
                                   float(row[f"videos/{key}/to_timestamp"]))
        record_path = self.root / layout.sidecar_episode_path(e)
        record = read_json(record_path) if record_path.is_file() else None
        tasks = tuple(row.get("tasks") or ())
        task = record["task"] if record else (tasks[0] if tasks else "")
        data_loc = layout.FileLoc(int(row["data/chunk_index"]), int(row["data/file_index"]))
        return EpisodeInfo(
            index=e, length=int(row["length"]), task=task, tasks=tasks,
            from_index=int(row["dataset_from_index"]), to_index=int(row["dataset_to_index"]),
            duration_s=int(row["length"]) / self.fps, data_path=self.root / layout.data_path(data_loc),
            videos=videos, metadata=EpisodeMetadata.from_json(record["metadata"]) if record else None,
            report=record.get("report") if record else None, deleted=e in self._deleted,
            deletion=self._deleted.get(e))

    def episodes(self, include_deleted: bool = True) -> list[EpisodeInfo]:
        eps = [self.episode(i) for i in range(self.total_episodes)]
        return eps if include_deleted else [e for e in eps if not e.deleted]

    def active_episode_indices(self) -> list[int]:
        return [i for i in range(self.total_episodes) if i not in self._deleted]

    def episode_stats(self) -> list[dict[str, dict[str, np.ndarray]]]:
        """Each committed episode's own per-feature stats (``meta/episodes`` ``stats/...`` columns)."""
        rows = read_episode_rows(self.root, with_stats=True)[: self.total_episodes]
        return [stats_from_row(row) for row in rows]

    def frames(self, episode: int) -> dict[str, np.ndarray]:
        """Every parquet column of the episode: (N,) for scalar features, (N, D) for vectors."""
        info = self.episode(episode)
        table = pq.read_table(info.data_path, filters=[("episode_index", "=", info.index)])
        cols = table_columns(table)
        if len(cols["index"]) != info.length:
            raise DatasetError(
                f"episode {info.index}: {len(cols['index'])} data rows, expected {info.length}")
        return cols

    def video_path_and_range(self, episode: int, key: str) -> tuple[Path, float, float]:
        """The MP4 holding ``key`` of the episode, and the episode's [from, to) seconds inside it."""
        info = self.episode(episode)
        if key not in info.videos:
            raise DatasetError(f"{key!r} is not a video feature (videos: {self.video_keys})")
        ref = info.videos[key]
        return ref.path, ref.from_s, ref.to_s

    def video_frames(self, episode: int, key: str) -> Iterator[np.ndarray]:
        """Decoded HxWx3 uint8 RGB frames of the episode, in order (exactly ``length`` of them)."""
        path, start, end = self.video_path_and_range(episode, key)
        for _, image in decode_rgb(path, start, end):
            yield image

    def video_array(self, episode: int, key: str) -> np.ndarray:
        frames = list(self.video_frames(episode, key))
        return np.stack(frames) if frames else np.zeros((0, *self.features[key].shape), np.uint8)
