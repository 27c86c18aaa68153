"""Training data from the station's LeRobot v3.0 datasets.

* ``resolve_source``: a dataset by path or name (``DATA_DIR/datasets/NAME`` or the index's name), an
  optional screened selection from the index (``curated_selections``) restricting its episodes.
  Episodes flagged ``interrupted`` (partial episodes recovered after a crash or kill: the sidecar
  record says ``recovered``, which the index mirrors) are left out unless ``include_interrupted``.
* ``check_dataset``: clear errors for a missing stream, a wrong state/action shape, an empty dataset.
* ``split_episodes``: an episode-level train/validation split under a seed.
* ``Normalization``: mean/std of state and action aggregated from the training episodes' per-episode
  stats in ``meta/episodes`` (the dataset's own stats, lerobot's aggregation), camera mean/std from
  the dataset's image stats (ImageNet's with pretrained backbone weights, as lerobot does).
* ``FrameCache``: every (episode, camera) decoded once per resolution with PyAV and resized
  (OpenCV INTER_AREA) into a uint8 memory-mapped file, reused by every later run and seed.
* ``ChunkSampler``: batches of (state_t, images_t, actions_t..t+k-1, pad mask) for uniformly drawn
  frames, from a seeded NumPy generator whose state is checkpointed.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from policy.config import PolicyConfig
from storage import stats as stats_mod
from storage.errors import DatasetError
from storage.reader import DatasetReader

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
STD_FLOOR = 1e-3  # a constant channel (a locked joint) must not divide by ~0; in its physical unit


class DataError(ValueError):
    """The dataset or selection cannot be trained on (message says why)."""


@dataclass(frozen=True)
class DataSource:
    root: Path
    episodes: tuple[int, ...]  # active (non-deleted) episodes to use, dataset order
    selection_id: int | None = None
    name: str = ""
    interrupted_excluded: tuple[int, ...] = ()  # interrupted episodes left out (include_interrupted=False)


def resolve_source(dataset: str, *, data_dir: str | Path = "station-data", db_url: str | None = None,
                   selection: int | None = None, include_interrupted: bool = False) -> DataSource:
    """Find the dataset (a path, ``DATA_DIR/datasets/NAME``, or a name in the index) and its episodes
    (without interrupted ones unless ``include_interrupted``)."""
    data_dir = Path(data_dir)
    url = db_url
    candidate = Path(dataset)
    root: Path | None = None
    if (candidate / "meta" / "info.json").is_file():
        root = candidate
    elif (data_dir / "datasets" / dataset / "meta" / "info.json").is_file():
        root = data_dir / "datasets" / dataset
    elif url or (data_dir / "index.sqlite").is_file() or selection is not None:
        root = _root_from_index(dataset, url or _default_url(data_dir))
    if root is None:
        raise DataError(f"dataset {dataset!r} not found (not a dataset path, not under "
                        f"{data_dir / 'datasets'}, and no index at {data_dir / 'index.sqlite'})")
    try:
        reader = DatasetReader(root)
    except DatasetError as exc:
        raise DataError(f"dataset {root}: {exc}") from exc
    episodes = tuple(reader.active_episode_indices())
    interrupted = set(interrupted_episodes(reader))
    if selection is not None:
        chosen, flagged = _selection_episodes(selection, root, url or _default_url(data_dir), set(episodes))
        episodes, interrupted = chosen, interrupted | flagged
    excluded = () if include_interrupted else tuple(e for e in episodes if e in interrupted)
    episodes = tuple(e for e in episodes if e not in excluded)
    return DataSource(root=root.resolve(), episodes=episodes, selection_id=selection, name=root.name,
                      interrupted_excluded=excluded)


def interrupted_episodes(reader: DatasetReader) -> list[int]:
    """Episodes recovered from a crash or kill (their sidecar record's report says ``recovered``)."""
    return [e for e in range(reader.total_episodes) if (reader.episode(e).report or {}).get("recovered")]


def _default_url(data_dir: Path) -> str:
    from storage.index.db import default_url

    return default_url(data_dir)


def _index(url: str) -> Any:  # an IndexDB, opened without migrating
    from storage.index.db import IndexDatabaseError
    from storage.index.schema import open_index

    try:
        return open_index(url, migrate=False)
    except IndexDatabaseError as exc:
        raise DataError(f"index {url}: {exc}") from exc


def _root_from_index(name: str, url: str) -> Path | None:
    from sqlalchemy import select

    from storage.index.models import Dataset

    with _index(url) as db, db.session() as s:
        rows = s.scalars(select(Dataset).where(Dataset.name == name)).all()
    if len(rows) > 1:
        raise DataError(f"dataset name {name!r} is ambiguous in the index: "
                        f"{', '.join(r.root_path for r in rows)}; pass a path")
    return Path(rows[0].root_path) if rows else None


def _selection_episodes(selection: int, root: Path, url: str, active: set[int]
                        ) -> tuple[tuple[int, ...], set[int]]:
    """The selection's episode indices in ``root``, and those of them the index flags interrupted."""
    from sqlalchemy import select

    from storage.index.adjudication import CuratedSelection
    from storage.index.models import Dataset, Episode
    from storage.index.reindex import root_key

    with _index(url) as db, db.session() as s:
        sel = s.get(CuratedSelection, selection)
        if sel is None:
            raise DataError(f"selection {selection} not found in the index {url}")
        ids = list(sel.selected_episode_ids)
        rows = s.execute(select(Episode.id, Episode.episode_index, Dataset.root_path, Episode.interrupted)
                         .join(Dataset, Episode.dataset_id == Dataset.id).where(Episode.id.in_(ids))).all()
    by_id = {r.id: (r.episode_index, r.root_path) for r in rows}
    flagged = {r.episode_index for r in rows if r.interrupted}
    key = root_key(root)
    others = sorted({p for _, p in by_id.values() if p != key})
    if others:
        raise DataError(f"selection {selection} also holds episodes of {', '.join(others)}; export it "
                        f"as one curated dataset and train on that")
    chosen = sorted(idx for idx, _ in by_id.values())
    gone = [i for i in chosen if i not in active]
    if gone:
        raise DataError(f"selection {selection}: episodes {gone} of {root} are deleted or missing")
    if not chosen:
        raise DataError(f"selection {selection} selects no episode of {root}")
    return tuple(chosen), flagged


def check_dataset(reader: DatasetReader, cfg: PolicyConfig, episodes: Sequence[int]) -> None:
    """Raise ``DataError`` unless the dataset has every stream the policy reads, in the right shape."""
    feats = reader.features
    for key, dim in ((cfg.state_key, cfg.state_dim), (cfg.action_key, cfg.action_dim)):
        if key not in feats:
            raise DataError(f"dataset {reader.root} has no {key!r} feature")
        if tuple(feats[key].shape) != (dim,):
            raise DataError(f"dataset {reader.root}: {key!r} has shape {tuple(feats[key].shape)}, "
                            f"the policy needs ({dim},)")
    for key in cfg.camera_keys:
        if key not in reader.video_keys:
            raise DataError(f"dataset {reader.root} lacks the video stream {key!r} that inputs="
                            f"{cfg.inputs!r} needs (it has {reader.video_keys})")
    if not episodes:
        raise DataError(f"dataset {reader.root} has no episode to train on")
    if sum(reader.episode(e).length for e in episodes) == 0:
        raise DataError(f"dataset {reader.root}: the episodes hold no frame")
    if len(episodes) < 2:
        raise DataError(f"dataset {reader.root}: {len(episodes)} episode; the train/validation split "
                        "needs at least 2")


def split_episodes(episodes: Sequence[int], seed: int, val_fraction: float) -> tuple[list[int], list[int]]:
    """(train, val) episode lists; at least one of each; both sorted."""
    eps = sorted(episodes)
    n_val = min(len(eps) - 1, max(1, round(val_fraction * len(eps))))
    order = np.random.default_rng(seed).permutation(len(eps))
    val = sorted(eps[i] for i in order[:n_val])
    return [e for e in eps if e not in val], val


# --- normalization -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Normalization:
    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    image_mean: dict[str, np.ndarray]  # per camera, (3,) in [0, 1]
    image_std: dict[str, np.ndarray]
    source: str = "dataset stats"

    def to_json(self) -> dict[str, Any]:
        return {
            "state": {"mean": self.state_mean.tolist(), "std": self.state_std.tolist()},
            "action": {"mean": self.action_mean.tolist(), "std": self.action_std.tolist()},
            "images": {k: {"mean": self.image_mean[k].tolist(), "std": self.image_std[k].tolist()}
                       for k in self.image_mean},
            "std_floor": STD_FLOOR, "source": self.source,
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Normalization:
        arr = lambda v: np.asarray(v, dtype=np.float32)  # noqa: E731
        return Normalization(arr(d["state"]["mean"]), arr(d["state"]["std"]), arr(d["action"]["mean"]),
                             arr(d["action"]["std"]), {k: arr(v["mean"]) for k, v in d["images"].items()},
                             {k: arr(v["std"]) for k, v in d["images"].items()}, d.get("source", ""))


def compute_normalization(reader: DatasetReader, cfg: PolicyConfig, episodes: Sequence[int]) -> Normalization:
    all_stats = reader.episode_stats()
    per_episode = [all_stats[e] for e in episodes]
    numeric = stats_mod.aggregate_all([{k: s[k] for k in (cfg.state_key, cfg.action_key) if k in s}
                                       for s in per_episode])
    if cfg.state_key not in numeric or cfg.action_key not in numeric:
        raise DataError(f"dataset {reader.root} carries no per-episode stats for state/action")

    def mean_std(key: str) -> tuple[np.ndarray, np.ndarray]:
        s = numeric[key]
        return (np.asarray(s["mean"], np.float32).reshape(-1),
                np.maximum(np.asarray(s["std"], np.float32).reshape(-1), STD_FLOOR).astype(np.float32))

    sm, ss = mean_std(cfg.state_key)
    am, as_ = mean_std(cfg.action_key)
    image_mean, image_std = {}, {}
    dataset_stats = reader.stats or {}
    source = "dataset stats"
    for key in cfg.camera_keys:
        if cfg.backbone_weights or key not in dataset_stats:
            image_mean[key] = np.asarray(IMAGENET_MEAN, np.float32)
            image_std[key] = np.asarray(IMAGENET_STD, np.float32)
            source = "dataset stats; ImageNet image stats"
        else:
            image_mean[key] = np.asarray(dataset_stats[key]["mean"], np.float32).reshape(3)
            image_std[key] = np.maximum(np.asarray(dataset_stats[key]["std"], np.float32).reshape(3), 1e-3)
    return Normalization(sm, ss, am, as_, image_mean, image_std, source)


def dataset_fingerprint(reader: DatasetReader, episodes: Sequence[int]) -> dict[str, Any]:
    """What a checkpoint was trained on: a digest of info.json, the stats and the used episodes."""
    h = hashlib.sha256()
    h.update(json.dumps(reader.info, sort_keys=True).encode())
    h.update(json.dumps(reader.stats or {}, sort_keys=True, default=str).encode())
    used = []
    for e in episodes:
        info = reader.episode(e)
        used.append([e, info.length, info.from_index, info.to_index])
    h.update(json.dumps(used).encode())
    return {"root": str(reader.root.resolve()), "name": reader.root.name, "sha256": h.hexdigest(),
            "codebase_version": reader.info.get("codebase_version"), "fps": reader.fps,
            "total_episodes": reader.total_episodes, "total_frames": reader.total_frames}


# --- frame cache ---------------------------------------------------------------------------------------

def resize_rgb(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """The one resize used in training and at inference (HxWx3 uint8 → height x width x 3 uint8)."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 RGB image, got shape {image.shape}")
    if image.shape[:2] == (height, width):
        return np.ascontiguousarray(image, dtype=np.uint8)
    return cv2.resize(np.asarray(image, np.uint8), (width, height), interpolation=cv2.INTER_AREA)


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "reflex-station" / "frames"


@dataclass
class FrameCache:
    """uint8 (N, H, W, 3) memory maps per (dataset, episode, camera, resolution), built on first use."""

    root: Path
    height: int
    width: int
    decoded_frames: int = 0  # frames decoded by this instance (0 when everything was cached)
    _maps: dict[tuple[int, str], np.ndarray] = field(default_factory=dict)

    def path(self, reader: DatasetReader, episode: int, key: str) -> Path:
        info = reader.episode(episode)
        ref = info.videos[key]
        ident = json.dumps([str(reader.root.resolve()), episode, key, info.length, round(ref.from_s, 6),
                            round(ref.to_s, 6), str(ref.path.relative_to(reader.root))])
        digest = hashlib.sha256(ident.encode()).hexdigest()[:24]
        return self.root / f"{self.height}x{self.width}" / f"{digest}.u8"

    def get(self, reader: DatasetReader, episode: int, key: str) -> np.ndarray:
        if (episode, key) in self._maps:
            return self._maps[(episode, key)]
        n = reader.episode(episode).length
        shape = (n, self.height, self.width, 3)
        path = self.path(reader, episode, key)
        if not (path.is_file() and path.stat().st_size == int(np.prod(shape))):
            self._build(reader, episode, key, path, shape)
        arr = np.memmap(path, dtype=np.uint8, mode="r", shape=shape)
        self._maps[(episode, key)] = arr
        return arr

    def _build(self, reader: DatasetReader, episode: int, key: str, path: Path,
               shape: tuple[int, ...]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        out = np.memmap(tmp, dtype=np.uint8, mode="w+", shape=shape)
        count = 0
        try:
            for image in reader.video_frames(episode, key):
                if count >= shape[0]:
                    break
                out[count] = resize_rgb(image, self.height, self.width)
                count += 1
            if count != shape[0]:
                raise DataError(f"{reader.root}: episode {episode} {key}: {count} video frames decoded, "
                                f"{shape[0]} expected")
            out.flush()
            del out
            os.replace(tmp, path)  # whole file or none: a killed run leaves only a .tmp
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self.decoded_frames += count


# --- batches -------------------------------------------------------------------------------------------

@dataclass
class EpisodeArrays:
    state: np.ndarray  # (N, state_dim) float32, normalized
    action: np.ndarray  # (N, action_dim) float32, normalized
    images: dict[str, np.ndarray]  # key -> (N, H, W, 3) uint8 memmap


@dataclass
class Batch:
    state: np.ndarray  # (B, S) float32 normalized
    images: dict[str, np.ndarray]  # (B, H, W, 3) uint8
    actions: np.ndarray  # (B, k, A) float32 normalized (0 where padded)
    action_is_pad: np.ndarray  # (B, k) bool


def load_episode_arrays(reader: DatasetReader, cfg: PolicyConfig, norm: Normalization, cache: FrameCache,
                        episodes: Sequence[int]) -> dict[int, EpisodeArrays]:
    out = {}
    for e in episodes:
        cols = reader.frames(e)
        state = (np.asarray(cols[cfg.state_key], np.float32) - norm.state_mean) / norm.state_std
        action = (np.asarray(cols[cfg.action_key], np.float32) - norm.action_mean) / norm.action_std
        images = {k: cache.get(reader, e, k) for k in cfg.camera_keys}  # only the streams the policy reads
        out[e] = EpisodeArrays(state.astype(np.float32), action.astype(np.float32), images)
    return out


def make_batch(arrays: dict[int, EpisodeArrays], items: Sequence[tuple[int, int]], chunk: int) -> Batch:
    first = next(iter(arrays.values()))
    b, a_dim = len(items), first.action.shape[1]
    actions = np.zeros((b, chunk, a_dim), np.float32)
    pad = np.ones((b, chunk), bool)
    state = np.empty((b, first.state.shape[1]), np.float32)
    images = {k: np.empty((b, *v.shape[1:]), np.uint8) for k, v in first.images.items()}
    for i, (e, t) in enumerate(items):
        ep = arrays[e]
        state[i] = ep.state[t]
        seg = ep.action[t: t + chunk]
        actions[i, : len(seg)] = seg
        pad[i, : len(seg)] = False
        for k in images:
            images[k][i] = ep.images[k][t]
    return Batch(state, images, actions, pad)


class ChunkSampler:
    """Uniform frames over the training episodes; the generator state is part of the train state."""

    def __init__(self, arrays: dict[int, EpisodeArrays], chunk: int, seed: int) -> None:
        self.arrays = arrays
        self.chunk = chunk
        self.index = [(e, t) for e in sorted(arrays) for t in range(len(arrays[e].state))]
        self.rng = np.random.default_rng(seed)

    def sample(self, batch: int) -> Batch:
        picks = self.rng.integers(0, len(self.index), size=batch)
        return make_batch(self.arrays, [self.index[i] for i in picks], self.chunk)


def validation_items(arrays: dict[int, EpisodeArrays], max_samples: int) -> list[tuple[int, int]]:
    """A fixed, evenly spaced set of (episode, start) over the validation episodes."""
    everything = [(e, t) for e in sorted(arrays) for t in range(len(arrays[e].state))]
    if len(everything) <= max_samples:
        return everything
    idx = np.linspace(0, len(everything) - 1, max_samples).round().astype(int)
    return [everything[i] for i in idx]
