"""What a job trains on or exports: a dataset (by index name or path) or a screened selection.

``resolve_source`` answers with the dataset root and the episode indices to use, or raises a
``ParamError`` naming the field (``dataset``, ``selection_id`` or ``episodes``). Episodes the index
flags ``interrupted`` (partial, recovered after a crash or kill) are left out of a dataset's or a
selection's episodes unless ``include_interrupted``; an explicit ``episodes`` list is taken as given.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.jobs.kinds import ParamError


@dataclass(frozen=True, slots=True)
class Source:
    root: Path
    name: str
    episode_indices: tuple[int, ...]
    selection_id: int | None = None
    frames: int = 0


def _dataset_root(index: Any, data_dir: Path, dataset: str) -> tuple[Path, str]:
    from sqlalchemy import select

    from storage.index.models import Dataset

    with index.session() as session:
        rows = session.execute(select(Dataset).where(Dataset.name == dataset)).scalars().all()
    if len(rows) > 1:
        roots = ", ".join(r.root_path for r in rows)
        raise ParamError(("dataset",), f"{len(rows)} datasets are named {dataset!r} ({roots}); give its path")
    if rows:
        return Path(rows[0].root_path), rows[0].name
    for candidate in (Path(dataset), data_dir / "datasets" / dataset):
        if (candidate / "meta" / "info.json").is_file():
            return candidate.resolve(), candidate.resolve().name
    raise ParamError(
        ("dataset",), f"no dataset {dataset!r} in the index, under {data_dir / 'datasets'} or at that path"
    )


def _interrupted(index: Any, root: Path) -> set[int]:
    """Episode indices of ``root`` the index flags interrupted (empty when it does not know ``root``)."""
    from sqlalchemy import select

    from storage.index.models import Dataset, Episode
    from storage.index.reindex import root_key

    with index.session() as session:
        return set(session.execute(
            select(Episode.episode_index).join(Dataset, Dataset.id == Episode.dataset_id)
            .where(Dataset.root_path == root_key(root), Episode.interrupted.is_(True))).scalars())


def resolve_source(
    index: Any,
    data_dir: Path,
    dataset: str | None,
    selection_id: int | None,
    episodes: list[int] | None = None,
    include_interrupted: bool = False,
) -> Source:
    from sqlalchemy import select

    from storage.errors import DatasetError
    from storage.index.adjudication import CuratedSelection
    from storage.index.models import Dataset, Episode
    from storage.reader import DatasetReader

    if (dataset is None) == (selection_id is None):
        raise ParamError(("dataset",), "give either a dataset (name or path) or a selection_id")
    if selection_id is not None:
        if episodes is not None:
            raise ParamError(("episodes",), "a selection already names its episodes")
        with index.session() as session:
            sel = session.get(CuratedSelection, selection_id)
            if sel is None:
                raise ParamError(("selection_id",), f"no screened selection with id {selection_id}")
            rows = session.execute(
                select(Episode, Dataset)
                .join(Dataset, Dataset.id == Episode.dataset_id)
                .where(Episode.id.in_(sel.selected_episode_ids))
            ).all()
        by_id = {ep.id: (ep, ds) for ep, ds in rows}
        missing = [i for i in sel.selected_episode_ids if i not in by_id]
        if missing or not by_id:
            raise ParamError(("selection_id",), f"selection {selection_id}: episodes {missing} are gone")
        roots = {ds.root_path for _, ds in by_id.values()}
        if len(roots) != 1:
            raise ParamError(("selection_id",), f"selection {selection_id} spans {len(roots)} datasets")
        _, ds = next(iter(by_id.values()))
        root, name = Path(ds.root_path), ds.name
        indices = [by_id[i][0].episode_index for i in sel.selected_episode_ids
                   if include_interrupted or not by_id[i][0].interrupted]
        if not indices:
            raise ParamError(("selection_id",), f"selection {selection_id} holds only interrupted episodes "
                             "(pass include_interrupted to use them)")
    else:
        assert dataset is not None
        root, name = _dataset_root(index, data_dir, dataset)
        indices = list(episodes) if episodes is not None else []
    try:
        reader = DatasetReader(root)
        if not indices:
            flagged = set() if include_interrupted else _interrupted(index, root)
            indices = [e.index for e in reader.episodes() if not e.deleted
                       and (include_interrupted or not (e.report or {}).get("recovered"))
                       and e.index not in flagged]
        lengths = [reader.episode(i).length for i in indices]
    except (DatasetError, KeyError, IndexError) as exc:
        field = "episodes" if episodes is not None else ("selection_id" if selection_id else "dataset")
        raise ParamError((field,), f"{root}: {exc}") from None
    if not indices:
        raise ParamError(("dataset",), f"{root} has no active episodes")
    if len(set(indices)) != len(indices):
        raise ParamError(("episodes",), "episode indices repeat")
    return Source(root, name, tuple(indices), selection_id, sum(lengths))
