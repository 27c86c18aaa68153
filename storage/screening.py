"""Screened episode selections: the paper's visual and contact screening of manual pools.

* Visual screening (Appendix "Matched-Comparison Controls"): from a recorded pool (100 manual trials
  in the paper) keep the episodes whose resolved outcome (consensus or adjudicated) is ``stable``
  with no deformation flag, then select N (30) of them. ``seeded`` orders the kept episodes by
  SHA-256 of ``"<seed>:<dataset>:<episode_index>"`` and takes the first N: reproducible on every
  Python/NumPy version and independent of the pool's order, and an episode's rank does not move
  when other episodes join the pool. ``first`` takes the first N in pool order (dataset, index).
* Contact screening (Appendix "Contact-Screened Controlled Ablation"): rank the pool by the
  teacher-referenced CQ-near occupancy ("CQ frames near teacher", sum N_t / sum C_t over the
  episode, from the index's tactile summary) and keep the top N (30 of 100). Ties go to more
  near frames, then pool order; an episode without CQ frames has no occupancy and ranks last.

The selection functions are pure; ``load_pool`` reads a pool from the index. Every ``Selection``
carries the rule (criteria, N, method, seed, consensus rule) and the source episodes, to be stored
with ``storage.index.adjudication.record_selection`` and in an exported dataset's metadata.
"""

from __future__ import annotations

import hashlib
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from controller.config_loader import require
from storage.consensus import DEFAULT_RULE, Consensus, ConsensusRule
from storage.index.adjudication import SelectionKind
from storage.index.models import CollectionMode, Dataset, Episode, EpisodeStatus, Outcome
from storage.index.repo import coerce_enum
from storage.index.summary import CQ_THRESHOLD, TEACHER_BAND_CENTER, TEACHER_BAND_HALF_WIDTH
from storage.outcomes import load_episode_labels


class ScreeningError(ValueError):
    """The pool cannot give the selection asked for (too few eligible or unresolved episodes)."""


class SelectMethod(StrEnum):
    SEEDED = "seeded"
    FIRST = "first"


@dataclass(frozen=True, slots=True)
class PoolEpisode:
    """One candidate: identity, its consensus (visual screening) and its tactile counts (contact)."""

    episode_id: int
    dataset_id: int
    dataset: str
    episode_index: int
    consensus: Consensus | None = None
    cq_frames: int = 0
    cq_near_frames: int = 0

    @property
    def cq_near_occupancy(self) -> float | None:
        """Teacher-referenced CQ-near occupancy sum N_t / sum C_t; None without CQ frames."""
        return self.cq_near_frames / self.cq_frames if self.cq_frames else None

    def ref(self) -> dict[str, Any]:
        return {"episode_id": self.episode_id, "dataset": self.dataset, "episode_index": self.episode_index}


@dataclass(frozen=True, slots=True)
class VisualScreening:
    n: int = 30
    method: SelectMethod = SelectMethod.SEEDED
    seed: int = 0
    # Refuse while pool episodes are pending/tied: screening a half-labeled pool would bias it.
    require_resolved: bool = True

    def validate(self) -> VisualScreening:
        require(self.n >= 1, "n", "must be at least 1")
        require(self.method in tuple(SelectMethod), "method",
                f"must be one of {[m.value for m in SelectMethod]}")
        return self


@dataclass(frozen=True, slots=True)
class ContactScreening:
    n: int = 30

    def validate(self) -> ContactScreening:
        require(self.n >= 1, "n", "must be at least 1")
        return self


@dataclass(frozen=True, slots=True)
class Selection:
    kind: SelectionKind
    rule: dict[str, Any]  # JSON: everything needed to reproduce the choice
    source: tuple[PoolEpisode, ...]  # the pool, in pool order
    eligible: tuple[PoolEpisode, ...]  # passed the criteria, in pool order
    selected: tuple[PoolEpisode, ...]  # kept, in pool order
    ranking: tuple[PoolEpisode, ...] = ()  # contact screening: the pool, best first

    @property
    def source_episode_ids(self) -> list[int]:
        return [e.episode_id for e in self.source]

    @property
    def selected_episode_ids(self) -> list[int]:
        return [e.episode_id for e in self.selected]

    @property
    def selected_episode_indices(self) -> list[int]:
        return [e.episode_index for e in self.selected]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "kind": self.kind.value,
            "rule": self.rule,
            "source_episodes": [e.ref() for e in self.source],
            "eligible_episode_ids": [e.episode_id for e in self.eligible],
            "selected_episodes": [e.ref() for e in self.selected],
        }
        if self.kind is SelectionKind.CONTACT:
            out["ranking"] = [{**e.ref(), "cq_near_occupancy": e.cq_near_occupancy,
                               "cq_near_frames": e.cq_near_frames, "cq_frames": e.cq_frames}
                              for e in self.ranking]
        return out


def _pool_order(pool: Sequence[PoolEpisode]) -> list[PoolEpisode]:
    ids = [e.episode_id for e in pool]
    if len(set(ids)) != len(ids):
        raise ScreeningError("the pool lists an episode more than once")
    return sorted(pool, key=lambda e: (e.dataset_id, e.episode_index))


def seeded_key(seed: int, episode: PoolEpisode) -> str:
    return hashlib.sha256(f"{seed}:{episode.dataset}:{episode.episode_index}".encode()).hexdigest()


def _describe(episodes: Sequence[PoolEpisode], limit: int = 10) -> str:
    shown = ", ".join(f"{e.dataset}#{e.episode_index} ({e.consensus.status.value if e.consensus else '?'})"
                      for e in episodes[:limit])
    return shown + (f" and {len(episodes) - limit} more" if len(episodes) > limit else "")


def visual_screening(
    pool: Sequence[PoolEpisode],
    config: VisualScreening = VisualScreening(),
    consensus_rule: ConsensusRule = DEFAULT_RULE,
) -> Selection:
    """Keep resolved-stable, not deformed episodes and select ``config.n`` of them reproducibly."""
    config.validate()
    method = SelectMethod(config.method)
    ordered = _pool_order(pool)
    missing = [e for e in ordered if e.consensus is None]
    if missing:
        raise ScreeningError(
            f"visual screening needs each episode's consensus; missing for {_describe(missing)}")
    unresolved = [e for e in ordered if e.consensus is not None and not e.consensus.resolved]
    if config.require_resolved and unresolved:
        raise ScreeningError(
            f"{len(unresolved)} pool episodes have no final outcome yet: {_describe(unresolved)}; "
            "finish labeling/adjudication first, or allow unresolved episodes in the pool "
            "(admin page: untick 'only when every pool episode is resolved'; API: require_resolved=false)")
    eligible = [e for e in ordered if e.consensus is not None and e.consensus.resolved
                and e.consensus.label is Outcome.STABLE and e.consensus.deformation is False]
    if len(eligible) < config.n:
        raise ScreeningError(f"only {len(eligible)} of {len(ordered)} pool episodes are stable without "
                             f"deformation; cannot select {config.n}")
    if method is SelectMethod.SEEDED:
        chosen = sorted(eligible, key=lambda e: (seeded_key(config.seed, e), e.dataset_id, e.episode_index))
    else:
        chosen = eligible
    keep = {e.episode_id for e in chosen[:config.n]}
    rule = {
        "kind": SelectionKind.VISUAL.value,
        "criteria": "resolved outcome (consensus or adjudicated) is stable and deformation is not flagged",
        "n": config.n,
        "method": method.value,
        "seed": config.seed if method is SelectMethod.SEEDED else None,
        "order": ("sha256('<seed>:<dataset>:<episode_index>') ascending" if method is SelectMethod.SEEDED
                  else "dataset, episode_index ascending"),
        "require_resolved": config.require_resolved,
        "consensus_rule": consensus_rule.to_json(),
        "pool_size": len(ordered),
        "eligible": len(eligible),
        "unresolved_in_pool": len(unresolved),
    }
    return Selection(SelectionKind.VISUAL, rule, tuple(ordered), tuple(eligible),
                     tuple(e for e in ordered if e.episode_id in keep))


def contact_rank_key(episode: PoolEpisode) -> tuple[int, float, int, int, int]:
    """Sort key, best first: has CQ frames, higher occupancy, more near frames, then pool order."""
    occupancy = episode.cq_near_occupancy
    return (0 if occupancy is not None else 1, -(occupancy or 0.0), -episode.cq_near_frames,
            episode.dataset_id, episode.episode_index)


def contact_screening(
    pool: Sequence[PoolEpisode], config: ContactScreening = ContactScreening()
) -> Selection:
    """Rank the pool by teacher-referenced CQ-near occupancy and keep the top ``config.n``."""
    config.validate()
    ordered = _pool_order(pool)
    if len(ordered) < config.n:
        raise ScreeningError(f"the pool has {len(ordered)} episodes; cannot keep the top {config.n}")
    ranking = sorted(ordered, key=contact_rank_key)
    keep = {e.episode_id for e in ranking[:config.n]}
    rule = {
        "kind": SelectionKind.CONTACT.value,
        "criteria": "top n by teacher-referenced CQ-near occupancy (CQ frames near teacher, "
                    "sum N_t / sum C_t over the episode)",
        "n": config.n,
        "tie_break": "more CQ-near frames, then dataset, episode_index ascending; no CQ frames ranks last",
        "cq_threshold": CQ_THRESHOLD,
        "teacher_band": {"center": TEACHER_BAND_CENTER, "half_width": TEACHER_BAND_HALF_WIDTH},
        "pool_size": len(ordered),
        "cutoff_occupancy": ranking[config.n - 1].cq_near_occupancy,
    }
    return Selection(SelectionKind.CONTACT, rule, tuple(ordered), tuple(ordered),
                     tuple(e for e in ordered if e.episode_id in keep), tuple(ranking))


def load_pool(
    session: Session,
    *,
    dataset_id: int,
    episode_indices: Collection[int] | None = None,
    mode: CollectionMode | str | None = None,
    rule: ConsensusRule = DEFAULT_RULE,
    include_interrupted: bool = False,
) -> list[PoolEpisode]:
    """Active episodes of one dataset (optionally only these indices / this collection mode); episodes
    recovered from a crash (``interrupted``) only when ``include_interrupted``."""
    stmt = (select(Episode.id, Episode.episode_index, Episode.cq_frames, Episode.cq_near_frames, Dataset.name)
            .join(Dataset, Dataset.id == Episode.dataset_id)
            .where(Episode.dataset_id == dataset_id, Episode.status == EpisodeStatus.ACTIVE.value)
            .order_by(Episode.episode_index))
    if episode_indices is not None:
        stmt = stmt.where(Episode.episode_index.in_(list(episode_indices)))
    if mode is not None:
        stmt = stmt.where(Episode.mode == coerce_enum(CollectionMode, mode, "collection mode").value)
    if not include_interrupted:
        stmt = stmt.where(Episode.interrupted.is_(False))
    rows = session.execute(stmt).all()
    if episode_indices is not None:
        absent = sorted(set(episode_indices) - {r.episode_index for r in rows})
        if absent:
            raise ScreeningError(f"episodes {absent} are not active episodes of dataset {dataset_id}"
                                 + (f" in mode {mode}" if mode is not None else "")
                                 + ("" if include_interrupted else " (interrupted episodes need "
                                    "include_interrupted)"))
    labels = {e.episode_id: e for e in load_episode_labels(session, episode_ids=[r.id for r in rows])}
    return [PoolEpisode(r.id, dataset_id, r.name, r.episode_index, labels[r.id].consensus(rule),
                        r.cq_frames, r.cq_near_frames) for r in rows]

