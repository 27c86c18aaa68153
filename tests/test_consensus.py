"""Episode consensus: the pure rule, adjudication and locks in a real SQLite index, migration 0003."""

from __future__ import annotations

import itertools
from collections import Counter
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from alembic import command
from sqlalchemy import delete, inspect, select, text
from sqlalchemy.exc import IntegrityError

from controller.config_loader import ConfigError
from storage.consensus import (
    ConsensusRule,
    ConsensusStatus,
    Decision,
    Vote,
    consensus_of,
    status_counts,
)
from storage.index.adjudication import Adjudication
from storage.index.db import IndexDB, create_index_engine
from storage.index.models import Episode, Label, Outcome
from storage.index.reindex import DatasetInfo, EpisodeRecord, ensure_dataset, index_episode
from storage.index.repo import IndexRequestError, ensure_annotator, set_label
from storage.index.schema import alembic_config, current_revision, open_index, upgrade
from storage.outcomes import (
    ConsensusLockedError,
    adjudicate,
    adjudications_of,
    ensure_unlocked,
    episode_consensus,
    is_locked,
    load_episode_labels,
    lock_consensus,
    unlock_consensus,
)

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
INFO = DatasetInfo(name="cups", fps=30.0, features={}, codebase_version="v3.0")
NAMES = ("ana", "bob", "cem", "dia", "eli")


def votes(*labels: str, deformed: int = 0) -> list[Vote]:
    """One vote per label by ana, bob, ...; the first ``deformed`` of them flag deformation."""
    return [Vote.of(NAMES[i] if i < len(NAMES) else f"r{i}", label, i < deformed)
            for i, label in enumerate(labels)]


# ------------------------------------------------------------------------------------- pure rule


@pytest.mark.parametrize(("labels", "status", "label"), [
    (("stable",) * 5, ConsensusStatus.CONSENSUS, Outcome.STABLE),
    (("loose", "loose", "loose", "loose", "drop"), ConsensusStatus.CONSENSUS, Outcome.LOOSE),
    (("drop", "stable", "drop", "loose", "drop"), ConsensusStatus.CONSENSUS, Outcome.DROP),
    (("stable", "stable", "stable", "loose", "loose"), ConsensusStatus.CONSENSUS, Outcome.STABLE),
    (("stable", "stable", "loose", "loose", "drop"), ConsensusStatus.NEEDS_ADJUDICATION, None),
    (("stable", "stable", "stable", "stable"), ConsensusStatus.PENDING, None),
    ((), ConsensusStatus.PENDING, None),
])
def test_five_rater_majority(labels: tuple[str, ...], status: ConsensusStatus, label: Outcome | None) -> None:
    result = consensus_of(votes(*labels))
    assert (result.status, result.label, result.n_labels, result.threshold) == (status, label, len(labels), 3)
    assert result.counts == {o: labels.count(o.value) for o in Outcome}


def test_every_five_vote_pattern_needs_three_of_a_kind() -> None:
    seen = Counter()
    for combo in itertools.combinations_with_replacement([o.value for o in Outcome], 5):
        result = consensus_of(votes(*combo))
        top, top_count = Counter(combo).most_common(1)[0]
        if top_count >= 3:
            assert (result.status, result.label) == (ConsensusStatus.CONSENSUS, Outcome(top))
        else:
            assert (result.status, result.label) == (ConsensusStatus.NEEDS_ADJUDICATION, None)
        seen[result.status] += 1
    # 21 multisets of 5 votes over 3 classes; only the three 2-2-1 patterns are ties.
    assert seen == {ConsensusStatus.CONSENSUS: 18, ConsensusStatus.NEEDS_ADJUDICATION: 3}


def test_required_count_and_threshold_are_configurable() -> None:
    three = ConsensusRule(required_labels=3)
    assert consensus_of(votes("loose", "loose", "drop"), three).label is Outcome.LOOSE
    assert consensus_of(votes("loose", "stable", "drop"), three).status is ConsensusStatus.NEEDS_ADJUDICATION
    assert consensus_of(votes("loose", "loose"), three).status is ConsensusStatus.PENDING
    strict = ConsensusRule(required_labels=5, min_agreement=4)
    assert consensus_of(votes("stable", "stable", "stable", "drop", "drop"), strict).status \
        is ConsensusStatus.NEEDS_ADJUDICATION
    assert consensus_of(votes("stable", "stable", "stable", "stable", "drop"), strict).label is Outcome.STABLE
    # More labels than required (the rule was lowered after labeling): still a strict majority of all.
    tie = consensus_of(votes("stable", "stable", "drop", "drop"), three)
    assert (tie.status, tie.threshold) == (ConsensusStatus.NEEDS_ADJUDICATION, 3)
    four = ConsensusRule(required_labels=4)
    assert consensus_of(votes("stable", "stable", "drop", "drop"), four).status \
        is ConsensusStatus.NEEDS_ADJUDICATION


def test_rules_that_could_elect_two_outcomes_are_rejected() -> None:
    with pytest.raises(ConfigError, match="min_agreement"):
        consensus_of([], ConsensusRule(required_labels=5, min_agreement=2))
    with pytest.raises(ConfigError, match="min_agreement"):
        ConsensusRule(required_labels=5, min_agreement=6).validate()
    with pytest.raises(ConfigError, match="required_labels"):
        ConsensusRule(required_labels=0).validate()


def test_deformation_flag_by_strict_majority() -> None:
    stable = ("stable",) * 5
    assert consensus_of(votes(*stable, deformed=3)).deformation is True
    assert consensus_of(votes(*stable, deformed=2)).deformation is False
    assert consensus_of(votes(*stable, deformed=2)).deformation_votes == 2
    even = ConsensusRule(required_labels=4)
    assert consensus_of(votes("stable", "stable", "stable", "stable", deformed=2), even).deformation is False
    # Undecided outcomes decide no flag either.
    assert consensus_of(votes("stable", "stable", deformed=2)).deformation is None
    assert consensus_of(votes("stable", "stable", "loose", "loose", "drop", deformed=5)).deformation is None


def test_an_adjudication_decides_and_keeps_what_the_votes_said() -> None:
    decision = Decision("root", Outcome.LOOSE, True, "object slid at 4 s in the wrist view", T0)
    tie = consensus_of(votes("stable", "stable", "loose", "loose", "drop"), decision=decision)
    assert (tie.status, tie.label, tie.deformation, tie.majority_label) == (
        ConsensusStatus.ADJUDICATED, Outcome.LOOSE, True, None)
    assert tie.resolved
    assert tie.to_json()["status"] == "adjudicated" and tie.to_json()["counts"] == {
        "stable": 2, "loose": 2, "drop": 1}


def test_an_annotator_votes_once() -> None:
    with pytest.raises(ValueError, match="ana"):
        consensus_of([Vote.of("ana", "stable"), Vote.of("ana", "drop")])
    with pytest.raises(ValueError):
        Vote.of("ana", "wobbly")


def test_status_counts_lists_all_four() -> None:
    results = [consensus_of(votes("stable")), consensus_of(votes(*("drop",) * 5))]
    assert status_counts(results) == {"pending": 1, "consensus": 1, "needs_adjudication": 0, "adjudicated": 0}


# ------------------------------------------------------------------------------------- the index


@pytest.fixture
def db(tmp_path: Path) -> IndexDB:
    index = open_index(f"sqlite:///{tmp_path / 'index.sqlite'}")
    yield index
    index.close()


def _setup(db: IndexDB, root: Path, patterns: list[tuple[str, ...]]) -> tuple[list[int], dict[str, int], int]:
    """Episodes labeled with the given label patterns by ana, bob, ...; plus an admin."""
    with db.transaction() as s:
        dataset = ensure_dataset(s, root, INFO, now=T0)
        episode_ids = [index_episode(s, dataset, EpisodeRecord(
            index=i, length=3, fps=30.0, task="grasp", metadata={"mode": "manual"},
            fn_min=np.array([0.0, 2.0, 2.5])), now=T0).id for i in range(len(patterns))]
        annotators = {name: ensure_annotator(s, name, now=T0).id for name in NAMES}
        admin = ensure_annotator(s, "root", "admin", now=T0).id
        for episode_id, pattern in zip(episode_ids, patterns, strict=True):
            for name, label in zip(NAMES, pattern, strict=False):
                set_label(s, episode_id, annotators[name], label, deformation=name == "ana", now=T0)
    return episode_ids, annotators, admin


TIE = ("stable", "stable", "loose", "loose", "drop")
MAJORITY = ("drop", "drop", "drop", "loose", "stable")


def test_status_of_episodes_from_the_index(db: IndexDB, tmp_path: Path) -> None:
    ids, _, _ = _setup(db, tmp_path / "ds", [MAJORITY, TIE, ("stable",) * 3, ()])
    with db.session() as s:
        result = episode_consensus(s)
        by_dataset = episode_consensus(s, dataset_id=s.get(Episode, ids[0]).dataset_id)
        three = episode_consensus(s, episode_ids=[ids[2]], rule=ConsensusRule(required_labels=3))
    assert [result[i].status for i in ids] == [
        ConsensusStatus.CONSENSUS, ConsensusStatus.NEEDS_ADJUDICATION, ConsensusStatus.PENDING,
        ConsensusStatus.PENDING]
    assert result[ids[0]].label is Outcome.DROP and result[ids[0]].deformation is False  # 1 of 5 flagged
    assert by_dataset == result
    assert list(three) == [ids[2]] and three[ids[2]].label is Outcome.STABLE


def test_an_admin_adjudicates_a_tie_with_a_reason(db: IndexDB, tmp_path: Path) -> None:
    ids, annotators, admin = _setup(db, tmp_path / "ds", [MAJORITY, TIE, ("stable",) * 4])
    majority, tie, pending = ids
    with pytest.raises(IndexRequestError, match="only an admin"), db.transaction() as s:
        adjudicate(s, tie, annotators["ana"], "loose", reason="because")
    with pytest.raises(IndexRequestError, match="needs a reason"), db.transaction() as s:
        adjudicate(s, tie, admin, "loose", reason="   ")
    with pytest.raises(IndexRequestError, match="4 of 5 labels"), db.transaction() as s:
        adjudicate(s, pending, admin, "stable", reason="looks fine")
    with pytest.raises(IndexRequestError, match=r"already has a consensus \(drop\)"), db.transaction() as s:
        adjudicate(s, majority, admin, "stable", reason="disagree")
    with pytest.raises(IndexRequestError, match="stable, loose, drop"), db.transaction() as s:
        adjudicate(s, tie, admin, "wobbly", reason="x")

    with db.transaction() as s:
        adjudicate(s, tie, admin, "loose", reason="cup migrates in the front view", deformation=True, now=T0)
    with db.session() as s:
        result = episode_consensus(s)[tie]
        assert (result.status, result.label, result.deformation) == (ConsensusStatus.ADJUDICATED,
                                                                     Outcome.LOOSE, True)
        assert is_locked(s, tie) and not is_locked(s, majority)
    # A correction is a new decision; the latest counts and both stay on record.
    with db.transaction() as s:
        adjudicate(s, tie, admin, "drop", reason="re-watched: it falls at the end",
                   now=T0 + timedelta(hours=1))
    with db.session() as s:
        assert episode_consensus(s)[tie].label is Outcome.DROP
        assert [(a.label, a.reason) for a in adjudications_of(s, tie)] == [
            ("loose", "cup migrates in the front view"), ("drop", "re-watched: it falls at the end")]
        (loaded,) = load_episode_labels(s, episode_ids=[tie])
        assert loaded.locked and loaded.decision.admin == "root" and loaded.decision.decided_at == \
            T0 + timedelta(hours=1)


def test_locks_gate_label_changes(db: IndexDB, tmp_path: Path) -> None:
    ids, annotators, admin = _setup(db, tmp_path / "ds", [MAJORITY, TIE])
    majority, tie = ids
    with pytest.raises(IndexRequestError, match="needs_adjudication"), db.transaction() as s:
        lock_consensus(s, tie, admin)
    with pytest.raises(IndexRequestError, match="only an admin"), db.transaction() as s:
        lock_consensus(s, majority, annotators["bob"])
    with db.transaction() as s:
        ensure_unlocked(s, majority)  # not locked yet: no error
        assert lock_consensus(s, majority, admin, now=T0).label is Outcome.DROP
        lock_consensus(s, majority, admin, now=T0)  # idempotent
    with pytest.raises(ConsensusLockedError, match="locked"), db.transaction() as s:
        ensure_unlocked(s, majority)
    with db.transaction() as s:
        assert unlock_consensus(s, majority, admin) is True
        assert unlock_consensus(s, majority, admin) is False
        ensure_unlocked(s, majority)


def test_the_database_guards_adjudications(db: IndexDB, tmp_path: Path) -> None:
    ids, _, admin = _setup(db, tmp_path / "ds", [TIE])
    with db.transaction() as s:
        adjudicate(s, ids[0], admin, "stable", reason="ok", now=T0)
    with pytest.raises(IntegrityError, match=r"(?i)check"), db.transaction() as s:
        s.execute(text("UPDATE adjudications SET reason = '  '"))
    with pytest.raises(IntegrityError, match=r"(?i)check"), db.transaction() as s:
        s.execute(text("UPDATE adjudications SET label = 'fine'"))
    with pytest.raises(IntegrityError, match=r"(?i)foreign key"), db.transaction() as s:
        s.execute(text("DELETE FROM label_events"))
        s.execute(delete(Label))
        s.execute(delete(Episode))  # the adjudication and lock still point at it
    with db.session() as s:
        assert s.execute(select(Adjudication.label)).scalars().all() == ["stable"]


def test_migration_0003_adds_tables_and_keeps_labels(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'index.sqlite'}"
    engine = create_index_engine(url)
    assert upgrade(engine, "0002") == "0002"
    with engine.begin() as conn:  # the later columns the ORM reads and writes (0004, 0006)
        conn.execute(text("ALTER TABLE episodes ADD COLUMN interrupted BOOLEAN NOT NULL DEFAULT 0"))
        conn.execute(text("ALTER TABLE datasets ADD COLUMN compaction_id VARCHAR(64)"))
    engine.dispose()
    # Label through the 0002 schema: the repository only touches tables that exist there.
    db = IndexDB(create_index_engine(url))
    ids, _, _ = _setup(db, tmp_path / "ds", [TIE])
    db.close()
    engine = create_index_engine(url)
    assert upgrade(engine, "0003") == "0003"
    engine.dispose()
    with IndexDB(create_index_engine(url)) as db:
        with db.engine.connect() as conn:
            assert current_revision(conn) == "0003"
            tables = set(inspect(conn).get_table_names())
        assert {"adjudications", "consensus_locks", "curated_selections"} <= tables
        with db.session() as s:
            assert episode_consensus(s)[ids[0]].status is ConsensusStatus.NEEDS_ADJUDICATION
    engine = create_index_engine(url)
    with engine.begin() as conn:
        config = alembic_config(conn)
        command.downgrade(config, "0002")
        assert "adjudications" not in inspect(conn).get_table_names()
        assert conn.execute(text("SELECT count(*) FROM labels")).scalar() == 5
    engine.dispose()
