"""Inter-annotator agreement: Fleiss' kappa, raw agreement, class shares, agreement with consensus.

Pure functions over plain data (``storage.consensus.EpisodeLabels``). Fleiss (1971), with N episodes,
n raters each and n_ij the raters who put episode i in category j:

    P_i = (sum_j n_ij^2 - n) / (n (n - 1))        per-episode agreement (raw agreement of episode i)
    P   = mean_i P_i                               observed ("raw") agreement
    p_j = sum_i n_ij / (N n)                       class shares
    P_e = sum_j p_j^2                              chance agreement
    kappa = (P - P_e) / (1 - P_e)
    kappa_j = 1 - sum_i n_ij (n - n_ij) / (N n (n - 1) p_j (1 - p_j))   per-category kappa

Kappa needs the same number of raters per episode, so it is computed over the episodes that have
exactly the rule's required number of labels. It is undefined (reported as None with a reason, never
NaN) without episodes, with fewer than two raters, or when every label is the same class (P_e = 1:
there is no disagreement left for chance to explain). Raw agreement and class shares are reported
beside kappa because one dominant class can make kappa low while raw agreement is high.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from storage.consensus import DEFAULT_RULE, OUTCOMES, ConsensusRule, EpisodeLabels, status_counts
from storage.index.models import Outcome

CATEGORIES: tuple[str, ...] = tuple(o.value for o in OUTCOMES)


@dataclass(frozen=True, slots=True)
class FleissKappa:
    kappa: float | None
    reason: str | None  # why kappa is None; None when it is defined
    observed: float | None  # P (mean pairwise agreement)
    expected: float | None  # P_e (chance agreement)
    subjects: int  # N
    raters: int  # n (0 when there are no subjects)
    category_shares: dict[str, float]  # p_j
    category_kappa: dict[str, float | None]  # kappa_j; None where p_j is 0 or 1

    def to_json(self) -> dict[str, object]:
        return {
            "kappa": self.kappa, "reason": self.reason, "observed": self.observed,
            "expected": self.expected, "subjects": self.subjects, "raters": self.raters,
            "category_shares": dict(self.category_shares), "category_kappa": dict(self.category_kappa),
        }


def rating_table(
    ratings: Iterable[Sequence[str]], categories: Sequence[str] = CATEGORIES
) -> np.ndarray:
    """N x k count table from each subject's list of category labels (one per rater)."""
    position = {c: j for j, c in enumerate(categories)}
    rows = []
    for subject in ratings:
        row = [0] * len(categories)
        for value in subject:
            key = value.value if isinstance(value, Outcome) else value
            if key not in position:
                raise ValueError(f"unknown category {value!r}; expected one of {list(categories)}")
            row[position[key]] += 1
        rows.append(row)
    return np.asarray(rows, dtype=np.int64).reshape(len(rows), len(categories))


def fleiss_kappa(table: np.ndarray | Sequence[Sequence[int]], categories: Sequence[str] | None = None
                 ) -> FleissKappa:
    """Fleiss' kappa of an N x k table of counts whose rows all sum to the same rater count n."""
    counts = np.asarray(table, dtype=np.int64)
    if counts.ndim != 2:
        raise ValueError(f"the rating table must be 2-D (subjects x categories), got shape {counts.shape}")
    if (counts < 0).any():
        raise ValueError("rating counts must be non-negative")
    n_subjects, n_categories = counts.shape
    names = list(categories) if categories is not None else [str(j) for j in range(n_categories)]
    if len(names) != n_categories:
        raise ValueError(f"{len(names)} category names for {n_categories} table columns")

    def undefined(reason: str, raters: int = 0, observed: float | None = None,
                  shares: dict[str, float] | None = None) -> FleissKappa:
        return FleissKappa(None, reason, observed, None if shares is None else 1.0, n_subjects, raters,
                           shares or {}, dict.fromkeys(names))

    if n_subjects == 0:
        return undefined("no episodes with the full number of labels")
    row_sums = counts.sum(axis=1)
    raters = int(row_sums[0])
    if (row_sums != raters).any():
        got = sorted(set(row_sums.tolist()))
        raise ValueError(f"every subject needs the same number of ratings; got {got}")
    if raters < 2:
        return undefined(f"kappa needs at least 2 raters per episode, got {raters}", raters)

    total = n_subjects * raters
    p_j = counts.sum(axis=0) / total
    per_subject = ((counts * counts).sum(axis=1) - raters) / (raters * (raters - 1))
    observed = float(per_subject.mean())
    shares = {name: float(p) for name, p in zip(names, p_j, strict=True)}
    if np.count_nonzero(counts.sum(axis=0)) <= 1:
        # Exactly one category used: P = P_e = 1 and kappa is 0/0.
        return undefined("every label is the same class, so chance agreement is 1 and kappa is undefined",
                         raters, observed, shares)
    expected = float((p_j * p_j).sum())
    kappa = (observed - expected) / (1.0 - expected)

    disagreement = (counts * (raters - counts)).sum(axis=0)
    category_kappa: dict[str, float | None] = {}
    for name, p, d in zip(names, p_j, disagreement, strict=True):
        spread = p * (1.0 - p)
        category_kappa[name] = (
            None if spread == 0 else float(1.0 - d / (n_subjects * raters * (raters - 1) * spread))
        )
    return FleissKappa(float(kappa), None, observed, expected, n_subjects, raters, shares, category_kappa)


@dataclass(frozen=True, slots=True)
class AnnotatorAgreement:
    """How often one annotator's label equals the resolved (consensus or adjudicated) outcome."""

    annotator: str
    compared: int  # their labels on resolved episodes
    agreed: int
    fraction: float | None  # agreed / compared; None when compared == 0

    def to_json(self) -> dict[str, object]:
        return {"annotator": self.annotator, "compared": self.compared, "agreed": self.agreed,
                "fraction": self.fraction}


@dataclass(frozen=True, slots=True)
class AgreementReport:
    scope: str  # "overall" or the dataset's name
    dataset_id: int | None  # None for the overall report
    episodes: int  # episodes in scope
    rated_episodes: int  # episodes with exactly the required number of labels (kappa's subjects)
    required_labels: int
    kappa: FleissKappa
    raw_agreement: float | None  # P over the rated episodes
    class_shares: dict[str, float]  # p_j over the rated episodes (the shares kappa's chance term uses)
    label_counts: dict[str, int]  # every current label in scope, complete episodes or not
    statuses: dict[str, int]  # episodes per consensus status
    annotators: tuple[AnnotatorAgreement, ...]  # sorted by name

    def to_json(self) -> dict[str, object]:
        return {
            "scope": self.scope, "dataset_id": self.dataset_id, "episodes": self.episodes,
            "rated_episodes": self.rated_episodes, "required_labels": self.required_labels,
            "kappa": self.kappa.kappa, "kappa_reason": self.kappa.reason, "fleiss": self.kappa.to_json(),
            "raw_agreement": self.raw_agreement, "class_shares": dict(self.class_shares),
            "label_counts": dict(self.label_counts), "statuses": dict(self.statuses),
            "annotators": [a.to_json() for a in self.annotators],
        }


def annotator_agreement(episodes: Sequence[EpisodeLabels], rule: ConsensusRule = DEFAULT_RULE
                        ) -> tuple[AnnotatorAgreement, ...]:
    compared: Counter[str] = Counter()
    agreed: Counter[str] = Counter()
    for episode in episodes:
        consensus = episode.consensus(rule)
        if not consensus.resolved:
            continue
        for vote in episode.votes:
            compared[vote.annotator] += 1
            agreed[vote.annotator] += vote.label == consensus.label
    annotators = sorted({v.annotator for e in episodes for v in e.votes})
    return tuple(
        AnnotatorAgreement(a, compared[a], agreed[a], agreed[a] / compared[a] if compared[a] else None)
        for a in annotators
    )


def agreement_report(
    episodes: Sequence[EpisodeLabels],
    rule: ConsensusRule = DEFAULT_RULE,
    *,
    scope: str = "overall",
    dataset_id: int | None = None,
) -> AgreementReport:
    rule.validate()
    rated = [e for e in episodes if len(e.votes) == rule.required_labels]
    table = rating_table([v.label.value for v in e.votes] for e in rated)
    kappa = fleiss_kappa(table, CATEGORIES)
    labels = Counter(v.label.value for e in episodes for v in e.votes)
    return AgreementReport(
        scope=scope,
        dataset_id=dataset_id,
        episodes=len(episodes),
        rated_episodes=len(rated),
        required_labels=rule.required_labels,
        kappa=kappa,
        raw_agreement=kappa.observed,
        class_shares=dict(kappa.category_shares),
        label_counts={c: labels.get(c, 0) for c in CATEGORIES},
        statuses=status_counts(e.consensus(rule) for e in episodes),
        annotators=annotator_agreement(episodes, rule),
    )


@dataclass(frozen=True, slots=True)
class AgreementSummary:
    overall: AgreementReport
    datasets: tuple[AgreementReport, ...]  # one per dataset, by dataset id

    def to_json(self) -> dict[str, object]:
        return {"overall": self.overall.to_json(), "datasets": [d.to_json() for d in self.datasets]}


def agreement_by_dataset(
    episodes: Sequence[EpisodeLabels], rule: ConsensusRule = DEFAULT_RULE
) -> AgreementSummary:
    """The overall report plus one per dataset (grouped by dataset id; names need not be unique)."""
    groups: dict[int, list[EpisodeLabels]] = defaultdict(list)
    for episode in episodes:
        groups[episode.dataset_id].append(episode)
    datasets = tuple(
        agreement_report(group, rule, scope=group[0].dataset, dataset_id=dataset_id)
        for dataset_id, group in sorted(groups.items())
    )
    return AgreementSummary(agreement_report(episodes, rule), datasets)
