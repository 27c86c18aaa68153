"""Visual and contact screening: pure selection rules and pools read from a real SQLite index."""

from __future__ import annotations

import hashlib
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from controller.config_loader import ConfigError
from storage.consensus import Decision, Vote, consensus_of
from storage.index.adjudication import CuratedSelection, SelectionKind
from storage.index.db import IndexDB
from storage.index.models import Outcome
from storage.index.reindex import DatasetInfo, EpisodeRecord, ensure_dataset, index_episode
from storage.index.repo import IndexRequestError, ensure_annotator, set_label
from storage.index.schema import open_index
from storage.outcomes import adjudicate, record_selection
from storage.screening import (
    ContactScreening,
    PoolEpisode,
    ScreeningError,
    SelectMethod,
    VisualScreening,
    contact_screening,
    load_pool,
    visual_screening,
)

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
NAMES = ("ana", "bob", "cem", "dia", "eli")


def _consensus(label: str, deformed: int = 0, decision: Decision | None = None):  # type: ignore[no-untyped-def]
    votes = [Vote.of(n, label, i < deformed) for i, n in enumerate(NAMES)]
    return consensus_of(votes, decision=decision)


def _visual_pool() -> list[PoolEpisode]:
    """100 episodes: index % 10 in 0-4 stable clean, 5 stable deformed, 6 loose, 7 drop, 8 tie
    adjudicated stable, 9 tie adjudicated stable *with* deformation."""
    pool = []
    tie = [Vote.of(n, v) for n, v in zip(NAMES, ("stable", "stable", "loose", "loose", "drop"), strict=True)]
    for i in range(100):
        kind = i % 10
        if kind <= 4:
            c = _consensus("stable", deformed=1)  # one flag of five: not deformed by majority
        elif kind == 5:
            c = _consensus("stable", deformed=3)
        elif kind == 6:
            c = _consensus("loose")
        elif kind == 7:
            c = _consensus("drop")
        else:
            c = consensus_of(tie, decision=Decision("root", Outcome.STABLE, kind == 9, "re-watched", T0))
        pool.append(PoolEpisode(1000 + i, 1, "manual", i, c))
    return pool


def test_visual_screening_keeps_resolved_stable_without_deformation() -> None:
    pool = _visual_pool()
    selection = visual_screening(pool, VisualScreening(n=30, seed=7))
    assert [e.episode_index % 10 for e in selection.eligible] == [0, 1, 2, 3, 4, 8] * 10
    assert len(selection.selected) == 30
    assert set(selection.selected_episode_ids) <= {e.episode_id for e in selection.eligible}
    assert selection.source_episode_ids == [1000 + i for i in range(100)]
    assert selection.selected_episode_indices == sorted(selection.selected_episode_indices)
    assert selection.rule["criteria"].startswith("resolved outcome") and selection.rule["seed"] == 7
    assert (selection.rule["pool_size"], selection.rule["eligible"], selection.rule["n"]) == (100, 60, 30)
    assert selection.rule["consensus_rule"] == {"required_labels": 5, "agreement_threshold": 3}
    record = selection.to_json()
    assert record["kind"] == "visual" and len(record["source_episodes"]) == 100
    assert record["selected_episodes"][0].keys() == {"episode_id", "dataset", "episode_index"}


def test_seeded_selection_is_reproducible_and_documented() -> None:
    pool = _visual_pool()
    first = visual_screening(pool, VisualScreening(seed=3))
    again = visual_screening(list(reversed(pool)), VisualScreening(seed=3))
    other = visual_screening(pool, VisualScreening(seed=4))
    assert first.selected == again.selected
    assert first.selected != other.selected
    # The recorded order is the whole rule: recompute it from the record alone.
    eligible = first.eligible
    by_hash = sorted(eligible,
                     key=lambda e: hashlib.sha256(f"3:manual:{e.episode_index}".encode()).hexdigest())
    assert {e.episode_index for e in by_hash[:30]} == set(first.selected_episode_indices)
    # A new episode joining the pool displaces at most one episode.
    extra = PoolEpisode(5000, 1, "manual", 100, _consensus("stable"))
    grown = visual_screening([*pool, extra], VisualScreening(seed=3))
    assert len(set(first.selected_episode_ids) - set(grown.selected_episode_ids)) <= 1


def test_first_n_takes_the_lowest_indices() -> None:
    selection = visual_screening(_visual_pool(), VisualScreening(n=12, method=SelectMethod.FIRST))
    assert selection.selected_episode_indices == [0, 1, 2, 3, 4, 8, 10, 11, 12, 13, 14, 18]
    assert selection.rule["method"] == "first" and selection.rule["seed"] is None
    by_name = visual_screening(_visual_pool(), VisualScreening(n=12, method="first"))  # type: ignore[arg-type]
    assert by_name.selected == selection.selected


def test_visual_screening_refuses_unfinished_or_thin_pools() -> None:
    pool = _visual_pool()
    pending = PoolEpisode(9999, 1, "manual", 200, consensus_of([Vote.of("ana", "stable")]))
    with pytest.raises(ScreeningError, match=r"1 pool episodes have no final.*manual#200 \(pending\)"):
        visual_screening([*pool, pending])
    lenient = visual_screening([*pool, pending], VisualScreening(require_resolved=False))
    assert lenient.rule["unresolved_in_pool"] == 1
    assert 9999 not in {e.episode_id for e in lenient.eligible}
    with pytest.raises(ScreeningError, match="only 60 of 100"):
        visual_screening(pool, VisualScreening(n=61))
    with pytest.raises(ScreeningError, match="more than once"):
        visual_screening([*pool, pool[0]])
    with pytest.raises(ScreeningError, match="needs each episode's consensus"):
        visual_screening([PoolEpisode(1, 1, "manual", 0)], VisualScreening(n=1))
    with pytest.raises(ConfigError, match="n"):
        visual_screening(pool, VisualScreening(n=0))


def _contact(index: int, cq: int, near: int) -> PoolEpisode:
    return PoolEpisode(100 + index, 1, "fresh", index, None, cq_frames=cq, cq_near_frames=near)


def test_contact_screening_ranks_by_cq_near_occupancy() -> None:
    pool = [
        _contact(0, 100, 50),  # 0.50
        _contact(1, 10, 9),  # 0.90
        _contact(2, 0, 0),  # no CQ frames: ranks last
        _contact(3, 200, 100),  # 0.50, more near frames than #0: ranks above it
        _contact(4, 100, 50),  # 0.50, same as #0: pool order breaks the tie
        _contact(5, 40, 0),  # 0.00, but has contact: above #2
    ]
    selection = contact_screening(pool, ContactScreening(n=3))
    assert [e.episode_index for e in selection.ranking] == [1, 3, 0, 4, 5, 2]
    assert selection.selected_episode_indices == [0, 1, 3]
    assert selection.rule["cutoff_occupancy"] == 0.5 and selection.rule["n"] == 3
    record = selection.to_json()
    assert record["ranking"][0]["cq_near_occupancy"] == 0.9
    assert record["ranking"][-1]["cq_near_occupancy"] is None
    assert contact_screening(list(reversed(pool)), ContactScreening(n=3)).selected == selection.selected
    with pytest.raises(ScreeningError, match="has 6 episodes"):
        contact_screening(pool, ContactScreening(n=7))


def test_contact_screening_top_30_of_100() -> None:
    rng = np.random.default_rng(11)
    cq = rng.integers(1, 300, size=100)
    near = np.array([int(rng.integers(0, c + 1)) for c in cq])
    pool = [_contact(i, int(c), int(n)) for i, (c, n) in enumerate(zip(cq, near, strict=True))]
    selection = contact_screening(pool)
    kept = {e.episode_index for e in selection.selected}
    occupancy = near / cq
    assert len(kept) == 30
    assert min(occupancy[list(kept)]) >= max(occupancy[[i for i in range(100) if i not in kept]])


# ------------------------------------------------------------------------------------- the index


def _trace(cq_near: int, cq_far: int, idle: int = 5) -> np.ndarray:
    """F_n,min trace: ``idle`` frames without contact, then near-band (2.4) and far (4.0) CQ frames."""
    return np.array([0.2] * idle + [2.4] * cq_near + [4.0] * cq_far)


@pytest.fixture
def db(tmp_path: Path) -> IndexDB:
    index = open_index(f"sqlite:///{tmp_path / 'index.sqlite'}")
    yield index
    index.close()


def _index(db: IndexDB, root: Path, traces: list[np.ndarray], modes: list[str]) -> int:
    with db.transaction() as s:
        dataset = ensure_dataset(s, root, DatasetInfo("manual-100", 30.0, {}, "v3.0"), now=T0)
        for i, (trace, mode) in enumerate(zip(traces, modes, strict=True)):
            index_episode(s, dataset, EpisodeRecord(index=i, length=trace.size, fps=30.0, task="grasp",
                                                    metadata={"mode": mode}, fn_min=trace), now=T0)
        return dataset.id


def test_pools_come_from_the_index(db: IndexDB, tmp_path: Path) -> None:
    traces = [_trace(10, 10), _trace(18, 2), _trace(0, 0), _trace(5, 15), _trace(30, 0)]
    dataset_id = _index(db, tmp_path / "ds", traces, ["manual"] * 4 + ["reflex"])
    with db.session() as s:
        pool = load_pool(s, dataset_id=dataset_id, mode="manual")
        subset = load_pool(s, dataset_id=dataset_id, episode_indices=[1, 3])
        with pytest.raises(ScreeningError, match=r"\[4\] are not active episodes"):
            load_pool(s, dataset_id=dataset_id, episode_indices=[1, 4], mode="manual")
    assert [(e.episode_index, e.cq_near_occupancy) for e in pool] == [
        (0, 0.5), (1, 0.9), (2, None), (3, 0.25)]
    assert [e.episode_index for e in subset] == [1, 3]
    selection = contact_screening(pool, ContactScreening(n=2))
    assert selection.selected_episode_indices == [0, 1]
    with db.transaction() as s:
        row = record_selection(s, selection.kind, selection.rule, selection.source_episode_ids,
                               selection.selected_episode_ids, now=T0)
        with pytest.raises(IndexRequestError, match="not in the source pool"):
            record_selection(s, "contact", {}, [pool[0].episode_id], [pool[1].episode_id])
        with pytest.raises(IndexRequestError, match="no episodes with ids"):
            record_selection(s, "contact", {}, [987654], [])
    with db.session() as s:
        stored = s.execute(select(CuratedSelection)).scalar_one()
        assert (stored.id, stored.kind) == (row.id, SelectionKind.CONTACT.value)
        assert stored.selected_episode_ids == selection.selected_episode_ids
        assert stored.rule["criteria"] == selection.rule["criteria"] and stored.created_at == T0


def test_visual_screening_from_labels_in_the_index(db: IndexDB, tmp_path: Path) -> None:
    outcomes = ["stable", "stable", "drop", "stable", "tie", "stable"]
    dataset_id = _index(db, tmp_path / "ds", [_trace(3, 3)] * len(outcomes), ["manual"] * len(outcomes))
    with db.transaction() as s:
        annotators = [ensure_annotator(s, n, now=T0).id for n in NAMES]
        admin = ensure_annotator(s, "root", "admin", now=T0).id
        pool = load_pool(s, dataset_id=dataset_id)
        for episode, outcome in zip(pool, outcomes, strict=True):
            labels = ("stable", "stable", "loose", "loose", "drop") if outcome == "tie" else (outcome,) * 5
            for k, (annotator, label) in enumerate(zip(annotators, labels, strict=True)):
                # Episode 3: three of five saw deformation.
                set_label(s, episode.episode_id, annotator, label,
                          deformation=episode.episode_index == 3 and k < 3, now=T0)
    with db.session() as s, pytest.raises(ScreeningError, match=r"manual-100#4 \(needs_adjudication\)"):
        visual_screening(load_pool(s, dataset_id=dataset_id), VisualScreening(n=2))
    with db.transaction() as s:
        adjudicate(s, pool[4].episode_id, admin, "stable", reason="holds after a wobble", now=T0)
    with db.session() as s:
        selection = visual_screening(load_pool(s, dataset_id=dataset_id),
                                     VisualScreening(n=4, method=SelectMethod.FIRST))
    assert [e.episode_index for e in selection.eligible] == [0, 1, 4, 5]
    assert selection.selected_episode_indices == [0, 1, 4, 5]
