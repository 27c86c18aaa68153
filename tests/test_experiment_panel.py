"""The simulated annotator panel: stated error model, deterministic votes, marked as simulated."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from experiment.simulated_panel import NAME_PREFIX, PanelErrorModel, label_episodes, simulated_votes
from storage.index.models import Annotator, Label, Outcome
from storage.index.reindex import DatasetInfo, EpisodeRecord, ensure_dataset, index_episode
from storage.index.schema import open_index
from storage.outcomes import episode_consensus

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)


def test_perfect_panel_repeats_the_suggestion() -> None:
    votes = simulated_votes("loose", True, seed=3, episode_id=9,
                            model=PanelErrorModel(p_confuse=0.0, p_deformation_flip=0.0))
    assert [(v.label, v.deformation) for v in votes] == [(Outcome.LOOSE, True)] * 5
    assert [v.annotator for v in votes] == [f"{NAME_PREFIX}{k}" for k in range(1, 6)]


def test_confusions_are_adjacent_only_and_at_the_stated_rate() -> None:
    model = PanelErrorModel(p_confuse=0.3)
    stable = [v.label for e in range(400) for v in simulated_votes("stable", False, seed=1, episode_id=e,
                                                                    model=model)]
    drop = [v.label for e in range(400) for v in simulated_votes("drop", False, seed=1, episode_id=e,
                                                                  model=model)]
    assert set(stable) == {Outcome.STABLE, Outcome.LOOSE}  # never stable -> drop
    assert set(drop) == {Outcome.DROP, Outcome.LOOSE}
    rate = np.mean([v != Outcome.STABLE for v in stable])
    assert 0.25 < rate < 0.35  # 2000 votes: sd of the estimate is 0.01


def test_votes_are_deterministic_per_seed() -> None:
    a = simulated_votes("stable", False, seed=5, episode_id=2, model=PanelErrorModel(p_confuse=0.5))
    b = simulated_votes("stable", False, seed=5, episode_id=2, model=PanelErrorModel(p_confuse=0.5))
    assert a == b


@pytest.mark.parametrize("kwargs", [{"annotators": 0}, {"p_confuse": 1.5}, {"p_deformation_flip": -0.1}])
def test_bad_models_are_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        PanelErrorModel(**kwargs)


def test_labels_written_to_the_index_are_marked_simulated(tmp_path: Path) -> None:
    db = open_index(f"sqlite:///{tmp_path / 'index.sqlite'}")
    try:
        with db.transaction() as s:
            ds = ensure_dataset(s, tmp_path / "ds", DatasetInfo("sim", 30.0, {}, "v3.0"), now=T0)
            for i, outcome in enumerate(["stable", "drop"]):
                index_episode(s, ds, EpisodeRecord(
                    index=i, length=3, fps=30.0, task="grasp", fn_min=np.zeros(3),
                    metadata={"mode": "reflex", "suggested_outcome": outcome,
                              "suggested_deformation": False}), now=T0)
            ids = [e.id for e in ds.episodes]
            assert label_episodes(s, ids, seed=0, model=PanelErrorModel(p_confuse=0.0)) == 10
            # Re-running writes the same labels (revisions bump, nothing duplicates).
            label_episodes(s, ids, seed=0, model=PanelErrorModel(p_confuse=0.0))
        with db.session() as s:
            labels = s.execute(select(Label)).scalars().all()
            assert len(labels) == 10 and all(lb.note.startswith("simulated annotator") for lb in labels)
            names = s.execute(select(Annotator.name)).scalars().all()
            assert sorted(names) == [f"{NAME_PREFIX}{k}" for k in range(1, 6)]
            by_id = episode_consensus(s, episode_ids=ids)
            consensus = [by_id[i].label for i in ids]
            assert consensus == [Outcome.STABLE, Outcome.DROP]
            with pytest.raises(ValueError, match="no episodes"):
                label_episodes(s, [424242], seed=0)
    finally:
        db.close()
