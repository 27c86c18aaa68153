"""Per-episode tactile-regime summary, as defined in the paper (Appendix "Contact-Qualified Threshold",
"Metric Roles and Failure Taxonomy").

Frame predicates over the weaker-side normal-contact proxy F_n,min (dimensionless):

* CQ (contact-qualified) frame ``C_t``: ``F_n,min > cq_threshold`` (1.5, the controller's grasp-onset
  threshold reused as a conservative lower bound);
* teacher-near band: ``|F_n,min - band_center| <= band_half_width`` (stable-hold band 2.41 ± 0.7);
* ``N_t``: the frame is CQ *and* in the band (the paper applies the CQ filter first).

Summaries: CQ episode (at least one CQ frame), the longest run of consecutive ``N_t`` frames and the
event-style ">= 10-frame teacher-near run" flag, "CQ frames near teacher" = sum N_t / sum C_t over the
episode, and "CQ-onset 3 s near/CQ occupancy" = the same ratio inside ``[tau_e, tau_e + 3 s)`` where
``tau_e`` is the timestamp of the first CQ frame (frame ``t`` has timestamp ``t / fps``).
Non-finite samples (a failed sensor read) satisfy no predicate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CQ_THRESHOLD = 1.5
TEACHER_BAND_CENTER = 2.41
TEACHER_BAND_HALF_WIDTH = 0.7
TEACHER_RUN_FRAMES = 10
ONSET_WINDOW_S = 3.0


@dataclass(frozen=True, slots=True)
class TactileSummary:
    """Counts are in frames; ``cq_onset_3s_near_occupancy`` is None when the episode has no CQ frame."""

    frames: int
    cq_frames: int
    teacher_near_frames: int  # in the band, regardless of CQ
    cq_near_frames: int  # N_t: CQ and in the band
    longest_teacher_near_run: int  # longest run of consecutive N_t frames
    has_teacher_near_run_10: bool  # longest run >= run_frames (10 by default)
    cq_onset_frame: int | None  # first CQ frame index (tau_e * fps)
    cq_onset_3s_near_occupancy: float | None

    @property
    def is_cq_episode(self) -> bool:
        return self.cq_frames > 0

    @property
    def cq_near_fraction(self) -> float | None:
        """"CQ frames near teacher": sum N_t / sum C_t, None without CQ frames."""
        return self.cq_near_frames / self.cq_frames if self.cq_frames else None


def _longest_true_run(mask: np.ndarray) -> int:
    if not mask.any():
        return 0
    # Run boundaries from the edges of the 0/1 signal padded with zeros on both ends.
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    return int((ends - starts).max())


def onset_window_frames(fps: float, window_s: float = ONSET_WINDOW_S) -> int:
    """Number of frames k >= 0 with k / fps < window_s (90 at 30 fps, 75 at 25 fps)."""
    # The small epsilon keeps 3 s * 30 fps = 90.00000000000001 from admitting a 91st frame.
    return max(1, math.ceil(window_s * fps - 1e-9))


def tactile_summary(
    fn_min: np.ndarray,
    fps: float,
    cq_threshold: float = CQ_THRESHOLD,
    band_center: float = TEACHER_BAND_CENTER,
    band_half_width: float = TEACHER_BAND_HALF_WIDTH,
    run_frames: int = TEACHER_RUN_FRAMES,
    onset_window_s: float = ONSET_WINDOW_S,
) -> TactileSummary:
    """Summarize one episode's F_n,min trace (one sample per recorded frame at ``fps``)."""
    values = np.asarray(fn_min, dtype=np.float64)
    if values.ndim != 1:
        raise ValueError(f"fn_min must be 1-D (one value per frame), got shape {values.shape}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if run_frames < 1:
        raise ValueError(f"run_frames must be >= 1, got {run_frames}")
    if band_half_width < 0:
        raise ValueError(f"band_half_width must be >= 0, got {band_half_width}")

    finite = np.isfinite(values)
    cq = finite & (values > cq_threshold)
    in_band = finite & (np.abs(values - band_center) <= band_half_width)
    near = cq & in_band
    longest = _longest_true_run(near)

    onset: int | None = None
    occupancy: float | None = None
    if cq.any():
        onset = int(np.argmax(cq))
        window = slice(onset, onset + onset_window_frames(fps, onset_window_s))
        # The window starts on a CQ frame, so the denominator is at least 1.
        occupancy = float(near[window].sum()) / float(cq[window].sum())

    return TactileSummary(
        frames=int(values.size),
        cq_frames=int(cq.sum()),
        teacher_near_frames=int(in_band.sum()),
        cq_near_frames=int(near.sum()),
        longest_teacher_near_run=longest,
        has_teacher_near_run_10=longest >= run_frames,
        cq_onset_frame=onset,
        cq_onset_3s_near_occupancy=occupancy,
    )
