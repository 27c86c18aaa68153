"""Loading a dataset's committed state from disk (shared by the writer, the reader and fsck).

``meta/info.json`` is the commit point: an episode exists when ``info.total_episodes`` counts it.
Episode files beyond that count (left by a save interrupted before its last step) are reported as
``uncommitted_rows`` and ignored by every reader; lerobot ignores them too (it indexes by position
up to ``total_frames`` and only checks the files of episodes ``0..total_episodes-1``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from storage import layout
from storage.errors import NotADatasetError, UnsupportedVersionError
from storage.features import FeatureSpec, specs_from_info
from storage.layout import FileLoc
from storage.stats import Stats, from_json
from storage.tables import read_tasks


@dataclass
class DatasetState:
    root: Path
    info: dict[str, Any]
    features: dict[str, FeatureSpec]
    tasks: list[str]
    episodes: list[dict[str, Any]]
    uncommitted_rows: list[dict[str, Any]] = field(default_factory=list)
    stats: dict[str, Stats] | None = None
    sidecar: dict[str, Any] | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def total_episodes(self) -> int:
        return int(self.info["total_episodes"])

    @property
    def total_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def video_keys(self) -> list[str]:
        return [k for k, s in self.features.items() if s.is_video]

    def next_data_loc(self) -> FileLoc:
        return _next(self.episodes, "data/chunk_index", "data/file_index", self.chunks_size)

    def next_meta_loc(self) -> FileLoc:
        return _next(self.episodes, "meta/episodes/chunk_index", "meta/episodes/file_index", self.chunks_size)

    def next_video_loc(self, key: str) -> FileLoc:
        return _next(self.episodes, f"videos/{key}/chunk_index", f"videos/{key}/file_index", self.chunks_size)

    @property
    def chunks_size(self) -> int:
        return int(self.info.get("chunks_size", layout.CHUNKS_SIZE))


def _next(rows: list[dict[str, Any]], chunk_col: str, file_col: str, chunks_size: int) -> FileLoc:
    """The file after the last one any episode uses (lerobot's resume rule: always a new file)."""
    locs = [FileLoc(int(r[chunk_col]), int(r[file_col])) for r in rows if r.get(chunk_col) is not None]
    return max(locs).next(chunks_size) if locs else layout.FIRST


def read_json(path: Path) -> Any:
    with path.open("rb") as f:
        return json.load(f)


def is_reflex_dataset(root: Path) -> bool:
    return (root / layout.SIDECAR_PATH).is_file()


def load_info(root: Path) -> dict[str, Any]:
    path = root / layout.INFO_PATH
    if not root.is_dir():
        raise NotADatasetError(f"{root}: no such directory")
    if not path.is_file():
        raise NotADatasetError(f"{root}: not a LeRobot v3.0 / Reflex Station dataset (no {layout.INFO_PATH})")
    try:
        info = read_json(path)
    except (OSError, ValueError) as exc:
        raise NotADatasetError(f"{path}: unreadable ({exc})") from None
    if not isinstance(info, dict) or "features" not in info or "fps" not in info:
        raise NotADatasetError(f"{path}: not a LeRobot info.json (no features/fps)")
    version = str(info.get("codebase_version", ""))
    if version != layout.CODEBASE_VERSION:
        hint = " (convert it with python -m lerobot.scripts.convert_dataset_v21_to_v30)" \
            if version.startswith("v2") else ""
        raise UnsupportedVersionError(f"{root}: codebase_version {version!r}, only "
                                      f"{layout.CODEBASE_VERSION} is supported{hint}")
    return info


def episode_meta_files(root: Path) -> list[Path]:
    return sorted((root / "meta" / "episodes").glob("*/*.parquet"))


def read_episode_rows(root: Path, with_stats: bool = False) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for path in episode_meta_files(root):
        schema = pq.read_schema(path)
        cols = [n for n in schema.names if with_stats or not n.startswith("stats/")]
        rows += pq.read_table(path, columns=cols).to_pylist()
    return rows


def load_state(root: Path, *, with_stats: bool = True) -> DatasetState:
    """Read info, tasks, episodes metadata, stats and the sidecar (raises ``NotADatasetError``)."""
    root = Path(root)
    info = load_info(root)
    sidecar = read_json(root / layout.SIDECAR_PATH) if is_reflex_dataset(root) else None
    timing = (sidecar or {}).get("camera_timing", {})
    features = specs_from_info(info["features"], timing)
    tasks = read_tasks(root / layout.TASKS_PATH) if (root / layout.TASKS_PATH).is_file() else []
    rows = read_episode_rows(root)
    total = int(info.get("total_episodes", 0))
    state = DatasetState(root, info, features, tasks, rows[:total], rows[total:], sidecar=sidecar)
    if [r["episode_index"] for r in state.episodes] != list(range(len(state.episodes))):
        state.problems.append("meta/episodes rows are not episodes 0..N-1 in order")
    if len(state.episodes) < total:
        state.problems.append(f"info.json counts {total} episodes but meta/episodes has {len(rows)} rows")
    if with_stats and (root / layout.STATS_PATH).is_file():
        try:
            state.stats = from_json(read_json(root / layout.STATS_PATH))
        except (OSError, ValueError) as exc:
            state.problems.append(f"meta/stats.json unreadable: {exc}")
    return state


def info_dict(*, fps: int, features_info: Mapping[str, Any], total_episodes: int, total_frames: int,
              total_tasks: int, robot_type: str | None, has_video: bool) -> dict[str, Any]:
    """info.json in lerobot 0.6.1's key order."""
    return {
        "codebase_version": layout.CODEBASE_VERSION,
        "fps": fps,
        "features": dict(features_info),
        "total_episodes": total_episodes,
        "total_frames": total_frames,
        "total_tasks": total_tasks,
        "chunks_size": layout.CHUNKS_SIZE,
        "data_files_size_in_mb": layout.DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": layout.VIDEO_FILES_SIZE_IN_MB,
        "data_path": layout.DATA_PATH,
        "video_path": layout.VIDEO_PATH if has_video else None,
        "robot_type": robot_type,
        "splits": {"train": f"0:{total_episodes}"},
    }
