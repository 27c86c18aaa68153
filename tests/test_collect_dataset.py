"""``reflex-station collect --out DIR`` records LeRobot datasets and index rows (append across runs)."""

from __future__ import annotations

import io

from sqlalchemy import select

from server.commands import collect
from storage.index.models import Episode
from storage.index.schema import open_index
from storage.reader import DatasetReader


def _run(argv: list[str]) -> str:
    parser = collect.argparse.ArgumentParser()
    collect.add_arguments(parser)
    stream = io.StringIO()
    assert collect.run(parser.parse_args(argv), stream=stream) == 0
    return stream.getvalue()


def test_collect_writes_a_dataset_and_index_rows_and_appends(tmp_path):
    out = tmp_path / "data"
    base = ["--mode", "reflex", "--episodes", "1", "--out", str(out), "--no-tactile-video"]
    _run([*base, "--seed", "3"])
    _run([*base, "--seed", "4"])  # a second run appends to the same dataset
    root = out / "datasets" / "sim_reflex_plastic_cup"
    reader = DatasetReader(root)
    episodes = list(reader.episodes())
    assert [e["episode_index"] for e in episodes] == [0, 1]
    assert [e["seed"] for e in episodes] == [3, 4]
    for info in episodes:
        frames = reader.frames(info["episode_index"])
        n = info["length"]
        assert n > 100 and frames["observation.state"].shape == (n, 7)
        # Realized action: the follower state one frame later.
        assert (frames["action"][:-1] == frames["observation.state"][1:]).all()
        assert frames["tactile.fn_min"].max() > 1.5  # the reflex reached grasp onset
        assert info["extra"]["suggested_outcome"] in ("stable", "loose", "drop")
        assert len(reader.video_array(info["episode_index"], "observation.images.front")) == n
    with open_index(f"sqlite:///{out / 'index.sqlite'}") as db, db.session() as session:
        rows = session.scalars(select(Episode).order_by(Episode.episode_index)).all()
        assert [(r.episode_index, r.mode, r.seed) for r in rows] == [(0, "reflex", 3), (1, "reflex", 4)]
        assert all(r.suggested_outcome in ("stable", "loose", "drop") and r.cq_frames > 0 for r in rows)
