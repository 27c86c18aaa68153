"""Compaction: rebuild a dataset without some episodes (or with one more), swapped in atomically.

The machinery under the trash (``storage.trash``): a deleted episode leaves the LeRobot files at once,
a restore appends it again, a purge empties the trash. ``build_without`` builds the dataset again
without the given episodes, next to the live one (``.<name>.purge-new``, hard links for every
unchanged file); ``swap_in`` swaps the two directories in one ``renameat2(RENAME_EXCHANGE)``:

* the kept episodes are renumbered ``0..N-1`` in their old order: the data parquet (``episode_index``
  and the global ``index``), ``meta/episodes`` rows (indices, ranges, their ``episode_index`` /
  ``index`` stats), ``meta/stats.json`` (re-aggregated from the kept episodes), ``meta/info.json``;
  files keep their (chunk, file) names, so the sorted file order stays the episode order;
* the kept ones' sidecar records (``original_episode_index`` added) and ``steplogs/episode_NNNNNN.csv``
  follow them;
* ``meta/reflex_station/compactions.json`` appends each change (``Compaction``, with a unique id), so
  the index (``storage.index.compaction``) moves labels, screening and interrupted flags with their
  episodes, now or at the next start-up / reindex if it was not reachable.

Crash safety: until the exchange the live dataset is untouched; the exchange is atomic, so a kill at
any moment leaves the old dataset or the new one, each complete and loadable. What a kill leaves
beside it (``.<name>.purge-new`` / ``.purge-old``) is garbage, removed by the next rebuild or start-up.
Every rebuild runs under the dataset's writer lock and refuses while an episode is staged.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import os
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from storage import layout
from storage.atomic import dumps_json, fsync_dir, fsync_file
from storage.dataset import episode_meta_files, read_json
from storage.errors import DatasetError, DatasetLockedError, storage_error
from storage.stats import aggregate, numeric_stats, to_json
from storage.steplogs import STEPLOG_DIR, episode_log_name
from storage.tables import PARQUET_OPTIONS, stats_from_row

COMPACTIONS_PATH = "meta/reflex_station/compactions.json"
NEW_SUFFIX = ".purge-new"
OLD_SUFFIX = ".purge-old"
_SIDECAR_EPISODES_DIR = str(Path(layout.SIDECAR_EPISODE_PATH).parent.parent)  # meta/reflex_station/episodes
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


@dataclass(frozen=True)
class Compaction:
    """One change of a dataset's episode numbering, replayed once by the index.

    ``kind``: ``purge`` (before the trash: ``purged`` old indices removed for good), ``trash``
    (``purged`` moved to the trash, ``bundles`` old index → trash slot, ``storage.trash``),
    ``restore`` (``restored`` = (slot, new index): a trashed episode appended again) or
    ``empty_trash`` (``emptied`` slots removed for good). ``renumbered``: old → new of every kept
    episode (empty when nothing moved)."""

    id: str
    at_wall_s: float
    purged: tuple[int, ...]
    renumbered: dict[int, int]
    episodes_before: int
    episodes_after: int
    frames_before: int
    frames_after: int
    kind: str = "purge"
    bundles: dict[int, int] = field(default_factory=dict)
    restored: tuple[int, int] | None = None
    emptied: tuple[int, ...] = ()

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "id": self.id, "at_wall_s": self.at_wall_s, "purged": list(self.purged),
            "renumbered": {str(k): v for k, v in sorted(self.renumbered.items())},
            "episodes_before": self.episodes_before, "episodes_after": self.episodes_after,
            "frames_before": self.frames_before, "frames_after": self.frames_after}
        if self.kind != "purge":
            out.update(kind=self.kind, bundles={str(k): v for k, v in sorted(self.bundles.items())},
                       restored=None if self.restored is None else list(self.restored),
                       emptied=list(self.emptied))
        return out

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> Compaction:
        restored = d.get("restored")
        return Compaction(str(d["id"]), float(d["at_wall_s"]), tuple(int(e) for e in d["purged"]),
                          {int(k): int(v) for k, v in d["renumbered"].items()}, int(d["episodes_before"]),
                          int(d["episodes_after"]), int(d["frames_before"]), int(d["frames_after"]),
                          kind=str(d.get("kind", "purge")),
                          bundles={int(k): int(v) for k, v in (d.get("bundles") or {}).items()},
                          restored=None if restored is None else (int(restored[0]), int(restored[1])),
                          emptied=tuple(int(e) for e in d.get("emptied") or ()))


def load_compactions(root: Path) -> list[Compaction]:
    path = Path(root) / COMPACTIONS_PATH
    if not path.is_file():
        return []
    return [Compaction.from_json(c) for c in read_json(path).get("compactions", [])]


def remove_leftovers(root: Path) -> list[Path]:
    """Delete what an interrupted purge left beside ``root`` (never the live dataset)."""
    root = Path(root)
    removed = []
    for suffix in (NEW_SUFFIX, OLD_SUFFIX):
        p = root.parent / f".{root.name}{suffix}"
        if p.exists():
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def exchange_dirs(a: Path, b: Path) -> None:
    """Atomically swap two directories (Linux ``renameat2(RENAME_EXCHANGE)``)."""
    libc = ctypes.CDLL(None, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        raise DatasetError("purge needs renameat2 (Linux, glibc >= 2.28) to swap the dataset atomically")
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) != 0:
        err = ctypes.get_errno()
        if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
            raise DatasetError(f"the file system of {a} cannot swap directories atomically "
                               f"({os.strerror(err)}); purge refused, nothing changed")
        raise storage_error(OSError(err, os.strerror(err), str(a)), f"swapping {a} and {b}")


def _lock(path: Path) -> int:
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise DatasetLockedError(f"{path.parent}: a writer, fsck --repair or purge has it open") from None
    return fd


def swap_in(root: Path, tmp: Path, before_swap: Callable[[Path], None] | None = None) -> int:
    """Make the finished, fsync'd (``fsync_tree``) tree ``tmp`` the live ``root`` in one atomic
    exchange; returns the lock fd of the new tree (taken before the exchange, so the dataset is never
    unlocked), which the caller keeps (a writer) or closes. Until the exchange ``root`` is untouched;
    on any failure before it the copy is removed and the error raised. Quick (no file I/O but the
    lock and one directory fsync), so a writer may hold its lock over it. ``before_swap(tmp)`` is a
    test hook (kill there). ``tmp`` then holds the old tree: ``discard_old`` removes it."""
    new_fd: int | None = None
    try:
        new_fd = _lock(tmp / layout.LOCK_PATH)
        if before_swap is not None:
            before_swap(tmp)
        exchange_dirs(root, tmp)  # the commit point
    except BaseException:
        if new_fd is not None:
            os.close(new_fd)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    with contextlib.suppress(OSError):
        fsync_dir(root.parent)
    return new_fd


def discard_old(root: Path, tmp: Path) -> None:
    """Remove the old tree an exchange left at ``tmp`` (after a kill: ``remove_leftovers``)."""
    old = root.parent / f".{root.name}{OLD_SUFFIX}"
    with contextlib.suppress(OSError):
        os.rename(tmp, old)
    shutil.rmtree(old, ignore_errors=True)


def build_without(root: Path, tmp: Path, state: Any, removed: list[int]) -> tuple[dict[int, int], int]:
    """Write into ``tmp`` the dataset without the episodes ``removed``, the rest renumbered
    ``0..N-1`` (see the module doc); returns (old → new of the kept episodes, frames after).
    ``compactions.json`` and ``deleted.json`` are left for the caller to write."""
    total = state.total_episodes
    kept = [e for e in range(total) if e not in set(removed)]
    new_of = {old: new for new, old in enumerate(kept)}
    return new_of, _build(root, tmp, state, removed, new_of)


def new_tree_path(root: Path) -> Path:
    return root.parent / f".{root.name}{NEW_SUFFIX}"


def append_compaction(tmp: Path, root: Path, compaction: Compaction) -> None:
    history = [c.to_json() for c in load_compactions(root)] + [compaction.to_json()]
    _write(tmp / COMPACTIONS_PATH, dumps_json({"compactions": history}))


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(data)


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.link(src, dst)


def fsync_tree(top: Path) -> None:
    """fsync every new file and every directory; a hard link (st_nlink > 1) is an inode of the live
    dataset, durable since its save, so only its new directory entry needs the directory fsync."""
    for dirpath, _dirs, files in os.walk(top):
        for name in files:
            path = Path(dirpath) / name
            if os.stat(path).st_nlink <= 1:
                fsync_file(path)
        fsync_dir(Path(dirpath))


def _build(root: Path, tmp: Path, state: Any, purged: list[int], new_of: dict[int, int]) -> int:
    """Write the compacted dataset into ``tmp``; returns its frame count."""
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    total = state.total_episodes
    rows = state.episodes  # committed rows, without stats (positions = episode indices)
    lengths = {int(r["episode_index"]): int(r["length"]) for r in rows}
    old_from = {int(r["episode_index"]): int(r["dataset_from_index"]) for r in rows}
    new_from: dict[int, int] = {}
    cursor = 0
    for old in sorted(new_of):
        new_from[old] = cursor
        cursor += lengths[old]
    frames_after = cursor
    try:
        rewritten = _rewrite_episodes_meta(root, tmp, total, new_of, new_from)
        rewritten |= _rewrite_data(root, tmp, total, new_of, old_from, new_from)
        rewritten |= _link_videos(root, tmp, rows, new_of, state.video_keys)
        rewritten |= _move_sidecar_records_and_logs(root, tmp, total, new_of)
        _rewrite_stats(root, tmp, total, new_of)
        info = dict(state.info)
        info.update(total_episodes=len(new_of), total_frames=frames_after,
                    splits={"train": f"0:{len(new_of)}"})
        _write(tmp / layout.INFO_PATH, dumps_json(info))
        skip_dirs = {"data", "videos", "meta/episodes", layout.STAGING_DIR, _SIDECAR_EPISODES_DIR}
        skip_files = {layout.INFO_PATH, layout.STATS_PATH, layout.LOCK_PATH, layout.DELETED_PATH,
                      COMPACTIONS_PATH} | rewritten
        for dirpath, dirs, files in os.walk(root):
            rel_dir = Path(dirpath).relative_to(root)
            dirs[:] = [d for d in dirs if str(rel_dir / d) not in skip_dirs]
            for name in files:
                rel = str(rel_dir / name) if str(rel_dir) != "." else name
                if rel in skip_files or ".tmp" in name:
                    continue
                if rel.startswith(f"{STEPLOG_DIR}/episode_"):
                    continue  # episode logs were moved with their episodes above
                _link(root / rel, tmp / rel)
        (tmp / layout.STAGING_DIR).mkdir(exist_ok=True)
    except OSError as exc:
        raise storage_error(exc, f"building the purged copy of {root} in {tmp}") from exc
    return frames_after


def _default_stats(new: int, start: int, n: int) -> dict[str, dict[str, Any]]:
    return {"episode_index": numeric_stats(np.full(n, new, dtype=np.int64)),
            "index": numeric_stats(np.arange(start, start + n, dtype=np.int64))}


def _rewrite_episodes_meta(root: Path, tmp: Path, total: int, new_of: dict[int, int],
                           new_from: dict[int, int]) -> set[str]:
    done: set[str] = set()
    for path in episode_meta_files(root):
        rel = str(path.relative_to(root))
        done.add(rel)
        table = pq.read_table(path)
        out = []
        unchanged = True
        for row in table.to_pylist():
            old = int(row["episode_index"])
            if old >= total or old not in new_of:
                unchanged = False
                continue  # purged, or an uncommitted leftover
            new, start, n = new_of[old], new_from[old], int(row["length"])
            unchanged &= new == old and start == int(row["dataset_from_index"])
            row["episode_index"] = new
            row["dataset_from_index"] = start
            row["dataset_to_index"] = start + n
            for feature, stats in _default_stats(new, start, n).items():
                for stat, value in stats.items():
                    col = f"stats/{feature}/{stat}"
                    if col in row:
                        row[col] = np.asarray(value).tolist()
            out.append(row)
        if out and unchanged:
            _link(path, tmp / rel)  # an episode before the first removed one: nothing to rewrite
        elif out:
            dst = tmp / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.Table.from_pylist(out, schema=table.schema), dst, **PARQUET_OPTIONS)
    return done


def _rewrite_data(root: Path, tmp: Path, total: int, new_of: dict[int, int], old_from: dict[int, int],
                  new_from: dict[int, int]) -> set[str]:
    done: set[str] = set()
    for path in sorted((root / "data").glob("*/*.parquet")):
        rel = str(path.relative_to(root))
        done.add(rel)
        table = pq.read_table(path)
        eps = table.column("episode_index").to_numpy()
        keep = np.array([int(e) < total and int(e) in new_of for e in eps], dtype=bool)
        if not keep.any():
            continue
        changed = not keep.all() or any(new_of[int(e)] != int(e) or new_from[int(e)] != old_from[int(e)]
                                        for e in np.unique(eps))
        if not changed:
            _link(path, tmp / rel)
            continue
        table = table.filter(pa.array(keep))
        eps = table.column("episode_index").to_numpy()
        index = table.column("index").to_numpy()
        new_eps = np.array([new_of[int(e)] for e in eps], dtype=np.int64)
        shift = np.array([old_from[int(e)] - new_from[int(e)] for e in eps], dtype=np.int64)
        schema = table.schema
        table = table.set_column(schema.get_field_index("episode_index"), schema.field("episode_index"),
                                 pa.array(new_eps, type=schema.field("episode_index").type))
        table = table.set_column(schema.get_field_index("index"), schema.field("index"),
                                 pa.array(index - shift, type=schema.field("index").type))
        dst = tmp / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, dst, **PARQUET_OPTIONS)
    return done


def _link_videos(root: Path, tmp: Path, rows: list[dict[str, Any]], new_of: dict[int, int],
                 video_keys: list[str]) -> set[str]:
    """Video files any kept episode uses are linked unchanged (offsets live in meta/episodes); a file
    only purged episodes used is dropped. (A file shared with a purged episode — lerobot's own
    many-episodes-per-file layout — keeps those frames, unreferenced.)"""
    used: set[str] = set()
    for row in rows:
        if int(row["episode_index"]) not in new_of:
            continue
        for key in video_keys:
            loc = layout.FileLoc(int(row[f"videos/{key}/chunk_index"]), int(row[f"videos/{key}/file_index"]))
            used.add(layout.video_path(key, loc))
    for rel in sorted(used):
        _link(root / rel, tmp / rel)
    every = {str(p.relative_to(root)) for p in (root / "videos").glob("*/*/*.mp4")} if (
        root / "videos").is_dir() else set()
    return used | every


def _move_sidecar_records_and_logs(root: Path, tmp: Path, total: int, new_of: dict[int, int]) -> set[str]:
    done: set[str] = set()
    for old in range(total):
        rel = layout.sidecar_episode_path(old)
        done.add(rel)
        log_rel = episode_log_name(old)
        done.add(log_rel)
        if old not in new_of:
            continue
        new = new_of[old]
        if (root / rel).is_file():
            record = read_json(root / rel)
            record.setdefault("original_episode_index", old)
            record["episode_index"] = new
            if isinstance(record.get("report"), dict):
                record["report"]["episode_index"] = new
            extra = (record.get("metadata") or {}).get("extra")
            if isinstance(extra, dict) and extra.get("step_log") == log_rel:
                extra["step_log"] = episode_log_name(new)
            _write(tmp / layout.sidecar_episode_path(new), dumps_json(record))
        if (root / log_rel).is_file():
            _link(root / log_rel, tmp / episode_log_name(new))
    return done


def _rewrite_stats(root: Path, tmp: Path, total: int, new_of: dict[int, int]) -> None:
    """meta/stats.json aggregated (lerobot's rule) from the kept episodes' rewritten rows."""
    per_episode = []
    for path in episode_meta_files(tmp):
        schema = pq.read_schema(path)
        if not any(n.startswith("stats/") for n in schema.names):
            continue
        per_episode += [stats_from_row(r) for r in pq.read_table(path).to_pylist()]
    if not per_episode:
        if (root / layout.STATS_PATH).is_file():
            _link(root / layout.STATS_PATH, tmp / layout.STATS_PATH)
        return
    keys: list[str] = []
    for s in per_episode:
        keys += [k for k in s if k not in keys]
    merged = {k: aggregate([s[k] for s in per_episode if k in s]) for k in keys}
    _write(tmp / layout.STATS_PATH, dumps_json(to_json(merged)))


# ------------------------------------------------------------------------------------------------ CLI

EXIT_OK, EXIT_ERROR, EXIT_BAD = 0, 1, 2


def run(dataset: str, db_url: str | None, out: Any = None, err: Any = None) -> int:
    """``reflex-station purge DATASET``: empty the trash for good, then bring the index along (exit 0 /
    2 refused)."""
    import sys

    from storage.errors import StorageError
    from storage.trash import purge

    out, err = out or sys.stdout, err or sys.stderr
    root = Path(dataset)
    try:
        report = purge(root)
    except (DatasetError, StorageError) as exc:
        hint = (" (stop the station, or purge from the station: POST /api/datasets/{id}/purge)"
                if isinstance(exc, DatasetLockedError) else "")
        print(f"reflex-station purge: error: {exc}{hint}", file=err)
        return EXIT_BAD
    print(report.line(), file=out)
    if report.changed:
        try:
            _sync_index(root, db_url)
        except Exception as exc:  # the purge is done on disk; the index catches up on its next write
            print(f"reflex-station purge: the index was not updated ({exc}); it follows at the next "
                  f"`reflex-station reindex {root}` or station start", file=err)
            return EXIT_ERROR
        print("index updated: labels of purged episodes are kept in an archive dataset row", file=out)
    return EXIT_OK


def _sync_index(root: Path, db_url: str | None) -> None:
    from storage.index.db import default_url
    from storage.index.reindex import DB_URL_ENV, data_dir_of
    from storage.index.schema import open_index
    from storage.recovery import sync_index

    url = db_url or os.environ.get(DB_URL_ENV) or default_url(data_dir_of(root))
    if url.startswith("sqlite:///") and not Path(url[len("sqlite:///"):]).is_file():
        return  # no index beside this dataset: nothing to follow
    with open_index(url) as db:
        sync_index(db, root)


def register(subparsers: Any) -> None:
    """``reflex-station purge`` (see ``server.cli``)."""
    parser = subparsers.add_parser(
        "purge", help="empty the dataset's trash of deleted episodes, for good (irreversible)",
        description="Delete for good every episode in the dataset's trash (deleted episodes already left "
        "the LeRobot files; a delete still pending is moved to the trash first). IRREVERSIBLE: a purged "
        "episode cannot be restored; its index row and labels are kept in an archive dataset row. "
        "Exit 0 done, 2 refused (not a dataset, recording or locked by a running station, needs repair), "
        "1 index not updated.")
    parser.add_argument("dataset", help="dataset root directory")
    parser.add_argument("--db", metavar="URL", default=None,
                        help="index database URL (default: as `reflex-station reindex`)")
    parser.set_defaults(handler=lambda args: run(args.dataset, args.db))
