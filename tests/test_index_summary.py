"""Tactile summary definitions (paper: CQ frame, teacher-near band, >=10-frame run, CQ-onset 3 s)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from storage.index.summary import onset_window_frames, tactile_summary

NAN = float("nan")


def test_hand_computed_mixed_trace() -> None:
    # idx:   0    1    2    3    4     5    6    7    8    9
    trace = [0.0, 1.5, 1.6, 2.0, 2.41, 3.2, 3.0, NAN, 2.0, 1.0]
    s = tactile_summary(np.array(trace), fps=10.0)
    # CQ is strict (> 1.5): 2, 3, 4, 5, 6, 8; the NaN (failed read) is nothing.
    assert s.frames == 10
    assert s.cq_frames == 6
    # Band 2.41 +- 0.7 = [1.71, 3.11]: 3, 4, 6, 8 (1.6 below, 3.2 above).
    assert s.teacher_near_frames == 4
    assert s.cq_near_frames == 4
    assert s.longest_teacher_near_run == 2  # frames 3-4
    assert not s.has_teacher_near_run_10
    assert s.cq_onset_frame == 2
    # The 3 s window (30 frames at 10 fps) covers the rest of the episode.
    assert s.cq_onset_3s_near_occupancy == pytest.approx(4 / 6)
    assert s.cq_near_fraction == pytest.approx(4 / 6)
    assert s.is_cq_episode


def test_run_flag_needs_ten_consecutive_teacher_near_frames() -> None:
    def trace(run: int) -> np.ndarray:
        return np.array([1.0] + [2.4] * run + [1.0] + [2.4] * 5)

    assert tactile_summary(trace(9), fps=30).longest_teacher_near_run == 9
    assert not tactile_summary(trace(9), fps=30).has_teacher_near_run_10
    assert tactile_summary(trace(10), fps=30).has_teacher_near_run_10
    s = tactile_summary(trace(12), fps=30)
    assert (s.longest_teacher_near_run, s.cq_near_frames) == (12, 17)
    # A CQ frame outside the band breaks the run just like a non-contact frame.
    broken = np.array([2.4] * 6 + [4.0] + [2.4] * 6)
    s = tactile_summary(broken, fps=30)
    assert (s.longest_teacher_near_run, s.has_teacher_near_run_10, s.cq_frames) == (6, False, 13)
    assert tactile_summary(broken, fps=30, run_frames=6).has_teacher_near_run_10


def test_band_is_inclusive_and_cq_filter_applies_first() -> None:
    # Band 1.5 +- 0.5 = [1.0, 2.0] reaches below the CQ threshold; all values are exact in binary.
    trace = np.array([0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.25])
    s = tactile_summary(trace, fps=25, band_center=1.5, band_half_width=0.5)
    assert s.cq_frames == 3  # 1.75, 2.0, 2.25
    assert s.teacher_near_frames == 5  # 1.0 .. 2.0, both bounds included
    assert s.cq_near_frames == 2  # 1.75, 2.0
    assert s.longest_teacher_near_run == 2


def test_onset_window_occupancy_only_counts_the_first_three_seconds() -> None:
    # fps 2: the window [tau, tau + 3 s) holds 6 frames, here frames 2..7.
    trace = np.array([0.0, 0.0, 2.4, 5.0, 2.4, 2.4, 5.0, 5.0, 2.4, 2.4, 2.4, 2.4])
    s = tactile_summary(trace, fps=2.0)
    assert s.cq_onset_frame == 2
    assert s.cq_onset_3s_near_occupancy == pytest.approx(3 / 6)
    assert s.cq_near_fraction == pytest.approx(7 / 10)


def test_onset_window_end_is_exclusive_at_30_fps() -> None:
    assert onset_window_frames(30.0) == 90
    assert onset_window_frames(25.0) == 75
    assert onset_window_frames(29.97) == 90
    far = np.full(200, 0.5)
    far[5:95] = 5.0  # 90 CQ frames, none near: frames 5..94 = [tau, tau + 3 s)
    far[95] = 2.4  # exactly 3 s after onset: outside the window
    assert tactile_summary(far, fps=30).cq_onset_3s_near_occupancy == 0.0
    far[94] = 2.4
    assert tactile_summary(far, fps=30).cq_onset_3s_near_occupancy == pytest.approx(1 / 90)


def test_no_contact_and_empty_episodes() -> None:
    s = tactile_summary(np.full(40, 1.2), fps=30)
    assert (s.cq_frames, s.cq_near_frames, s.longest_teacher_near_run) == (0, 0, 0)
    assert s.cq_onset_frame is None and s.cq_onset_3s_near_occupancy is None and s.cq_near_fraction is None
    assert not s.is_cq_episode
    empty = tactile_summary(np.array([]), fps=30)
    assert (empty.frames, empty.cq_frames, empty.cq_onset_3s_near_occupancy) == (0, 0, None)


def test_bad_input_is_rejected() -> None:
    with pytest.raises(ValueError, match="1-D"):
        tactile_summary(np.zeros((3, 2)), fps=30)
    with pytest.raises(ValueError, match="fps"):
        tactile_summary(np.zeros(3), fps=0)
    with pytest.raises(ValueError, match="run_frames"):
        tactile_summary(np.zeros(3), fps=30, run_frames=0)


def _reference(trace: list[float], fps: float) -> tuple[int, int, int, int, float | None]:
    """Straight loop over the paper's definitions, to cross-check the vectorized version."""
    cq = [v > 1.5 for v in trace]
    near = [c and abs(v - 2.41) <= 0.7 for c, v in zip(cq, trace, strict=True)]
    longest = run = 0
    for n in near:
        run = run + 1 if n else 0
        longest = max(longest, run)
    occupancy = None
    if any(cq):
        tau = cq.index(True) / fps
        in_window = [t for t in range(len(trace)) if tau <= t / fps < tau + 3.0]
        occupancy = sum(near[t] for t in in_window) / sum(cq[t] for t in in_window)
    band = sum(abs(v - 2.41) <= 0.7 for v in trace)
    return sum(cq), band, sum(near), longest, occupancy


@pytest.mark.parametrize("seed", range(6))
def test_matches_a_straight_loop_on_random_traces(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Piecewise-constant levels (shifted by a random offset) so that long runs and gaps both occur.
    levels = rng.choice([0.2, 1.2, 1.8, 2.4, 2.9, 3.6], size=40) + rng.uniform(-0.05, 0.05)
    trace = np.repeat(levels, rng.integers(1, 15, size=40))
    fps = float(rng.choice([10.0, 25.0, 30.0]))
    s = tactile_summary(trace, fps)
    cq, band, near, longest, occupancy = _reference([float(v) for v in trace], fps)
    assert (s.cq_frames, s.teacher_near_frames, s.cq_near_frames, s.longest_teacher_near_run) == (
        cq, band, near, longest)
    assert s.has_teacher_near_run_10 == (longest >= 10)
    if occupancy is None:
        assert s.cq_onset_3s_near_occupancy is None
    else:
        assert s.cq_onset_3s_near_occupancy is not None
        assert math.isclose(s.cq_onset_3s_near_occupancy, occupancy)
