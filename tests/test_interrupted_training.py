"""Episodes flagged ``interrupted`` (partial, recovered after a crash or kill) stay out of training by
default: ``reflex-station train``'s data source, the train / lerobot-train job kinds' source and a
screened selection; ``include_interrupted`` / ``--include-interrupted`` brings them back."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from policy_helpers import write_dataset
from sqlalchemy import select

from policy.data import resolve_source
from server.jobs import sources
from server.jobs.kinds import JobContext, ParamError
from storage.index.models import Episode
from storage.index.reindex import reader_source, reindex
from storage.index.schema import open_index
from storage.outcomes import record_selection


def _flag_recovered(root: Path, episode: int) -> None:
    """What start-up recovery writes for a partial episode: its sidecar report says ``recovered``."""
    path = root / f"meta/reflex_station/episodes/chunk-000/episode-{episode:06d}.json"
    record = json.loads(path.read_text())
    record["report"]["recovered"] = True
    path.write_text(json.dumps(record))


@pytest.fixture()
def station(tmp_path: Path):
    root = write_dataset(tmp_path / "datasets" / "pool")
    _flag_recovered(root, 1)
    db = open_index(f"sqlite:///{tmp_path / 'index.sqlite'}")
    db.run(lambda s: reindex(s, root, reader_source(root)))
    yield tmp_path, root, db
    db.close()


def test_train_source_leaves_interrupted_episodes_out_unless_asked(station) -> None:
    data_dir, _root, db = station
    with db.session() as s:
        assert dict(s.execute(select(Episode.episode_index, Episode.interrupted)).all())[1] is True
    src = resolve_source("pool", data_dir=data_dir)
    assert 1 not in src.episodes and src.episodes == (0, 2, 3) and src.interrupted_excluded == (1,)
    assert resolve_source("pool", data_dir=data_dir, include_interrupted=True).episodes == (0, 1, 2, 3)
    # A selection: the index's flag is honoured too.
    with db.session() as s:
        ids = {e.episode_index: e.id for e in s.scalars(select(Episode))}
    sel = db.run(lambda s: record_selection(s, "visual", {"n": 3}, list(ids.values()),
                                            [ids[0], ids[1], ids[2]]).id)
    src = resolve_source("pool", data_dir=data_dir, selection=sel)
    assert src.episodes == (0, 2) and src.interrupted_excluded == (1,)
    every = resolve_source("pool", data_dir=data_dir, selection=sel, include_interrupted=True)
    assert every.episodes == (0, 1, 2)


def test_job_sources_leave_interrupted_episodes_out_unless_asked(station) -> None:
    data_dir, _root, db = station
    assert sources.resolve_source(db, data_dir, "pool", None).episode_indices == (0, 2, 3)
    assert sources.resolve_source(db, data_dir, "pool", None, include_interrupted=True).episode_indices == \
        (0, 1, 2, 3)
    assert sources.resolve_source(db, data_dir, "pool", None, [1]).episode_indices == (1,)  # explicit list
    with db.session() as s:
        one = s.scalars(select(Episode.id).where(Episode.episode_index == 1)).one()
    sel = db.run(lambda s: record_selection(s, "visual", {"n": 1}, [one], [one]).id)
    with pytest.raises(ParamError, match="only interrupted"):
        sources.resolve_source(db, data_dir, None, sel)
    assert sources.resolve_source(db, data_dir, None, sel, include_interrupted=True).episode_indices == (1,)


def test_train_cli_and_job_pass_include_interrupted(station) -> None:
    from server.cli import build_parser
    from server.jobs.builtin import LerobotTrainParams, TrainParams, _train_command
    from server.train_cli import build_config

    args = build_parser().parse_args(["train", "--dataset", "pool", "--steps", "1", "--seed", "1", "--out",
                                      "x", "--include-interrupted"])
    assert build_config(args, 1).include_interrupted is True
    args = build_parser().parse_args(["train", "--dataset", "pool", "--steps", "1", "--seed", "1",
                                      "--out", "x"])
    assert build_config(args, 1).include_interrupted is False
    assert TrainParams().include_interrupted is False and LerobotTrainParams().include_interrupted is False

    data_dir, _, db = station
    ctx = JobContext(job_id=1, attempt=1, run_dir=data_dir / "run", data_dir=data_dir,
                     index_url=f"sqlite:///{data_dir / 'index.sqlite'}", python="python", index=db)
    with_them = TrainParams(dataset="pool", include_interrupted=True)
    assert "--include-interrupted" in _train_command(with_them, ctx)
    assert "--include-interrupted" not in _train_command(TrainParams(dataset="pool"), ctx)
