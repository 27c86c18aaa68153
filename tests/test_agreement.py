"""Agreement statistics: Fleiss' kappa against hand-computed values and statsmodels, reports, the index."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from storage.agreement import (
    CATEGORIES,
    agreement_by_dataset,
    agreement_report,
    fleiss_kappa,
    rating_table,
)
from storage.consensus import ConsensusRule, Decision, EpisodeLabels, Vote
from storage.index.models import Outcome
from storage.index.reindex import DatasetInfo, EpisodeRecord, ensure_dataset, index_episode
from storage.index.repo import ensure_annotator, set_label
from storage.index.schema import open_index
from storage.outcomes import adjudicate, load_episode_labels

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)

# Fleiss (1971) as tabulated on Wikipedia ("Fleiss' kappa", worked example): 10 subjects, 14 raters,
# 5 categories; P = 0.378, P_e = 0.213, kappa = 0.210.
FLEISS_1971 = [
    [0, 0, 0, 0, 14],
    [0, 2, 6, 4, 2],
    [0, 0, 3, 5, 6],
    [0, 3, 9, 2, 0],
    [2, 2, 8, 1, 1],
    [7, 7, 0, 0, 0],
    [3, 2, 6, 3, 0],
    [2, 5, 3, 2, 2],
    [6, 5, 2, 1, 0],
    [0, 2, 2, 3, 7],
]


def test_the_fleiss_1971_example() -> None:
    result = fleiss_kappa(FLEISS_1971)
    assert (result.subjects, result.raters, result.reason) == (10, 14, None)
    # By hand: sum_i (sum_j n_ij^2 - 14) = 688 over 10 * 14 * 13 -> P = 688/1820 = 0.378; the column
    # totals 20, 28, 39, 21, 32 of 140 give P_e = 4170/19600 = 0.2128 (the page's 0.213 squares
    # rounded shares).
    assert result.observed == pytest.approx(688 / 1820, abs=1e-12)
    assert result.expected == pytest.approx(4170 / 19600, abs=1e-12)
    assert result.kappa == pytest.approx((688 / 1820 - 4170 / 19600) / (1 - 4170 / 19600), abs=1e-12)
    assert round(result.kappa, 3) == 0.210
    # Category shares on the page: 0.143, 0.200, 0.279, 0.150, 0.229.
    assert [round(p, 3) for p in result.category_shares.values()] == [0.143, 0.200, 0.279, 0.150, 0.229]


def test_a_five_rater_example_by_hand() -> None:
    # Patterns (5,0,0), (3,2,0), (2,2,1), (0,1,4): P_i = 1.0, 0.4, 0.2, 0.6 -> P = 0.55;
    # shares stable 10/20, loose 5/20, drop 5/20 -> P_e = 0.375; kappa = 0.175 / 0.625 = 0.28.
    table = rating_table([
        ["stable"] * 5,
        ["stable", "stable", "stable", "loose", "loose"],
        ["stable", "stable", "loose", "loose", "drop"],
        ["loose", "drop", "drop", "drop", "drop"],
    ])
    assert table.tolist() == [[5, 0, 0], [3, 2, 0], [2, 2, 1], [0, 1, 4]]
    result = fleiss_kappa(table, CATEGORIES)
    assert result.observed == pytest.approx(0.55)
    assert result.expected == pytest.approx(0.375)
    assert result.kappa == pytest.approx(0.28)
    assert result.category_shares == {"stable": 0.5, "loose": 0.25, "drop": 0.25}
    # kappa_stable = 1 - sum n(5-n) / (N*5*4*p*q) = 1 - (0+6+6+0) / (4*20*0.25) = 0.4
    assert result.category_kappa["stable"] == pytest.approx(0.4)


def test_matches_statsmodels_on_random_tables() -> None:
    inter_rater = pytest.importorskip("statsmodels.stats.inter_rater")
    rng = np.random.default_rng(20260501)
    tables = [np.asarray(FLEISS_1971)]
    for _ in range(25):
        subjects = int(rng.integers(2, 60))
        shares = rng.dirichlet([1.0, 1.0, 1.0])
        tables.append(np.stack([rng.multinomial(5, shares) for _ in range(subjects)]))
    for table in tables:
        if np.count_nonzero(table.sum(axis=0)) < 2:
            continue
        ours = fleiss_kappa(table)
        assert ours.kappa == pytest.approx(inter_rater.fleiss_kappa(table, method="fleiss"), abs=1e-12)
        # The p_j q_j-weighted mean of the per-category kappas is kappa (Fleiss 1971).
        p = np.array(list(ours.category_shares.values()))
        weights = p * (1 - p)
        per_category = np.array([k if k is not None else 0.0 for k in ours.category_kappa.values()])
        assert (weights * per_category).sum() / weights.sum() == pytest.approx(ours.kappa, abs=1e-12)


def test_matches_statsmodels_from_raw_ratings() -> None:
    # From a subjects x raters label matrix, through statsmodels' own aggregation.
    inter_rater = pytest.importorskip("statsmodels.stats.inter_rater")
    rng = np.random.default_rng(7)
    raw = rng.choice(3, size=(40, 5), p=[0.6, 0.3, 0.1])
    counts, _ = inter_rater.aggregate_raters(raw, n_cat=3)
    ours = fleiss_kappa(rating_table([[CATEGORIES[c] for c in row] for row in raw]))
    assert ours.kappa == pytest.approx(inter_rater.fleiss_kappa(counts), abs=1e-12)


def test_undefined_kappa_is_none_with_a_reason() -> None:
    same = fleiss_kappa([[5, 0, 0]] * 4, CATEGORIES)
    assert same.kappa is None and "same class" in same.reason
    assert same.observed == 1.0 and same.expected == 1.0
    assert same.category_kappa == {"stable": None, "loose": None, "drop": None}
    single = fleiss_kappa([[5], [5]])
    assert single.kappa is None and single.observed == 1.0
    empty = fleiss_kappa(np.zeros((0, 3), dtype=int), CATEGORIES)
    assert (empty.kappa, empty.subjects, empty.observed) == (None, 0, None)
    assert "no episodes" in empty.reason
    one_rater = fleiss_kappa([[1, 0, 0], [0, 1, 0]])
    assert one_rater.kappa is None and "2 raters" in one_rater.reason
    for result in (same, single, empty, one_rater):
        assert all(v is None or math.isfinite(v) for v in (result.kappa, result.observed, result.expected))


def test_bad_tables_are_refused() -> None:
    with pytest.raises(ValueError, match="same number of ratings"):
        fleiss_kappa([[5, 0, 0], [3, 1, 0]])
    with pytest.raises(ValueError, match="2-D"):
        fleiss_kappa([5, 0, 0])
    with pytest.raises(ValueError, match="non-negative"):
        fleiss_kappa([[6, -1, 0]])
    with pytest.raises(ValueError, match="unknown category"):
        rating_table([["stable", "great"]])


def _episode(episode_id: int, labels: str, dataset_id: int = 1, decision: Decision | None = None
             ) -> EpisodeLabels:
    """labels: one letter per annotator a..e (s=stable, l=loose, d=drop, '.'=no label)."""
    names = "abcde"
    codes = {"s": Outcome.STABLE, "l": Outcome.LOOSE, "d": Outcome.DROP}
    votes = tuple(Vote(names[i], codes[c]) for i, c in enumerate(labels) if c != ".")
    return EpisodeLabels(episode_id, dataset_id, f"ds{dataset_id}", episode_id, votes, decision)


def test_report_over_episodes_by_hand() -> None:
    tie_decision = Decision("root", Outcome.LOOSE, False, "migrates", T0)
    episodes = [
        _episode(1, "sssss"),  # consensus stable
        _episode(2, "sssll"),  # consensus stable
        _episode(3, "ssll" "d", decision=tie_decision),  # adjudicated loose
        _episode(4, "lddd" "d"),  # consensus drop
        _episode(5, "ss..."),  # pending: not in kappa, nor in annotator agreement
    ]
    report = agreement_report(episodes)
    assert (report.episodes, report.rated_episodes, report.required_labels) == (5, 4, 5)
    assert report.kappa.kappa == pytest.approx(0.28)  # the same four patterns as the hand example
    assert report.raw_agreement == pytest.approx(0.55)
    assert report.class_shares == {"stable": 0.5, "loose": 0.25, "drop": 0.25}
    assert report.label_counts == {"stable": 12, "loose": 5, "drop": 5}
    assert report.statuses == {"pending": 1, "consensus": 3, "needs_adjudication": 0, "adjudicated": 1}
    # Resolved episodes 1-4, references stable, stable, loose, drop:
    # a: s s s l -> 2/4; b: s s s d -> 3/4; c: s s l d -> 4/4; d: s l l d -> 3/4; e: s l d d -> 2/4.
    assert [(a.annotator, a.agreed, a.compared) for a in report.annotators] == [
        ("a", 2, 4), ("b", 3, 4), ("c", 4, 4), ("d", 3, 4), ("e", 2, 4)]
    assert report.annotators[0].fraction == 0.5
    as_json = report.to_json()
    assert as_json["kappa"] == report.kappa.kappa and as_json["annotators"][2]["fraction"] == 1.0


def test_an_annotator_with_only_unresolved_labels_has_no_fraction() -> None:
    report = agreement_report([_episode(1, "ssll" "d"), _episode(3, "..s..")])
    assert [(a.annotator, a.compared, a.fraction) for a in report.annotators] == [
        ("a", 0, None), ("b", 0, None), ("c", 0, None), ("d", 0, None), ("e", 0, None)]


def test_per_dataset_and_overall() -> None:
    first = [_episode(1, "sssss"), _episode(2, "sssll")]
    second = [_episode(3, "ssll" "d", dataset_id=2), _episode(4, "lddd" "d", dataset_id=2)]
    summary = agreement_by_dataset(first + second)
    assert [d.scope for d in summary.datasets] == ["ds1", "ds2"]
    assert summary.overall.kappa.kappa == pytest.approx(0.28)
    # ds1 is stable-only in its ratings but for two loose votes: P = (1 + 0.4)/2, p = (0.8, 0.2, 0)
    # -> P_e = 0.68, kappa = (0.7 - 0.68) / 0.32 = 0.0625.
    assert summary.datasets[0].kappa.kappa == pytest.approx(0.0625)
    assert summary.datasets[1].kappa.kappa == pytest.approx(
        fleiss_kappa([[2, 2, 1], [0, 1, 4]]).kappa)
    assert summary.to_json()["datasets"][1]["dataset_id"] == 2
    # Kappa over a different required count uses only the episodes with exactly that many labels.
    three = agreement_report([_episode(1, "sss.."), _episode(2, "sld.."), _episode(3, "sssss")],
                             ConsensusRule(required_labels=3))
    assert three.rated_episodes == 2 and three.kappa.raters == 3


def test_report_from_a_real_index(tmp_path: Path) -> None:
    with open_index(f"sqlite:///{tmp_path / 'index.sqlite'}") as db:
        patterns = {"cups": ["sssss", "sssll", "ssld" "l"], "bowls": ["lddd" "d", "sss.."]}
        codes = {"s": "stable", "l": "loose", "d": "drop"}
        with db.transaction() as s:
            names = [ensure_annotator(s, n, now=T0).id for n in "abcde"]
            admin = ensure_annotator(s, "root", "admin", now=T0).id
            for name, rows in patterns.items():
                dataset = ensure_dataset(s, tmp_path / name, DatasetInfo(name, 30.0, {}, "v3.0"), now=T0)
                for i, row in enumerate(rows):
                    episode = index_episode(s, dataset, EpisodeRecord(
                        index=i, length=2, fps=30.0, task="grasp", metadata={"mode": "manual"},
                        fn_min=np.array([0.0, 2.0])), now=T0)
                    for annotator, c in zip(names, row, strict=True):
                        if c != ".":
                            set_label(s, episode.id, annotator, codes[c], now=T0)
                    if row == "ssldl":
                        adjudicate(s, episode.id, admin, "loose", reason="slides", now=T0)
        with db.session() as s:
            loaded = load_episode_labels(s)
        summary = agreement_by_dataset(loaded)
    assert [d.scope for d in summary.datasets] == ["cups", "bowls"]
    cups = summary.datasets[0]
    assert cups.kappa.kappa == pytest.approx(fleiss_kappa([[5, 0, 0], [3, 2, 0], [2, 2, 1]]).kappa)
    assert cups.statuses["adjudicated"] == 1 and summary.overall.statuses["pending"] == 1
    assert summary.overall.rated_episodes == 4
    # Resolved: sssss, sssll, ssldl -> loose (adjudicated), lddd d -> drop; references s, s, l, d.
    agreement = {a.annotator: (a.agreed, a.compared) for a in summary.overall.annotators}
    assert agreement == {"a": (2, 4), "b": (3, 4), "c": (4, 4), "d": (2, 4), "e": (3, 4)}
