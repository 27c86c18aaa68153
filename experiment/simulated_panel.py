"""A simulated five-annotator panel for fully automatic runs of the experiment.

Humans label through the labeling pages; for an unattended run each of five simulated annotators
votes from the simulator's *suggested* outcome through a stated error model. Everything it writes is
marked as simulated: the annotators are named ``simulated-annotator-K`` and every label's note says
which error model produced it; the report says so too.

Error model (a stated assumption, not a measurement — no inter-rater data is published for the
paper's panel): each annotator independently keeps the suggested outcome with probability
1 − ``p_confuse`` and otherwise names an *adjacent* class (stable ↔ loose ↔ drop; video raters
confuse neighbouring grades, not stable with drop); it reports the suggested deformation flag,
flipped with probability ``p_deformation_flip``. With the defaults (0.1 each) a five-vote majority
is wrong with probability ≈ 0.0086 (three or more confusions), so the consensus mostly follows the
simulator, while the per-rater noise still exercises ties, adjudication and Fleiss' κ.

Ties (e.g. 2 stable / 2 drop / 1 loose for a loose episode; 3 in 480 episodes of one default run)
have no majority, and a human panel's admin would adjudicate them on /admin. For an unattended run
``adjudicate_ties`` stands in for that admin: ``simulated-adjudicator`` (an admin) rules each tie for
the simulator's suggested outcome and deformation, with a reason that says so. It touches only
episodes whose complete votes are tied.

Votes are a pure function of (panel seed, episode id, annotator number): re-running a step writes
the same labels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from storage.index.models import AnnotatorRole, Episode, Outcome
from storage.index.repo import ensure_annotator, set_label

_ADJACENT: dict[Outcome, tuple[Outcome, ...]] = {
    Outcome.STABLE: (Outcome.LOOSE,),
    Outcome.LOOSE: (Outcome.STABLE, Outcome.DROP),
    Outcome.DROP: (Outcome.LOOSE,),
}
NAME_PREFIX = "simulated-annotator-"
ADJUDICATOR = "simulated-adjudicator"


@dataclass(frozen=True, slots=True)
class PanelErrorModel:
    annotators: int = 5
    p_confuse: float = 0.1
    p_deformation_flip: float = 0.1

    def __post_init__(self) -> None:
        if self.annotators < 1:
            raise ValueError(f"annotators must be >= 1, got {self.annotators}")
        for name in ("p_confuse", "p_deformation_flip"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p}")

    def note(self) -> str:
        return (f"simulated annotator: votes from the simulator's suggested outcome, "
                f"p_confuse={self.p_confuse}, p_deformation_flip={self.p_deformation_flip}")


@dataclass(frozen=True, slots=True)
class SimulatedVote:
    annotator: str
    label: Outcome
    deformation: bool


def simulated_votes(suggested: Outcome | str, suggested_deformation: bool, *, seed: int, episode_id: int,
                    model: PanelErrorModel = PanelErrorModel()) -> list[SimulatedVote]:
    truth = Outcome(suggested)
    votes = []
    for k in range(1, model.annotators + 1):
        rng = np.random.default_rng([seed, episode_id, k])
        label = truth
        if rng.random() < model.p_confuse:
            options = _ADJACENT[truth]
            label = options[int(rng.integers(len(options)))]
        deformation = bool(suggested_deformation) ^ bool(rng.random() < model.p_deformation_flip)
        votes.append(SimulatedVote(f"{NAME_PREFIX}{k}", label, deformation))
    return votes


def label_episodes(session: Session, episode_ids: Sequence[int], *, seed: int,
                   model: PanelErrorModel = PanelErrorModel()) -> int:
    """Write the simulated panel's labels for episodes that have a suggested outcome; returns votes."""
    rows = session.execute(
        select(Episode.id, Episode.suggested_outcome, Episode.suggested_deformation)
        .where(Episode.id.in_(list(episode_ids)))
    ).all()
    missing = sorted(set(episode_ids) - {r.id for r in rows})
    if missing:
        raise ValueError(f"no episodes with ids {missing[:10]}")
    unsuggested = [r.id for r in rows if r.suggested_outcome is None]
    if unsuggested:
        raise ValueError(f"episodes {unsuggested[:10]} have no suggested outcome to simulate votes from")
    annotators = {k: ensure_annotator(session, f"{NAME_PREFIX}{k}", AnnotatorRole.ANNOTATOR).id
                  for k in range(1, model.annotators + 1)}
    written = 0
    for row in rows:
        for k, vote in enumerate(simulated_votes(row.suggested_outcome, bool(row.suggested_deformation),
                                                 seed=seed, episode_id=row.id, model=model), start=1):
            set_label(session, row.id, annotators[k], vote.label, deformation=vote.deformation,
                      note=model.note())
            written += 1
    return written


def adjudicate_ties(session: Session, episode_ids: Sequence[int]) -> list[int]:
    """Rule every tied episode for its suggested outcome as ``simulated-adjudicator``; returns their ids."""
    from storage.consensus import ConsensusStatus
    from storage.outcomes import adjudicate, episode_consensus

    consensus = episode_consensus(session, episode_ids=list(episode_ids))
    tied = sorted(i for i, c in consensus.items() if c.status is ConsensusStatus.NEEDS_ADJUDICATION)
    if not tied:
        return []
    admin = ensure_annotator(session, ADJUDICATOR, AnnotatorRole.ADMIN).id
    rows = session.execute(select(Episode.id, Episode.suggested_outcome, Episode.suggested_deformation)
                           .where(Episode.id.in_(tied))).all()
    for row in rows:
        if row.suggested_outcome is None:
            raise ValueError(f"episode {row.id} has no suggested outcome to adjudicate a tie with")
        adjudicate(session, row.id, admin, row.suggested_outcome, deformation=bool(row.suggested_deformation),
                   reason="simulated adjudication: the tie is ruled for the simulator's suggested outcome")
    return tied
