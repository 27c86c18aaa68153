"""Tactile-regime metrics against hand-computed traces."""

from __future__ import annotations

import numpy as np
import pytest

from experiment.metrics import (
    PAPER_BAND,
    TeacherBand,
    band_mean_sd,
    band_p10_p90,
    episode_regime,
    pool,
    release_time_reduction,
    stable_hold_values,
)

BAND = TeacherBand(2.4, 0.5, "test")  # near: 1.9 <= F <= 2.9


def test_counts_runs_and_pooling_by_hand() -> None:
    # frames: 0.5 (no CQ), 2.0 (N), 2.2 (N), 3.5 (CQ only), nan (nothing), 2.5 (N)
    fn = [0.5, 2.0, 2.2, 3.5, float("nan"), 2.5]
    t = np.arange(6) / 30.0
    r = episode_regime(fn, t, BAND, run_frames=2)
    assert (r.cq_frames, r.cq_near_frames, r.longest_near_run) == (4, 3, 2)
    assert r.has_near_run and r.is_cq_episode
    assert r.cq_near_fraction == pytest.approx(3 / 4)
    assert r.onset_t_s == pytest.approx(1 / 30)

    other = episode_regime([2.0, 1.0], [0.0, 0.1], BAND)  # 1 CQ frame, near
    pooled = pool([r, other])
    # Pooled ΣN/ΣC = (3 + 1) / (4 + 1), not the mean of 0.75 and 1.0.
    assert pooled.cq_near_pooled == pytest.approx(4 / 5)
    assert (pooled.episodes, pooled.cq_episodes, pooled.near_run_episodes) == (2, 2, 1)


def test_onset_window_uses_timestamps_not_indices() -> None:
    # Irregular timestamps: a dropped stretch means few frames fall inside [τ, τ + 3 s).
    fn = [2.0, 4.0, 2.0, 2.0, 2.0]
    t = [1.0, 2.0, 3.9, 4.1, 9.0]  # window [1.0, 4.0) holds frames 0, 1, 2
    r = episode_regime(fn, t, BAND)
    assert (r.onset_window_cq_frames, r.onset_window_near_frames) == (3, 2)
    assert r.onset_occupancy == pytest.approx(2 / 3)


def test_no_contact_episode() -> None:
    r = episode_regime([0.1, 0.2], [0.0, 0.04], BAND, gripper_mm=[70, 60])
    assert not r.is_cq_episode
    assert r.cq_near_fraction is None and r.onset_occupancy is None and r.time_to_release_s is None


def test_time_to_release_ignores_hold_adjustments() -> None:
    fn = [0.0, 2.0, 2.0, 2.0, 2.0, 2.0, 0.0]
    t = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    # closes to 50, a +1 mm protection step (not a release), then opens 2.5 mm above the minimum.
    grip = [70.0, 52.0, 50.0, 51.0, 50.5, 52.5, 60.0]
    r = episode_regime(fn, t, BAND, gripper_mm=grip)
    assert r.time_to_release_s == pytest.approx(5.0)
    assert release_time_reduction(13.4, 15.7) == pytest.approx(0.1465, abs=1e-4)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="timestamps"):
        episode_regime([1.0, 2.0], [0.0], BAND)
    with pytest.raises(ValueError, match="non-decreasing"):
        episode_regime([1.0, 2.0], [1.0, 0.5], BAND)
    with pytest.raises(ValueError):
        pool([])
    with pytest.raises(ValueError):
        release_time_reduction(1.0, 0.0)


def test_teacher_band_measured_from_stable_hold_frames() -> None:
    fn = np.array([0.2, 1.0, 2.0, 3.0, 4.0, 0.1])
    states = ["idle", "closing", "holding", "holding", "holding", "releasing"]
    hold = stable_hold_values(fn, states)
    np.testing.assert_array_equal(hold, [2.0, 3.0, 4.0])
    band = band_mean_sd(hold, "reflex demos")
    assert (band.center, band.half_width, band.frames) == (pytest.approx(3.0), pytest.approx(1.0), 3)
    p = band_p10_p90(hold, "reflex demos")
    assert (p.low, p.high) == (pytest.approx(2.2), pytest.approx(3.8))
    with pytest.raises(ValueError):
        band_mean_sd([1.0], "too few")
    assert PAPER_BAND.text().startswith("2.41 ± 0.70")
