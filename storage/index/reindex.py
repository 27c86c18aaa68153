"""Index episodes from datasets on disk (the source of truth), keeping every label.

``index_episode`` upserts one episode row (the recorder calls it after each save); ``reindex``
rebuilds all rows of one dataset from an ``EpisodeSource``. Episodes are matched by
(dataset, episode_index); rows are updated in place, never deleted, so labels and their audit keep
pointing at them. An episode that vanished from disk is marked ``missing`` (it comes back to
``active`` if it reappears), one whose delete is still pending (``storage.trash``) is ``deleted``.

The dataset is read completely before the database is written, so the index's write lock is held
only for the short write, not while F_n,min traces are read from disk.

``main`` is the ``reflex-station reindex DATASET [--db URL]`` subcommand.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from enum import Enum
from pathlib import Path
from typing import Any, Protocol, TextIO

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from storage.index.compaction import apply_compactions, latest_compaction_id
from storage.index.db import IndexDatabaseError, default_url
from storage.index.models import CollectionMode, Dataset, Episode, EpisodeStatus, Label, Outcome
from storage.index.repo import IndexRequestError, coerce_enum, utc_now
from storage.index.summary import tactile_summary

DB_URL_ENV = "REFLEX_STATION_DB"
# Keys of an EpisodeRecord's metadata that become episode columns; all others go to ``extra``.
COLUMN_KEYS = (
    "mode", "operator", "object", "condition", "seed", "suggested_outcome", "suggested_deformation",
    "recovered",
)
EXIT_OK, EXIT_ERROR, EXIT_BAD_DATASET, EXIT_DB = 0, 1, 2, 3


class NotADatasetError(ValueError):
    """The path is not a LeRobot v3.x dataset (or its metadata is unreadable)."""


@dataclass(frozen=True, slots=True)
class DatasetInfo:
    name: str
    fps: float
    features: Mapping[str, Any]
    codebase_version: str


@dataclass(frozen=True, slots=True)
class EpisodeRecord:
    """One saved episode as the index needs it.

    ``length`` frames at ``fps``; ``fn_min`` the per-frame weaker-side normal-contact proxy F_n,min
    (one value per frame). ``metadata``: mode (manual/reflex/policy/policy_arbiter, required),
    operator, object, condition, seed, suggested_outcome (stable/loose/drop, from the simulation),
    suggested_deformation, plus anything else (software version, station config), kept as ``extra``.
    ``deleted``: soft-deleted in the dataset. ``dropped_frames``: camera frames dropped while recording.
    """

    index: int
    length: int
    fps: float
    task: str
    metadata: Mapping[str, Any]
    fn_min: np.ndarray
    deleted: bool = False
    dropped_frames: int = 0


class EpisodeSource(Protocol):
    """What ``reindex`` reads from a dataset (the storage reader adapts to it)."""

    def info(self) -> DatasetInfo: ...

    def episodes(self) -> Iterable[EpisodeRecord]: ...


@dataclass(frozen=True, slots=True)
class ReindexReport:
    dataset_id: int
    root: str
    episodes: int  # episodes on disk
    added: int
    updated: int  # existing rows whose content changed
    restored: int  # rows that were missing and are on disk again
    missing: list[int] = field(default_factory=list)  # newly missing episode indices
    labels_kept: int = 0  # labels attached to this dataset's episodes after the reindex


def read_dataset_info(root: Path) -> DatasetInfo:
    """Dataset-level fields from ``meta/info.json``; ``NotADatasetError`` if it is not LeRobot v3.x."""
    root = Path(root)
    if not root.is_dir():
        raise NotADatasetError(f"{root}: not a directory")
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise NotADatasetError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NotADatasetError(f"{info_path}: unreadable ({exc})") from exc
    if not isinstance(info, dict):
        raise NotADatasetError(f"{info_path}: not a JSON object")
    version, fps, features = info.get("codebase_version"), info.get("fps"), info.get("features")
    if not isinstance(version, str) or not version.startswith("v3."):
        raise NotADatasetError(f"{info_path}: codebase_version {version!r} is not LeRobot v3.x")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not fps > 0:
        raise NotADatasetError(f"{info_path}: fps {fps!r} is not a positive number")
    if not isinstance(features, dict):
        raise NotADatasetError(f"{info_path}: features missing")
    return DatasetInfo(name=root.resolve().name, fps=float(fps), features=features, codebase_version=version)


def root_key(root: Path | str) -> str:
    """The datasets.root_path of a dataset: its absolute, symlink-resolved path."""
    return str(Path(root).resolve())


def ensure_dataset(
    session: Session, root: Path | str, info: DatasetInfo, *, now: datetime | None = None
) -> Dataset:
    """The dataset row of ``root``, created or refreshed from ``info``."""
    at = now or utc_now()
    key = root_key(root)
    dataset = session.execute(select(Dataset).where(Dataset.root_path == key)).scalar_one_or_none()
    if dataset is None:
        dataset = Dataset(root_path=key, created_at=at, updated_at=at, name=info.name, fps=info.fps,
                          features=dict(info.features), codebase_version=info.codebase_version,
                          compaction_id=latest_compaction_id(root))
        session.add(dataset)
    else:
        apply_compactions(session, dataset, root, at)  # a purge the index has not followed yet
        for name, value in (("name", info.name), ("fps", info.fps), ("features", dict(info.features)),
                            ("codebase_version", info.codebase_version)):
            if getattr(dataset, name) != value:
                setattr(dataset, name, value)
        if session.is_modified(dataset):
            dataset.updated_at = at
    session.flush()
    return dataset


def _mode(value: Any) -> str:
    raw = value.value if isinstance(value, Enum) else value
    if not isinstance(raw, str):
        allowed = ", ".join(mode.value for mode in CollectionMode)
        raise IndexRequestError(f"episode metadata 'mode' is required (one of {allowed}); got {raw!r}")
    # "policy + arbiter", "policy-arbiter" and "policy_arbiter" all name the same mode.
    normalized = raw.strip().lower().replace(" ", "").replace("+", "_").replace("-", "_")
    return coerce_enum(CollectionMode, normalized, "episode mode").value


def _text(metadata: Mapping[str, Any], key: str) -> str:
    value = metadata.get(key)
    if value is None:
        return ""
    if not isinstance(value, str):
        raise IndexRequestError(f"episode metadata {key!r} must be a string, got {value!r}")
    return value


def _episode_values(dataset: Dataset, record: EpisodeRecord) -> dict[str, Any]:
    where = f"episode {record.index}"
    if record.index < 0 or record.length < 0:
        raise IndexRequestError(f"{where}: index and length must be >= 0")
    if not math.isclose(record.fps, dataset.fps, rel_tol=1e-9):
        raise IndexRequestError(f"{where}: fps {record.fps} differs from the dataset's {dataset.fps}")
    fn_min = np.asarray(record.fn_min, dtype=np.float64)
    if fn_min.shape != (record.length,):
        raise IndexRequestError(f"{where}: fn_min has shape {fn_min.shape}, expected ({record.length},)")
    meta = record.metadata
    seed = meta.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
        raise IndexRequestError(f"{where}: seed must be an integer, got {seed!r}")
    outcome = meta.get("suggested_outcome")
    if outcome is not None:
        outcome = coerce_enum(Outcome, outcome, "suggested_outcome").value
    deformation = meta.get("suggested_deformation")
    if deformation is not None and not isinstance(deformation, bool | np.bool_):
        raise IndexRequestError(f"{where}: suggested_deformation must be a boolean, got {deformation!r}")
    extra = {key: value for key, value in meta.items() if key not in COLUMN_KEYS}
    try:
        json.dumps(extra)
    except (TypeError, ValueError) as exc:
        raise IndexRequestError(f"{where}: metadata is not JSON-serializable ({exc})") from exc
    summary = tactile_summary(fn_min, record.fps)
    return {
        "mode": _mode(meta.get("mode")),
        "operator": _text(meta, "operator"),
        "object": _text(meta, "object"),
        "condition": _text(meta, "condition"),
        "seed": None if seed is None else int(seed),
        "task": record.task,
        "length_frames": record.length,
        "duration_s": record.length / record.fps,
        "cq_frames": summary.cq_frames,
        "teacher_near_frames": summary.teacher_near_frames,
        "cq_near_frames": summary.cq_near_frames,
        "longest_teacher_near_run": summary.longest_teacher_near_run,
        "has_teacher_near_run_10": summary.has_teacher_near_run_10,
        "cq_onset_3s_near_occupancy": summary.cq_onset_3s_near_occupancy,
        "suggested_outcome": outcome,
        "suggested_deformation": None if deformation is None else bool(deformation),
        "status": (EpisodeStatus.DELETED if record.deleted else EpisodeStatus.ACTIVE).value,
        "dropped_frames": int(record.dropped_frames),
        "interrupted": bool(meta.get("recovered", False)),
        "extra": extra,
    }


def _upsert_episode(session: Session, dataset: Dataset, record: EpisodeRecord, at: datetime
                    ) -> tuple[Episode, bool]:
    values = _episode_values(dataset, record)
    episode = session.execute(
        select(Episode).where(Episode.dataset_id == dataset.id, Episode.episode_index == record.index)
    ).scalar_one_or_none()
    if episode is None:
        episode = Episode(dataset_id=dataset.id, episode_index=record.index, created_at=at, updated_at=at,
                          **values)
        session.add(episode)
        changed = True
    else:
        changed = False
        for name, value in values.items():
            if getattr(episode, name) != value:
                setattr(episode, name, value)
                changed = True
        if changed:
            episode.updated_at = at
    session.flush()
    return episode, changed


def index_episode(session: Session, dataset: Dataset, record: EpisodeRecord, *,
                  now: datetime | None = None) -> Episode:
    """Insert or refresh the row of one episode of ``dataset`` (labels untouched)."""
    return _upsert_episode(session, dataset, record, now or utc_now())[0]


def reindex(session: Session, dataset_root: Path | str, source: EpisodeSource, *,
            now: datetime | None = None) -> ReindexReport:
    """Make the index rows of the dataset at ``dataset_root`` match ``source``, keeping labels."""
    info = source.info()
    records = list(source.episodes())  # read everything first: no lock is held while reading
    seen: set[int] = set()
    for record in records:
        if record.index in seen:
            raise IndexRequestError(f"dataset lists episode {record.index} twice")
        seen.add(record.index)

    at = now or utc_now()
    dataset = ensure_dataset(session, dataset_root, info, now=at)
    existing = {ep.episode_index: ep for ep in session.execute(
        select(Episode).where(Episode.dataset_id == dataset.id)).scalars()}
    added = updated = restored = 0
    for record in sorted(records, key=lambda r: r.index):
        before = existing.get(record.index)
        was_missing = before is not None and before.status == EpisodeStatus.MISSING.value
        _, changed = _upsert_episode(session, dataset, record, at)
        if before is None:
            added += 1
        elif changed:
            updated += 1
            restored += int(was_missing)
    missing = []
    for index, episode in sorted(existing.items()):
        if index not in seen and episode.status != EpisodeStatus.MISSING.value:
            episode.status = EpisodeStatus.MISSING.value
            episode.updated_at = at
            missing.append(index)
    session.flush()
    labels = session.execute(
        select(func.count(Label.id)).join(Episode, Label.episode_id == Episode.id)
        .where(Episode.dataset_id == dataset.id)
    ).scalar_one()
    return ReindexReport(dataset_id=dataset.id, root=dataset.root_path, episodes=len(records), added=added,
                         updated=updated, restored=restored, missing=missing, labels_kept=int(labels))


# ------------------------------------------------------------------------------ storage reader adapter

# Name of the per-frame F_n,min feature in our datasets (``storage.features``: "tactile.<name>").
FN_MIN_FEATURE = "tactile.fn_min"
_RECORD_KEYS = {"episode_index", "length", "task", "tasks", "deleted", "dropped_frames"}


def _episode_metadata(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The reader's per-episode mapping in ``EpisodeRecord.metadata`` terms.

    The writer's ``EpisodeMetadata.to_json`` calls the mode ``collection_mode`` and keeps free-form
    fields (the simulation's suggested outcome among them) under ``extra``; lift those to the top.
    """
    out = {k: v for k, v in meta.items() if k not in _RECORD_KEYS}
    if "collection_mode" in out and "mode" not in out:
        out["mode"] = out.pop("collection_mode")
    extra = out.get("extra")
    if isinstance(extra, Mapping):
        lifted = {k: extra[k] for k in ("suggested_outcome", "suggested_deformation") if k in extra}
        if lifted:
            out.update(lifted)
            rest = {k: v for k, v in extra.items() if k not in lifted}
            if rest:
                out["extra"] = rest
            else:
                del out["extra"]
    return out


class ReaderSource:
    """``EpisodeSource`` over the storage reader (``DatasetReader(root)``: ``.episodes()`` yields
    per-episode metadata mappings, ``.frames(i)`` a mapping of per-frame numpy columns)."""

    def __init__(self, root: Path, reader: Any, fn_min_feature: str = FN_MIN_FEATURE,
                 info: DatasetInfo | None = None) -> None:
        self._root = Path(root)
        self._reader = reader
        self._fn_min_feature = fn_min_feature
        self._info = info or read_dataset_info(self._root)

    def info(self) -> DatasetInfo:
        return self._info

    def episodes(self) -> Iterable[EpisodeRecord]:
        for meta in self._reader.episodes():
            index = int(meta["episode_index"])
            frames = self._reader.frames(index)
            if self._fn_min_feature not in frames:
                raise NotADatasetError(
                    f"{self._root}: episode {index} has no {self._fn_min_feature!r} column"
                )
            tasks = meta.get("tasks")
            task = meta.get("task") or (tasks[0] if isinstance(tasks, list | tuple) and tasks else "")
            yield EpisodeRecord(
                index=index,
                length=int(meta["length"]),
                fps=self._info.fps,
                task=str(task),
                metadata=_episode_metadata(meta),
                fn_min=np.asarray(frames[self._fn_min_feature], dtype=np.float64).reshape(-1),
                deleted=bool(meta.get("deleted", False)),
                dropped_frames=int(meta.get("dropped_frames", 0)),
            )


def data_dir_of(root: Path) -> Path:
    """The station data directory a dataset belongs to: ``DATA/datasets/NAME`` → ``DATA`` (the layout
    of ``serve`` and ``collect``), otherwise the dataset's parent directory."""
    parent = Path(root).resolve().parent
    return parent.parent if parent.name == "datasets" else parent


def reader_source(root: Path) -> EpisodeSource:
    """The default source: the project's storage reader over ``root``."""
    info = read_dataset_info(root)  # a clear "not a dataset" before the reader is involved
    from storage.reader import DatasetReader

    return ReaderSource(root, DatasetReader(root), info=info)


# ------------------------------------------------------------------------------------------------ CLI


_DESCRIPTION = "Rebuild the episode index rows of a dataset from the dataset on disk, keeping labels."


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", type=Path, help="dataset root directory (LeRobot v3.0)")
    parser.add_argument(
        "--db", metavar="URL", default=None,
        help=f"index database URL (default: ${DB_URL_ENV}, else sqlite:///DATA/index.sqlite for a dataset "
        "at DATA/datasets/NAME, else <dataset's parent>/index.sqlite)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reflex-station reindex", description=_DESCRIPTION)
    _arguments(parser)
    return parser


def register(subparsers: Any) -> None:
    """``reflex-station reindex`` (see ``server.cli``)."""
    parser = subparsers.add_parser("reindex", help="rebuild a dataset's index rows from disk, keeping labels",
                                   description=_DESCRIPTION)
    _arguments(parser)

    def handler(args: argparse.Namespace) -> int:
        argv = [str(args.dataset)] + (["--db", args.db] if args.db else [])
        return main(argv)

    parser.set_defaults(handler=handler)


def main(
    argv: Sequence[str] | None = None,
    *,
    source_factory: Callable[[Path], EpisodeSource] = reader_source,
    stdout: TextIO | None = None,
    stderr: TextIO | None = None,
) -> int:
    """Exit codes: 0 done, 2 bad arguments or not a dataset, 3 database error, 1 other failure."""
    from storage.index.schema import open_index

    out, err = stdout or sys.stdout, stderr or sys.stderr
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse already printed the usage error
        return int(exc.code or 0)
    root: Path = args.dataset
    url = args.db or os.environ.get(DB_URL_ENV) or default_url(data_dir_of(root))
    try:
        source = source_factory(root)
        source.info()
    except NotADatasetError as exc:
        print(f"reindex: {exc}", file=err)
        return EXIT_BAD_DATASET
    try:
        with open_index(url) as db:
            report = db.run(lambda session: reindex(session, root, source))
    except (NotADatasetError, IndexRequestError) as exc:
        print(f"reindex: {root}: {exc}", file=err)
        return EXIT_BAD_DATASET
    except IndexDatabaseError as exc:
        print(f"reindex: {exc}", file=err)
        return EXIT_DB
    except Exception as exc:  # a database driver error we did not classify; still say what failed
        from sqlalchemy.exc import SQLAlchemyError

        if isinstance(exc, SQLAlchemyError):
            print(f"reindex: index database error: {exc}", file=err)
            return EXIT_DB
        raise
    missing = f", missing {report.missing}" if report.missing else ""
    print(
        f"reindexed {report.root}: {report.episodes} episodes ({report.added} added, "
        f"{report.updated} updated, {report.restored} restored{missing}); {report.labels_kept} labels kept",
        file=out,
    )
    return EXIT_OK
