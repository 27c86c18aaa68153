"""bench_recording's paired comparison of recording windows against the alone windows around them."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

from bench_recording import loop_ratios, paired_comparison


def _window(kind: str, loop_late: int, pacer_late: int, own: int | None = None) -> dict:
    unexplained = loop_late if own is None else own
    return {"kind": kind, "loop": {"ticks": 100, "late_over_2ms": loop_late,
                                   "late_over_2ms_without_a_platform_stall": unexplained},
            "platform_reference": {"deadlines": 100, "late_over_2ms": pacer_late}}


def test_each_recording_window_is_paired_with_the_alone_windows_around_it() -> None:
    windows = [_window("alone", 2, 1), _window("recording", 10, 1, own=8), _window("alone", 4, 3),
               _window("recording", 3, 3, own=0), _window("alone", 2, 1)]
    paired = paired_comparison(windows)
    first, second = paired["pairs"]
    # (0.10 - 0.01) - ((0.02 + 0.04) / 2 - (0.01 + 0.03) / 2) = 0.09 - 0.01
    assert first["loop_excess"] == pytest.approx(0.08)
    assert first["loop_own"] == pytest.approx(0.08 - 0.03)
    # (0.03 - 0.03) - ((0.04 + 0.02) / 2 - (0.03 + 0.01) / 2) = -0.01: the platform explains it all
    assert second["loop_excess"] == pytest.approx(-0.01)
    assert paired["loop_excess"]["n"] == 2
    assert paired["loop_excess"]["worse_while_recording"] == 1
    assert paired["loop_excess"]["mean"] == pytest.approx(0.035)
    assert paired["loop_excess_after_first"]["n"] == 1
    assert paired["loop_excess_after_first"]["mean"] == pytest.approx(-0.01)
    assert 0.0 < paired["loop_excess"]["wilcoxon_p_greater"] <= 1.0


def test_identical_windows_give_no_excess_and_no_p_value() -> None:
    windows = [_window("alone", 1, 1), _window("recording", 1, 1), _window("alone", 1, 1)]
    paired = paired_comparison(windows)
    assert paired["loop_excess"] == {"n": 1, "mean": 0.0, "worse_while_recording": 0,
                                     "wilcoxon_p_greater": None}
    ratios = loop_ratios({"windows": windows})
    assert ratios["loop_late_per_tick_recording_over_alone"] == pytest.approx(1.0)
    assert ratios["pacer_late_recording_over_alone"] == pytest.approx(1.0)
