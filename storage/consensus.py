"""Episode outcome consensus among annotators (pure functions over plain data).

The paper assigns each episode's whole-episode outcome (stable / loose / drop) post-trial by
consensus among five people (Appendix "Metric Roles and Failure Taxonomy"). The rule here:

* fewer labels than ``required_labels`` (5 by default) -> ``pending``;
* otherwise the outcome with at least ``agreement_threshold`` votes (a strict majority, 3 of 5 by
  default) -> ``consensus`` with that outcome;
* no outcome reaches it (2-2-1, 2-1-1-..., or 2-2 with four raters) -> ``needs_adjudication``;
* an admin's adjudication, whenever one exists, decides -> ``adjudicated`` with the admin's outcome.

The deformation flag is decided by the same strict majority of the labels given (ties -> not
flagged); an adjudication also fixes the flag. The threshold is always at least a strict majority
of the labels actually given, so two outcomes can never both win.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from enum import StrEnum

from controller.config_loader import require
from storage.index.models import Outcome

OUTCOMES: tuple[Outcome, ...] = (Outcome.STABLE, Outcome.LOOSE, Outcome.DROP)


class ConsensusStatus(StrEnum):
    PENDING = "pending"
    CONSENSUS = "consensus"
    NEEDS_ADJUDICATION = "needs_adjudication"
    ADJUDICATED = "adjudicated"


RESOLVED = frozenset({ConsensusStatus.CONSENSUS, ConsensusStatus.ADJUDICATED})


@dataclass(frozen=True, slots=True)
class ConsensusRule:
    """``required_labels`` votes decide an episode; ``min_agreement`` None means a strict majority."""

    required_labels: int = 5
    min_agreement: int | None = None

    def validate(self) -> ConsensusRule:
        require(self.required_labels >= 1, "required_labels", "must be at least 1")
        if self.min_agreement is not None:
            require(self.min_agreement <= self.required_labels, "min_agreement",
                    "cannot exceed required_labels")
            # Below a strict majority two outcomes could both reach the threshold.
            require(2 * self.min_agreement > self.required_labels, "min_agreement",
                    "must be a strict majority of required_labels")
        return self

    def agreement_threshold(self, n_labels: int) -> int:
        """Votes one outcome needs among ``n_labels`` labels (never below a strict majority of them)."""
        strict_majority = n_labels // 2 + 1
        base = self.min_agreement if self.min_agreement is not None else self.required_labels // 2 + 1
        return max(base, strict_majority)

    def to_json(self) -> dict[str, int]:
        return {"required_labels": self.required_labels,
                "agreement_threshold": self.agreement_threshold(self.required_labels)}


DEFAULT_RULE = ConsensusRule()


@dataclass(frozen=True, slots=True)
class Vote:
    """One annotator's current label of an episode."""

    annotator: str
    label: Outcome
    deformation: bool = False

    @staticmethod
    def of(annotator: str, label: Outcome | str, deformation: bool = False) -> Vote:
        return Vote(annotator, Outcome(label), bool(deformation))


@dataclass(frozen=True, slots=True)
class Decision:
    """An admin's final outcome for an episode (the latest adjudication)."""

    admin: str
    label: Outcome
    deformation: bool
    reason: str
    decided_at: datetime


@dataclass(frozen=True, slots=True)
class Consensus:
    status: ConsensusStatus
    label: Outcome | None  # the final outcome when resolved (consensus/adjudicated), else None
    deformation: bool | None  # None while pending or awaiting adjudication
    counts: Mapping[Outcome, int]  # votes per outcome (all three present, zeros included)
    n_labels: int
    required_labels: int
    threshold: int  # votes one outcome needed
    deformation_votes: int
    majority_label: Outcome | None = field(default=None)  # what the votes decided, even if adjudicated

    @property
    def resolved(self) -> bool:
        return self.status in RESOLVED

    def to_json(self) -> dict[str, object]:
        return {
            "status": self.status.value,
            "label": self.label.value if self.label else None,
            "deformation": self.deformation,
            "counts": {o.value: self.counts[o] for o in OUTCOMES},
            "n_labels": self.n_labels,
            "required_labels": self.required_labels,
            "threshold": self.threshold,
            "deformation_votes": self.deformation_votes,
            "majority_label": self.majority_label.value if self.majority_label else None,
        }


def vote_counts(labels: Iterable[Outcome | str]) -> dict[Outcome, int]:
    counted = Counter(Outcome(label) for label in labels)
    return {outcome: counted.get(outcome, 0) for outcome in OUTCOMES}


def consensus_of(
    votes: Sequence[Vote],
    rule: ConsensusRule = DEFAULT_RULE,
    decision: Decision | None = None,
) -> Consensus:
    """The consensus of one episode's votes (one per annotator) under ``rule``."""
    rule.validate()
    annotators = [v.annotator for v in votes]
    duplicates = sorted(a for a, n in Counter(annotators).items() if n > 1)
    if duplicates:
        raise ValueError(f"an annotator can vote once per episode; repeated: {duplicates}")
    counts = vote_counts(v.label for v in votes)
    n = len(votes)
    threshold = rule.agreement_threshold(max(n, rule.required_labels))
    deformation_votes = sum(1 for v in votes if v.deformation)

    majority: Outcome | None = None
    if n >= rule.required_labels:
        winners = [o for o in OUTCOMES if counts[o] >= threshold]
        majority = winners[0] if winners else None  # at most one: threshold is a strict majority

    common = dict(counts=counts, n_labels=n, required_labels=rule.required_labels, threshold=threshold,
                  deformation_votes=deformation_votes, majority_label=majority)
    if decision is not None:
        return Consensus(ConsensusStatus.ADJUDICATED, decision.label, decision.deformation, **common)
    if n < rule.required_labels:
        return Consensus(ConsensusStatus.PENDING, None, None, **common)
    if majority is None:
        return Consensus(ConsensusStatus.NEEDS_ADJUDICATION, None, None, **common)
    deformation = 2 * deformation_votes > n  # strict majority; a tie leaves it unflagged
    return Consensus(ConsensusStatus.CONSENSUS, majority, deformation, **common)


@dataclass(frozen=True, slots=True)
class EpisodeLabels:
    """Everything consensus and agreement need to know about one episode, as plain data."""

    episode_id: int
    dataset_id: int  # agreement is reported per dataset
    dataset: str  # the dataset's name (not necessarily unique)
    episode_index: int
    votes: tuple[Vote, ...]
    decision: Decision | None = None
    locked: bool = False

    def consensus(self, rule: ConsensusRule = DEFAULT_RULE) -> Consensus:
        return consensus_of(self.votes, rule, self.decision)


def status_counts(consensuses: Iterable[Consensus]) -> dict[str, int]:
    """How many episodes are in each status (all four present)."""
    counted = Counter(c.status for c in consensuses)
    return {status.value: counted.get(status, 0) for status in ConsensusStatus}
