"""The index follows a purge (``storage.compact``): labels, screening and flags stay with their episodes.

A purge renumbers a dataset's episodes on disk and appends the old → new map to the dataset's
``meta/reflex_station/compactions.json``. ``apply_compactions`` replays, in one transaction, every
compaction the index has not applied yet (``datasets.compaction_id`` names the last one applied):

* ``trash``: a trashed episode's row moves to the dataset's trash row (root ``<root>#trash``, name
  ``<name> (trash)``), status ``deleted``, its ``episode_index`` there the trash slot; ``restore``
  moves it back as the new last episode, status ``active``; ``empty_trash`` moves the emptied rows to
  an archive row as a purge does;
* ``purge`` (before the trash): a purged episode's row moves to an archive dataset row of that purge (root
  ``<root>#purged-<id>``, name ``<name> (purged <id[:8]>)``), status ``missing``, keeping its old
  index, its labels and their audit (labels are never deleted);
* every kept row takes its new index (ascending, so no two rows ever share one); row ids do not
  change, so labels, screened selections (which name row ids) and the ``interrupted`` flag follow.

``ensure_dataset`` calls it on every index write (the recorder's per-save upsert, ``reindex``), so an
index that was not reachable during a purge catches up on the next write; a dataset row created after
a purge starts at that purge (its episodes are already numbered the new way).
"""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from storage.compact import Compaction, load_compactions
from storage.index.models import Dataset, Episode, EpisodeStatus


def latest_compaction_id(root: Path | str) -> str | None:
    done = load_compactions(Path(root))
    return done[-1].id if done else None


def pending_compactions(dataset: Dataset, root: Path | str) -> list[Compaction]:
    done = load_compactions(Path(root))
    ids = [c.id for c in done]
    if dataset.compaction_id is None:
        return done
    if dataset.compaction_id not in ids:
        return []  # a history this dataset never had (e.g. an index row of a copied dataset): leave it
    return done[ids.index(dataset.compaction_id) + 1:]


def _archive(session: Session, dataset: Dataset, c: Compaction, at: datetime) -> Dataset:
    key = f"{dataset.root_path}{PURGE_ARCHIVE_MARK}{c.id}"
    row = session.execute(select(Dataset).where(Dataset.root_path == key)).scalar_one_or_none()
    if row is None:
        row = Dataset(root_path=key, name=f"{dataset.name} (purged {c.id[:8]})"[:255], fps=dataset.fps,
                      features=dict(dataset.features), codebase_version=dataset.codebase_version,
                      created_at=at, updated_at=at)
        session.add(row)
        session.flush()
    return row


TRASH_SUFFIX = "#trash"
PURGE_ARCHIVE_MARK = "#purged-"


def dataset_row_kind(root_path: str) -> str:
    """``dataset`` (a dataset on disk), ``trash`` (its trash row) or ``purge_archive`` (a purge's rows)."""
    if root_path.endswith(TRASH_SUFFIX):
        return "trash"
    if PURGE_ARCHIVE_MARK in root_path:
        return "purge_archive"
    return "dataset"


def trash_row(session: Session, dataset: Dataset, at: datetime, create: bool = True) -> Dataset | None:
    """The dataset row that holds the index rows of ``dataset``'s trashed episodes (their
    ``episode_index`` there is the trash slot, status ``deleted``)."""
    key = f"{dataset.root_path}{TRASH_SUFFIX}"
    row = session.execute(select(Dataset).where(Dataset.root_path == key)).scalar_one_or_none()
    if row is None and create:
        row = Dataset(root_path=key, name=f"{dataset.name} (trash)"[:255], fps=dataset.fps,
                      features=dict(dataset.features), codebase_version=dataset.codebase_version,
                      created_at=at, updated_at=at)
        session.add(row)
        session.flush()
    return row


def _trash(session: Session, dataset: Dataset, c: Compaction, rows: dict[int, Episode], at: datetime) -> None:
    trash = trash_row(session, dataset, at)
    assert trash is not None
    for old, slot in sorted(c.bundles.items()):
        ep = rows.get(old)
        if ep is None:
            continue
        ep.dataset_id, ep.episode_index = trash.id, slot
        ep.status = EpisodeStatus.DELETED.value
        ep.extra = {**(ep.extra or {}), "trash": {"slot": slot, "episode_index": old, "compaction": c.id,
                                                  "at_wall_s": c.at_wall_s}}
        ep.updated_at = at
        session.flush()


def _restore(session: Session, dataset: Dataset, c: Compaction, at: datetime) -> None:
    assert c.restored is not None
    slot, new = c.restored
    trash = trash_row(session, dataset, at, create=False)
    if trash is None:
        return
    ep = session.execute(select(Episode).where(Episode.dataset_id == trash.id,
                                               Episode.episode_index == slot)).scalar_one_or_none()
    if ep is None:
        return
    extra = {k: v for k, v in (ep.extra or {}).items() if k != "trash"}
    extra["restored"] = {"slot": slot, "episode_index": new, "compaction": c.id, "at_wall_s": c.at_wall_s}
    ep.dataset_id, ep.episode_index, ep.extra = dataset.id, new, extra
    ep.status = EpisodeStatus.ACTIVE.value
    ep.updated_at = at
    session.flush()


def _empty(session: Session, dataset: Dataset, c: Compaction, at: datetime) -> None:
    trash = trash_row(session, dataset, at, create=False)
    if trash is None:
        return
    gone = list(session.execute(select(Episode).where(Episode.dataset_id == trash.id,
                                                      Episode.episode_index.in_(c.emptied))).scalars())
    if not gone:
        return
    archive = _archive(session, dataset, c, at)
    for ep in gone:
        ep.dataset_id = archive.id
        ep.status = EpisodeStatus.MISSING.value
        ep.extra = {**(ep.extra or {}), "purged": {"compaction": c.id, "at_wall_s": c.at_wall_s,
                                                   "episode_index": (ep.extra or {}).get("trash", {}).get(
                                                       "episode_index", ep.episode_index)}}
        ep.updated_at = at
    session.flush()


def apply_compaction(session: Session, dataset: Dataset, c: Compaction, at: datetime) -> None:
    if c.kind == "restore":
        _restore(session, dataset, c, at)
    elif c.kind == "empty_trash":
        _empty(session, dataset, c, at)
    if c.kind in ("restore", "empty_trash"):
        dataset.compaction_id = c.id
        dataset.updated_at = at
        session.flush()
        return
    rows = {ep.episode_index: ep for ep in session.execute(
        select(Episode).where(Episode.dataset_id == dataset.id)).scalars()}
    if c.kind == "trash":
        _trash(session, dataset, c, rows, at)
    gone = [rows[old] for old in c.purged if old in rows] if c.kind == "purge" else []
    if gone:
        archive = _archive(session, dataset, c, at)
        for ep in gone:
            ep.dataset_id = archive.id
            ep.status = EpisodeStatus.MISSING.value
            ep.extra = {**(ep.extra or {}), "purged": {"compaction": c.id, "at_wall_s": c.at_wall_s,
                                                       "episode_index": ep.episode_index}}
            ep.updated_at = at
        session.flush()
    for old in sorted(c.renumbered):
        new = c.renumbered[old]
        ep = rows.get(old)
        if ep is not None and new != old:
            ep.episode_index = new  # new < old, and every smaller old index has moved already
            ep.updated_at = at
            session.flush()
    dataset.compaction_id = c.id
    dataset.updated_at = at
    session.flush()


def apply_compactions(session: Session, dataset: Dataset, root: Path | str, at: datetime) -> list[str]:
    """Apply the purges of ``root`` the index lacks; returns their ids (empty: up to date)."""
    pending = pending_compactions(dataset, root)
    for c in pending:
        apply_compaction(session, dataset, c, at)
    return [c.id for c in pending]
