"""Tactile-regime metrics over recorded rollouts, as the paper defines them (appendices
"Contact-Qualified Threshold" and "Metric Roles and Failure Taxonomy").

Per frame, over the weaker-side proxy F_n,min (dimensionless):
  C_t — contact-qualified: F_n,min > ``cq_threshold`` (1.5, the reflex's grasp-onset threshold);
  N_t — C_t and teacher-near: |F_n,min − band.center| <= band.half_width.

Per episode: CQ episode (any C_t), the longest N_t run and the ">= 10-frame teacher-near run" flag,
the CQ-onset 3 s window counts (from frame *timestamps*: frames with t in [τ_e, τ_e + 3 s), τ_e the
timestamp of the first C_t) and the time to release.

Per condition the occupancy figures are *pooled*: "CQ frames near teacher" = ΣN / ΣC over all the
condition's episodes (not a mean of per-episode ratios), and the onset occupancy pools the window
counts the same way.

The teacher band is *measured*: mean ± sd of F_n,min over the stable-hold frames (reflex state
``holding``) of the reflex demonstrations labelled stable; the p10–p90 range of the same frames is the
paper's sensitivity variant. The paper's 2.41 ± 0.7 is the default only when no such data exists.
The band is a metric parameter, separate from the reflex's own hold thresholds.

Release onset (our definition; the paper says only "task start to release onset"): the first frame
after τ_e at which the follower's gripper opening exceeds its minimum since τ_e by more than
``release_open_mm`` = 2.0 mm — the reflex's own release tolerance (``release_tolerance_mm``), larger
than any single hold adjustment it makes (hold 0.2, relief 0.3, protect 1.0 mm), so a hold
correction is never taken for a release. Time to release = release-onset timestamp − first frame
timestamp; release-time reduction = 1 − mean(time to release) / the matched baseline's mean.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

CQ_THRESHOLD = 1.5
PAPER_BAND_CENTER = 2.41
PAPER_BAND_HALF_WIDTH = 0.7
TEACHER_RUN_FRAMES = 10
ONSET_WINDOW_S = 3.0
RELEASE_OPEN_MM = 2.0
STABLE_HOLD_STATES = ("holding",)


@dataclass(frozen=True, slots=True)
class TeacherBand:
    center: float
    half_width: float
    source: str
    frames: int = 0  # stable-hold frames it was measured on (0: the paper's default)

    @property
    def low(self) -> float:
        return self.center - self.half_width

    @property
    def high(self) -> float:
        return self.center + self.half_width

    def text(self) -> str:
        return f"{self.center:.2f} ± {self.half_width:.2f} ({self.source})"


PAPER_BAND = TeacherBand(PAPER_BAND_CENTER, PAPER_BAND_HALF_WIDTH,
                         "paper default: no reflex stable-hold data")


def _hold_values(fn_min_hold: Sequence[float] | np.ndarray) -> np.ndarray:
    values = np.asarray(fn_min_hold, dtype=np.float64).ravel()
    values = values[np.isfinite(values)]
    if values.size < 2:
        raise ValueError(f"a teacher band needs at least 2 finite stable-hold frames, got {values.size}")
    return values


def band_mean_sd(fn_min_hold: Sequence[float] | np.ndarray, source: str) -> TeacherBand:
    """mean ± sample sd of F_n,min over stable-hold frames (the band the paper reports)."""
    values = _hold_values(fn_min_hold)
    return TeacherBand(float(values.mean()), float(values.std(ddof=1)), source, int(values.size))


def band_p10_p90(fn_min_hold: Sequence[float] | np.ndarray, source: str) -> TeacherBand:
    """The p10–p90 range of the same frames (the paper's stricter sensitivity reference)."""
    values = _hold_values(fn_min_hold)
    p10, p90 = np.percentile(values, [10, 90])
    return TeacherBand(float((p10 + p90) / 2), float((p90 - p10) / 2), f"{source}, p10-p90",
                       int(values.size))


def stable_hold_values(fn_min: np.ndarray, states: Sequence[str],
                       hold_states: Sequence[str] = STABLE_HOLD_STATES) -> np.ndarray:
    """F_n,min of one episode's frames whose reflex state is a stable-hold state."""
    fn = np.asarray(fn_min, dtype=np.float64).ravel()
    if len(states) != fn.size:
        raise ValueError(f"{len(states)} reflex states for {fn.size} F_n,min samples")
    mask = np.fromiter((s in hold_states for s in states), dtype=bool, count=fn.size)
    return fn[mask]


def _longest_run(mask: np.ndarray) -> int:
    if not mask.any():
        return 0
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max())


@dataclass(frozen=True, slots=True)
class EpisodeRegime:
    """One rollout's tactile-regime figures (frame counts; times in seconds of the recording)."""

    frames: int
    cq_frames: int
    cq_near_frames: int
    longest_near_run: int
    has_near_run: bool  # longest run >= run_frames
    onset_t_s: float | None  # τ_e
    onset_window_cq_frames: int
    onset_window_near_frames: int
    time_to_release_s: float | None

    @property
    def is_cq_episode(self) -> bool:
        return self.cq_frames > 0

    @property
    def cq_near_fraction(self) -> float | None:
        return self.cq_near_frames / self.cq_frames if self.cq_frames else None

    @property
    def onset_occupancy(self) -> float | None:
        if not self.onset_window_cq_frames:
            return None
        return self.onset_window_near_frames / self.onset_window_cq_frames


def episode_regime(
    fn_min: Sequence[float] | np.ndarray,
    timestamps_s: Sequence[float] | np.ndarray,
    band: TeacherBand = PAPER_BAND,
    *,
    gripper_mm: Sequence[float] | np.ndarray | None = None,
    cq_threshold: float = CQ_THRESHOLD,
    run_frames: int = TEACHER_RUN_FRAMES,
    onset_window_s: float = ONSET_WINDOW_S,
    release_open_mm: float = RELEASE_OPEN_MM,
) -> EpisodeRegime:
    """The regime figures of one episode from its per-frame F_n,min, timestamps and gripper opening."""
    fn = np.asarray(fn_min, dtype=np.float64).ravel()
    t = np.asarray(timestamps_s, dtype=np.float64).ravel()
    if fn.size != t.size:
        raise ValueError(f"{fn.size} F_n,min samples but {t.size} timestamps")
    if t.size and (not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0)):
        raise ValueError("timestamps must be finite and non-decreasing")
    if run_frames < 1:
        raise ValueError(f"run_frames must be >= 1, got {run_frames}")
    finite = np.isfinite(fn)  # a failed sensor read satisfies no predicate
    cq = finite & (fn > cq_threshold)
    near = cq & (np.abs(fn - band.center) <= band.half_width)
    longest = _longest_run(near)

    onset_t: float | None = None
    window_cq = window_near = 0
    release: float | None = None
    if cq.any():
        onset = int(np.argmax(cq))
        onset_t = float(t[onset])
        window = (t >= onset_t) & (t < onset_t + onset_window_s)
        window_cq, window_near = int((cq & window).sum()), int((near & window).sum())
        if gripper_mm is not None:
            release = _time_to_release(np.asarray(gripper_mm, dtype=np.float64).ravel(), t, onset,
                                       release_open_mm)
    return EpisodeRegime(
        frames=int(fn.size), cq_frames=int(cq.sum()), cq_near_frames=int(near.sum()),
        longest_near_run=longest, has_near_run=longest >= run_frames, onset_t_s=onset_t,
        onset_window_cq_frames=window_cq, onset_window_near_frames=window_near,
        time_to_release_s=release,
    )


def _time_to_release(gripper_mm: np.ndarray, t: np.ndarray, onset: int, open_mm: float) -> float | None:
    if gripper_mm.size != t.size:
        raise ValueError(f"{gripper_mm.size} gripper samples but {t.size} timestamps")
    after = gripper_mm[onset:]
    running_min = np.minimum.accumulate(np.where(np.isfinite(after), after, np.inf))
    opened = np.flatnonzero(after - running_min > open_mm)
    if opened.size == 0:
        return None
    return float(t[onset + opened[0]] - t[0])


@dataclass(frozen=True, slots=True)
class ConditionRegime:
    """Pooled figures of one condition (a row of the paper's tables)."""

    episodes: int
    cq_episodes: int
    near_run_episodes: int
    cq_near_pooled: float | None  # ΣN / ΣC over the condition
    onset_occupancy_pooled: float | None  # Σ window N / Σ window C
    mean_time_to_release_s: float | None  # over episodes that released
    released_episodes: int


def pool(regimes: Sequence[EpisodeRegime]) -> ConditionRegime:
    if not regimes:
        raise ValueError("a condition needs at least one episode")
    sum_c = sum(r.cq_frames for r in regimes)
    sum_n = sum(r.cq_near_frames for r in regimes)
    win_c = sum(r.onset_window_cq_frames for r in regimes)
    win_n = sum(r.onset_window_near_frames for r in regimes)
    releases = [r.time_to_release_s for r in regimes if r.time_to_release_s is not None]
    return ConditionRegime(
        episodes=len(regimes),
        cq_episodes=sum(r.is_cq_episode for r in regimes),
        near_run_episodes=sum(r.has_near_run for r in regimes),
        cq_near_pooled=sum_n / sum_c if sum_c else None,
        onset_occupancy_pooled=win_n / win_c if win_c else None,
        mean_time_to_release_s=float(np.mean(releases)) if releases else None,
        released_episodes=len(releases),
    )


def release_time_reduction(condition_s: float, baseline_s: float) -> float:
    """1 − condition / baseline (the paper's "release-time reduction" against its matched baseline)."""
    if not (math.isfinite(condition_s) and math.isfinite(baseline_s)) or baseline_s <= 0:
        raise ValueError(f"need finite times and a positive baseline, got {condition_s}, {baseline_s}")
    return 1.0 - condition_s / baseline_s
