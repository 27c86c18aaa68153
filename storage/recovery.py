"""Start-up recovery: what a recorder does before it opens a dataset that a crash or kill left behind.

``recover_dataset`` runs ``fsck --repair`` when the dataset has a staged episode (an interrupted
recording or save): a save that reached its commit manifest is finished, a recording with at least
one second of complete frames is kept as a partial episode (its sidecar record says ``recovered``;
the index flags it ``interrupted``), anything else is discarded. ``sync_index`` then re-reads the
dataset into the index when the index lacks episodes the dataset has (a kill between the durable
save and the index write, or a recovered episode). So no operator has to stop the station and run
``fsck`` before recording again.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from storage import layout
from storage.staging import staged_episode_dirs

log = logging.getLogger("reflex_station.recovery")


def recover_dataset(root: Path) -> tuple[str, ...]:
    """Repair ``root`` if it holds a staged episode, and move deletes still pending to the trash;
    returns the actions (empty: nothing to do).

    Must run before a writer opens ``root`` (the repair takes the dataset's lock)."""
    from storage.compact import remove_leftovers

    root = Path(root)
    from storage.trash import apply_deletes, remove_trash_leftovers

    for leftover in remove_leftovers(root):  # an interrupted rebuild's copy (the live dataset is whole)
        log.warning("removed %s, left by an interrupted delete, restore or purge", leftover)
    if not (root / layout.INFO_PATH).is_file():
        return ()
    for leftover in remove_trash_leftovers(root):
        log.warning("removed %s from the trash (not listed by the dataset)", leftover)
    actions: tuple[str, ...] = ()
    if staged_episode_dirs(root):
        from storage.fsck import repair

        report = repair(root)
        for action in report.actions:
            log.warning("recovered %s: %s", root, action)
        actions = tuple(report.actions)
    if not staged_episode_dirs(root):
        done = apply_deletes(root)  # deletes still pending when the station stopped or was killed
        if done is not None:
            log.warning("moved episodes %s of %s to the trash (deleted while recording)",
                        list(done.purged), root)
            actions += (f"moved deleted episodes {list(done.purged)} to the trash",)
    return actions


def sync_index(index: Any, root: Path) -> bool:
    """Reindex ``root`` when the index has fewer of its episodes than the dataset, or has not followed a
    purge of it yet (``storage.index.compaction``); returns whether it did."""
    from sqlalchemy import func, select

    from storage.dataset import load_info
    from storage.index.compaction import pending_compactions
    from storage.index.models import Dataset, Episode
    from storage.index.reindex import reader_source, reindex, root_key

    root = Path(root)
    if not (root / layout.INFO_PATH).is_file():
        return False
    on_disk = int(load_info(root).get("total_episodes", 0))
    with index.session() as session:
        indexed = session.execute(
            select(func.count(Episode.id)).join(Dataset, Dataset.id == Episode.dataset_id)
            .where(Dataset.root_path == root_key(root))).scalar_one()
        row = session.execute(select(Dataset).where(Dataset.root_path == root_key(root))).scalar_one_or_none()
        behind = row is not None and bool(pending_compactions(row, root))
    if indexed >= on_disk and not behind:
        return False
    source = reader_source(root)
    index.run(lambda session: reindex(session, root, source))
    if behind:
        log.warning("the index followed a delete, restore or purge of %s (labels stay with their episodes)",
                    root)
    else:
        log.warning("indexed %d episode(s) of %s that the index lacked", on_disk - indexed, root)
    return True
