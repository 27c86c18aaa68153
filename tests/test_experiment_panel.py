"""The simulated annotator panel: stated error model, deterministic votes, marked as simulated."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from experiment.simulated_panel import (
    ADJUDICATOR,
    NAME_PREFIX,
    PanelErrorModel,
    adjudicate_ties,
    label_episodes,
    simulated_votes,
)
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


def test_ties_are_ruled_for_the_suggestion_by_a_simulated_adjudicator(tmp_path: Path) -> None:
    from storage.consensus import ConsensusStatus
    from storage.index.models import AnnotatorRole
    from storage.index.repo import ensure_annotator, set_label
    from storage.outcomes import adjudications_of

    db = open_index(f"sqlite:///{tmp_path / 'index.sqlite'}")
    try:
        with db.transaction() as s:
            ds = ensure_dataset(s, tmp_path / "ds", DatasetInfo("sim", 30.0, {}, "v3.0"), now=T0)
            for i in range(2):
                index_episode(s, ds, EpisodeRecord(
                    index=i, length=3, fps=30.0, task="grasp", fn_min=np.zeros(3),
                    metadata={"mode": "reflex", "suggested_outcome": "loose",
                              "suggested_deformation": True}), now=T0)
            tied, decided = (e.id for e in ds.episodes)
            raters = [ensure_annotator(s, f"{NAME_PREFIX}{k}", AnnotatorRole.ANNOTATOR).id
                      for k in range(1, 6)]
            for rater, vote in zip(raters, ["stable", "stable", "drop", "drop", "loose"], strict=True):
                set_label(s, tied, rater, Outcome(vote))  # 2 / 2 / 1: no majority
            for rater in raters:
                set_label(s, decided, rater, Outcome.DROP)
            assert episode_consensus(s, episode_ids=[tied])[tied].status is ConsensusStatus.NEEDS_ADJUDICATION
            assert adjudicate_ties(s, [tied, decided]) == [tied]
            assert adjudicate_ties(s, [tied, decided]) == []  # a rerun changes nothing
        with db.session() as s:
            by_id = episode_consensus(s, episode_ids=[tied, decided])
            assert by_id[tied].status is ConsensusStatus.ADJUDICATED and by_id[tied].label is Outcome.LOOSE
            assert by_id[decided].label is Outcome.DROP and not adjudications_of(s, decided)
            (ruling,) = adjudications_of(s, tied)
            assert ruling.deformation is True and ruling.reason.startswith("simulated adjudication")
            assert s.get(Annotator, ruling.admin_id).name == ADJUDICATOR
    finally:
        db.close()
