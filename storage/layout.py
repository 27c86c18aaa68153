"""Paths of a LeRobot v3.0 dataset and of the Reflex Station sidecar and staging areas.

Live layout (what lerobot reads): ``meta/info.json``, ``meta/stats.json``, ``meta/tasks.parquet``,
``meta/episodes/chunk-XXX/file-XXX.parquet``, ``data/chunk-XXX/file-XXX.parquet`` and
``videos/<key>/chunk-XXX/file-XXX.mp4``. The writer gives every episode its OWN data, video and
episodes-metadata file (the format allows any number of files; lerobot's ``resume`` does the same),
so saving an episode only adds files and never rewrites a saved one.

Sidecar (ignored by lerobot): ``meta/reflex_station.json`` (dataset-level: schema owner, enum code
maps, camera timing links, encoder), ``meta/reflex_station/episodes/chunk-XXX/episode-XXXXXX.json``
(one immutable record per episode: collection metadata and the recording report) and
``meta/reflex_station/deleted.json`` (deletes still pending, replaced atomically) and
``meta/reflex_station/compactions.json`` (each delete / restore / purge's episode map, ``storage.compact``).
The trash lives beside the dataset folder, ``.<name>.trash/`` (``storage.trash``).
Staging (never read by lerobot): ``.staging/episode-XXXXXX/``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
SIDECAR_PATH = "meta/reflex_station.json"
SIDECAR_EPISODE_PATH = "meta/reflex_station/episodes/chunk-{chunk:03d}/episode-{episode:06d}.json"
DELETED_PATH = "meta/reflex_station/deleted.json"
STAGING_DIR = ".staging"
LOCK_PATH = ".reflex-station.lock"
SIDECAR_FORMAT = "reflex-station-dataset"
SIDECAR_VERSION = 1


@dataclass(frozen=True, slots=True, order=True)
class FileLoc:
    """A (chunk, file) pair as lerobot numbers files."""

    chunk: int
    file: int

    def next(self, chunks_size: int = CHUNKS_SIZE) -> FileLoc:
        """lerobot's ``update_chunk_file_indices``: file 0..chunks_size-1, then the next chunk."""
        if self.file + 1 >= chunks_size:
            return FileLoc(self.chunk + 1, 0)
        return FileLoc(self.chunk, self.file + 1)


FIRST = FileLoc(0, 0)


def data_path(loc: FileLoc) -> str:
    return DATA_PATH.format(chunk_index=loc.chunk, file_index=loc.file)


def video_path(key: str, loc: FileLoc) -> str:
    return VIDEO_PATH.format(video_key=key, chunk_index=loc.chunk, file_index=loc.file)


def episodes_path(loc: FileLoc) -> str:
    return EPISODES_PATH.format(chunk_index=loc.chunk, file_index=loc.file)


def sidecar_episode_path(episode: int) -> str:
    return SIDECAR_EPISODE_PATH.format(chunk=episode // CHUNKS_SIZE, episode=episode)


def staging_episode_dir(root: Path, episode: int) -> Path:
    return root / STAGING_DIR / f"episode-{episode:06d}"
