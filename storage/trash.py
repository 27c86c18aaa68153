"""The trash: a deleted episode leaves the LeRobot files at once; restore brings it back; purge empties it.

* **Delete** marks the episode in ``meta/reflex_station/deleted.json`` (it leaves queues, screening and
  training at once) and then moves every marked episode out of the LeRobot files (``prepare_trash``):
  the dataset is rebuilt without them (``storage.compact``, the others renumbered ``0..N-1``) and each
  one's data rows, ``meta/episodes`` row, video files (hard links), sidecar record and step log go to a
  bundle ``.<name>.trash/<slot>/`` BESIDE the dataset folder. lerobot 0.6.1 reads only
  ``meta/{info,stats}.json``, ``meta/tasks.parquet``, ``meta/episodes/*/*.parquet``,
  ``data/*/*.parquet`` and the video files ``meta/episodes`` names, so even a trash inside the folder
  would not be loaded; beside it, it is also not uploaded by ``push_to_hub`` (which uploads the whole
  folder) nor copied with the dataset. While an episode is recording, saving or staged the marks wait
  (the delete is *pending*) and are applied after that save, or at start-up recovery.
* **Restore** appends a trashed episode as the LAST episode (new index ``N``, new files after every
  existing one) rather than at its old place: nothing else is rewritten or renumbered (its old place
  may not exist any more after later deletes, and reinserting would renumber every later episode,
  their labels' handles and running trainings' selections); its index row keeps its id, so labels
  follow. A restore of a pending delete just clears the mark.
* **Purge** (``purge``) applies pending deletes, then empties the trash for good (irreversible).

Crash safety: bundles are written before the exchange that removes the episode; the live dataset's
``compactions.json`` (``kind: trash`` / ``restore`` / ``empty_trash``) says which slots are in the trash.
A bundle it does not list (a kill before the exchange, or after a restore or purge) is garbage,
removed by the next operation or start-up (``remove_trash_leftovers``); so a kill at any moment leaves
the old or the new dataset, complete, and the trash consistent with it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from storage import compact, layout
from storage.atomic import dumps_json, fsync_dir, replace_json_atomic
from storage.compact import Compaction, load_compactions
from storage.dataset import DatasetState, episode_meta_files, load_state, read_json
from storage.errors import DatasetError, storage_error
from storage.staging import staged_episode_dirs
from storage.steplogs import episode_log_name
from storage.tables import PARQUET_OPTIONS

TRASH_SUFFIX = ".trash"
MANIFEST = "trash.json"
_DATA, _META, _RECORD, _LOG = "data.parquet", "episode.parquet", "record.json", "steplog.csv"
_VIDEOS = "videos"


def trash_dir(root: Path) -> Path:
    root = Path(root)
    return root.parent / f".{root.name}{TRASH_SUFFIX}"


def _slot_dir(root: Path, slot: int) -> Path:
    return trash_dir(root) / f"{slot:06d}"


@dataclass(frozen=True)
class TrashedEpisode:
    """One episode in the trash (its bundle's ``trash.json``)."""

    slot: int
    original_episode_index: int  # its index when it was deleted
    length: int
    task: str
    deleted_wall_s: float
    reason: str
    trashed_wall_s: float
    compaction_id: str

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "original_episode_index": self.original_episode_index,
                "length": self.length, "task": self.task, "deleted_wall_s": self.deleted_wall_s,
                "reason": self.reason, "trashed_wall_s": self.trashed_wall_s,
                "compaction_id": self.compaction_id}

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> TrashedEpisode:
        return TrashedEpisode(int(d["slot"]), int(d["original_episode_index"]), int(d["length"]),
                              str(d["task"]), float(d["deleted_wall_s"]), str(d["reason"]),
                              float(d["trashed_wall_s"]), str(d["compaction_id"]))


def live_slots(history: list[Compaction]) -> dict[int, int]:
    """Slot → its index when deleted, for every episode the trash holds after ``history``."""
    live: dict[int, int] = {}
    for c in history:
        if c.kind == "trash":
            live.update({slot: old for old, slot in c.bundles.items()})
        elif c.kind == "restore" and c.restored is not None:
            live.pop(c.restored[0], None)
        elif c.kind == "empty_trash":
            for slot in c.emptied:
                live.pop(slot, None)
    return live


def _next_slot(history: list[Compaction]) -> int:
    return 1 + max((s for c in history if c.kind == "trash" for s in c.bundles.values()), default=0)


def list_trash(root: Path) -> list[TrashedEpisode]:
    root = Path(root)
    out = []
    for slot in sorted(live_slots(load_compactions(root))):
        path = _slot_dir(root, slot) / MANIFEST
        if not path.is_file():
            raise DatasetError(f"{root}: trash slot {slot} is listed but {path} is missing")
        out.append(TrashedEpisode.from_json(read_json(path)))
    return out


def remove_trash_leftovers(root: Path) -> list[Path]:
    """Remove the bundles the live dataset does not list (garbage of a kill, a restore or a purge)."""
    root = Path(root)
    top = trash_dir(root)
    if not top.is_dir():
        return []
    keep = {f"{slot:06d}" for slot in live_slots(load_compactions(root))}
    removed = []
    for p in sorted(top.iterdir()):
        if p.name not in keep:
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
            removed.append(p)
    return removed


@dataclass
class Prepared:
    """A finished, fsync'd new tree (``tmp``) waiting for its exchange with ``root``; ``state`` is its
    state as it will read once live (loaded beforehand, so the exchange itself is quick)."""

    root: Path
    tmp: Path
    compaction: Compaction
    new_bundles: list[Path] = field(default_factory=list)  # garbage unless the exchange happens
    state: DatasetState | None = None

    def abandon(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)
        for b in self.new_bundles:
            shutil.rmtree(b, ignore_errors=True)

    def seal(self) -> None:
        """fsync the new tree and load its state (before any lock is taken for the exchange)."""
        compact.fsync_tree(self.tmp)
        self.state = replace(load_state(self.tmp), root=self.root)

    def commit(self, before_swap: Callable[[Path], None] | None = None) -> int:
        """Exchange (quick); returns the new tree's lock fd (see ``compact.swap_in``); ``finish`` after."""
        try:
            return compact.swap_in(self.root, self.tmp, before_swap)
        except BaseException:
            self.abandon()
            raise

    def finish(self) -> None:
        """After the exchange: remove the old tree and a restored episode's bundle (slow: no lock)."""
        compact.discard_old(self.root, self.tmp)
        remove_trash_leftovers(self.root)


def _check_clean(root: Path, state: DatasetState) -> None:
    if staged_episode_dirs(root):
        raise DatasetError(f"{root}: an episode is being recorded or awaits recovery; try again after it "
                           f"is saved or recovered (`reflex-station fsck {root} --repair`)")
    if state.problems:
        raise DatasetError(f"{root}: needs repair first: " + "; ".join(state.problems))


def _loc(row: Mapping[str, Any], prefix: str) -> layout.FileLoc:
    return layout.FileLoc(int(row[f"{prefix}/chunk_index"]), int(row[f"{prefix}/file_index"]))


def _rows_of(path: Path, episode: int) -> pa.Table:
    table = pq.read_table(path)
    return table.filter(pc.equal(table.column("episode_index"), episode))


def _write_bundle(root: Path, state: DatasetState, old: int, slot: int, mark: Mapping[str, Any],
                  now_s: float, compaction_id: str) -> Path:
    """Everything of episode ``old`` into its trash bundle (written and fsync'd, not yet listed)."""
    d = _slot_dir(root, slot)
    shutil.rmtree(d, ignore_errors=True)
    (d / _VIDEOS).mkdir(parents=True)
    row = next(r for r in state.episodes if int(r["episode_index"]) == old)
    for path in episode_meta_files(root):
        rows = _rows_of(path, old)
        if rows.num_rows:
            pq.write_table(rows, d / _META, **PARQUET_OPTIONS)
            break
    else:
        raise DatasetError(f"{root}: episode {old} has no meta/episodes row")
    pq.write_table(_rows_of(root / layout.data_path(_loc(row, "data")), old), d / _DATA, **PARQUET_OPTIONS)
    for key in state.video_keys:
        os.link(root / layout.video_path(key, _loc(row, f"videos/{key}")), d / _VIDEOS / f"{key}.mp4")
    for src, name in ((layout.sidecar_episode_path(old), _RECORD), (episode_log_name(old), _LOG)):
        if (root / src).is_file():
            os.link(root / src, d / name)
    tasks = list(row.get("tasks") or [""])
    item = TrashedEpisode(slot, old, int(row["length"]), str(tasks[0]),
                          float(mark.get("deleted_wall_s", now_s)), str(mark.get("reason", "")), now_s,
                          compaction_id)
    (d / MANIFEST).write_bytes(dumps_json(item.to_json()))
    compact.fsync_tree(d)
    fsync_dir(d.parent)
    with contextlib.suppress(OSError):
        fsync_dir(d.parent.parent)
    return d


def pending_marks(root: Path, state: DatasetState, marks: Mapping[int, Any]) -> list[int]:
    return sorted(e for e in marks if 0 <= e < state.total_episodes)


def prepare_trash(root: Path, state: DatasetState, marks: Mapping[int, Mapping[str, Any]],
                  wall_clock: Callable[[], float] = time.time) -> Prepared | None:
    """Build the dataset without the marked episodes and their trash bundles; None: nothing marked.

    The caller holds the dataset's lock (the writer's or its own)."""
    root = Path(root)
    _check_clean(root, state)
    removed = pending_marks(root, state, marks)
    if not removed:
        return None
    compact.remove_leftovers(root)
    remove_trash_leftovers(root)
    history = load_compactions(root)
    first = _next_slot(history)
    bundles = {old: first + i for i, old in enumerate(removed)}
    cid, now_s = uuid.uuid4().hex, wall_clock()
    tmp = compact.new_tree_path(root)
    prepared = Prepared(root, tmp, Compaction(cid, now_s, (), {}, 0, 0, 0, 0))
    try:
        for old, slot in bundles.items():
            prepared.new_bundles.append(_write_bundle(root, state, old, slot, marks[old], now_s, cid))
        new_of, frames_after = compact.build_without(root, tmp, state, removed)
        prepared.compaction = Compaction(cid, now_s, tuple(removed), new_of, state.total_episodes,
                                         len(new_of), state.total_frames, frames_after, kind="trash",
                                         bundles=bundles)
        compact.append_compaction(tmp, root, prepared.compaction)
        compact._write(tmp / layout.DELETED_PATH, dumps_json({"deleted": {}}))
        prepared.seal()
    except OSError as exc:
        prepared.abandon()
        raise storage_error(exc, f"moving episodes {removed} of {root} to the trash") from exc
    except BaseException:
        prepared.abandon()
        raise
    return prepared


def _set(table: pa.Table, name: str, values: Any) -> pa.Table:
    i = table.schema.get_field_index(name)
    if i < 0:
        return table
    f = table.schema.field(name)
    return table.set_column(i, f, pa.array(values, type=f.type))


def prepare_restore(root: Path, state: DatasetState, slot: int,
                    wall_clock: Callable[[], float] = time.time) -> Prepared:
    """Build the dataset with trashed episode ``slot`` appended as the last episode."""
    root = Path(root)
    _check_clean(root, state)
    history = load_compactions(root)
    if slot not in live_slots(history):
        raise DatasetError(f"{root}: no episode in trash slot {slot}")
    compact.remove_leftovers(root)
    d = _slot_dir(root, slot)
    item = TrashedEpisode.from_json(read_json(d / MANIFEST))
    new, start = state.total_episodes, state.total_frames
    tmp = compact.new_tree_path(root)
    now_s = wall_clock()
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        skip_files = {layout.INFO_PATH, layout.STATS_PATH, layout.LOCK_PATH, compact.COMPACTIONS_PATH}
        for dirpath, dirs, files in os.walk(root):
            rel_dir = Path(dirpath).relative_to(root)
            dirs[:] = [x for x in dirs if str(rel_dir / x) != layout.STAGING_DIR]
            for name in files:
                rel = str(rel_dir / name) if str(rel_dir) != "." else name
                if rel not in skip_files and ".tmp" not in name:
                    compact._link(root / rel, tmp / rel)
        (tmp / layout.STAGING_DIR).mkdir(exist_ok=True)
        data = pq.read_table(d / _DATA)
        n = data.num_rows
        data = _set(data, "episode_index", np.full(n, new, dtype=np.int64))
        data = _set(data, "index", np.arange(start, start + n, dtype=np.int64))
        data_loc, meta_loc = state.next_data_loc(), state.next_meta_loc()
        data_dst = tmp / layout.data_path(data_loc)
        data_dst.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(data, data_dst, **PARQUET_OPTIONS)
        meta = pq.read_table(d / _META).to_pylist()[0]
        meta.update({"episode_index": new, "data/chunk_index": data_loc.chunk,
                     "data/file_index": data_loc.file,
                     "dataset_from_index": start, "dataset_to_index": start + n,
                     "meta/episodes/chunk_index": meta_loc.chunk, "meta/episodes/file_index": meta_loc.file})
        for key in state.video_keys:
            loc = state.next_video_loc(key)
            compact._link(d / _VIDEOS / f"{key}.mp4", tmp / layout.video_path(key, loc))
            meta[f"videos/{key}/chunk_index"], meta[f"videos/{key}/file_index"] = loc.chunk, loc.file
        for feature, stats in compact._default_stats(new, start, n).items():
            for stat, value in stats.items():
                if f"stats/{feature}/{stat}" in meta:
                    meta[f"stats/{feature}/{stat}"] = np.asarray(value).tolist()
        schema = pq.read_schema(d / _META)
        dst = tmp / layout.episodes_path(meta_loc)
        dst.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist([meta], schema=schema), dst, **PARQUET_OPTIONS)
        if (d / _RECORD).is_file():
            record = read_json(d / _RECORD)
            record.setdefault("original_episode_index", item.original_episode_index)
            record["episode_index"] = new
            record["restored_from_trash"] = {"slot": slot, "at_wall_s": now_s}
            if isinstance(record.get("report"), dict):
                record["report"]["episode_index"] = new
            extra = (record.get("metadata") or {}).get("extra")
            if isinstance(extra, dict) and extra.get("step_log"):
                extra["step_log"] = episode_log_name(new)
            compact._write(tmp / layout.sidecar_episode_path(new), dumps_json(record))
        if (d / _LOG).is_file():
            compact._link(d / _LOG, tmp / episode_log_name(new))
        compact._rewrite_stats(root, tmp, 0, {})
        info = dict(state.info)
        info.update(total_episodes=new + 1, total_frames=start + n, splits={"train": f"0:{new + 1}"})
        compact._write(tmp / layout.INFO_PATH, dumps_json(info))
        c = Compaction(uuid.uuid4().hex, now_s, (), {}, new, new + 1, start, start + n, kind="restore",
                       restored=(slot, new))
        compact.append_compaction(tmp, root, c)
        prepared = Prepared(root, tmp, c)
        prepared.seal()
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise storage_error(exc, f"restoring trash slot {slot} of {root}") from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return prepared


def empty_trash(root: Path, wall_clock: Callable[[], float] = time.time, *, sweep: bool = True
                ) -> tuple[list[TrashedEpisode], Compaction | None]:
    """Delete every trashed episode for good (the caller holds the lock); returns what was emptied.
    ``sweep=False``: the bundles' files are left to the caller's ``remove_trash_leftovers`` (they are
    already out of the trash; a writer runs it after releasing its lock)."""
    root = Path(root)
    items = list_trash(root)
    if not items:
        remove_trash_leftovers(root)
        return [], None
    state = load_state(root)
    c = Compaction(uuid.uuid4().hex, wall_clock(), (), {}, state.total_episodes, state.total_episodes,
                   state.total_frames, state.total_frames, kind="empty_trash",
                   emptied=tuple(i.slot for i in items))
    history = [h.to_json() for h in load_compactions(root)] + [c.to_json()]
    try:
        replace_json_atomic(root / compact.COMPACTIONS_PATH, {"compactions": history})  # the commit point
    except OSError as exc:
        raise storage_error(exc, f"emptying the trash of {root}") from exc
    if sweep:
        remove_trash_leftovers(root)
    return items, c


# ------------------------------------------------------------------ without a writer (CLI, recovery)

@dataclass(frozen=True)
class PurgeReport:
    root: Path
    trashed: Compaction | None  # pending deletes moved to the trash first (None: none)
    emptied: tuple[TrashedEpisode, ...]
    compaction: Compaction | None  # the empty_trash record (None: the trash was empty)

    @property
    def changed(self) -> bool:
        return self.trashed is not None or self.compaction is not None

    def line(self) -> str:
        if not self.emptied:
            return f"{self.root}: the trash is empty; nothing purged"
        eps = ", ".join(f"{e.task!r} (was episode {e.original_episode_index})" for e in self.emptied)
        return f"{self.root}: purged {len(self.emptied)} episode(s) for good: {eps}"


def _locked(root: Path, fn: Callable[[], Any]) -> Any:
    fd = compact._lock(Path(root) / layout.LOCK_PATH)
    try:
        return fn()
    finally:
        os.close(fd)


def apply_deletes(root: Path, *, wall_clock: Callable[[], float] = time.time,
                  before_swap: Callable[[Path], None] | None = None) -> Compaction | None:
    """Move the pending deletes of a dataset no writer holds to the trash (start-up recovery, CLI)."""
    from storage.writer import load_deleted

    root = Path(root)

    def run() -> Compaction | None:
        prepared = prepare_trash(root, load_state(root), load_deleted(root), wall_clock)
        if prepared is None:
            remove_trash_leftovers(root)
            return None
        os.close(prepared.commit(before_swap))
        prepared.finish()
        return prepared.compaction
    return _locked(root, run)


def restore(root: Path, slot: int, *, wall_clock: Callable[[], float] = time.time,
            before_swap: Callable[[Path], None] | None = None) -> Compaction:
    root = Path(root)

    def run() -> Compaction:
        prepared = prepare_restore(root, load_state(root), slot, wall_clock)
        os.close(prepared.commit(before_swap))
        prepared.finish()
        return prepared.compaction
    return _locked(root, run)


def purge(root: Path, *, wall_clock: Callable[[], float] = time.time) -> PurgeReport:
    """Pending deletes to the trash, then the trash emptied for good (a dataset no writer holds)."""
    from storage.writer import load_deleted

    root = Path(root)
    load_state(root)  # NotADatasetError first

    def run() -> PurgeReport:
        prepared = prepare_trash(root, load_state(root), load_deleted(root), wall_clock)
        if prepared is not None:
            os.close(prepared.commit())
            prepared.finish()
        items, c = empty_trash(root, wall_clock)
        return PurgeReport(root, None if prepared is None else prepared.compaction, tuple(items), c)
    return _locked(root, run)
