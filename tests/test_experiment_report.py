"""The report's tables are counts and pooled ratios over the trial records, beside the paper's numbers."""

from __future__ import annotations

import re

import pytest

from experiment.metrics import PAPER_BAND, EpisodeRegime
from experiment.report import ReportBuilder, ReportInput, TrialRecord, render_html, write_report
from experiment.statistics import fisher_two_sided, format_p


def _regime(cq: int, near: int, run: int, win_c: int = 0, win_n: int = 0,
            release: float | None = None) -> EpisodeRegime:
    return EpisodeRegime(frames=100, cq_frames=cq, cq_near_frames=near, longest_near_run=run,
                         has_near_run=run >= 10, onset_t_s=1.0 if cq else None,
                         onset_window_cq_frames=win_c, onset_window_near_frames=win_n,
                         time_to_release_s=release)


def _trials(variant: str, outcomes: list[str], *, condition: str = "id", arbiter: bool = False,
            seed: int = 42, regime: EpisodeRegime | None = None) -> list[TrialRecord]:
    return [TrialRecord(variant, seed, condition, arbiter, i, 1000 + i, o, "simulated panel",
                        regime or _regime(10, 5, 12), trace_t_s=(0.0, 1.0, 2.0),
                        trace_fn_min=(0.0, 2.0, 2.5))
            for i, o in enumerate(outcomes)]


@pytest.fixture
def data() -> ReportInput:
    trials = (
        _trials("reflex", ["stable"] * 19 + ["loose"], regime=_regime(10, 7, 12, 9, 6, release=15.0))
        + _trials("visual_manual", ["stable"] * 3 + ["loose"] * 11 + ["drop"] * 6,
                  regime=_regime(4, 1, 2))
        + _trials("visual_manual", ["stable"] * 10 + ["drop"] * 10, arbiter=True)
        + _trials("reflex_dyn", ["stable"] * 20, regime=_regime(10, 8, 15, 10, 8, release=12.0))
        + _trials("reflex", ["stable"] * 11 + ["drop"] * 9, condition="disturbance")
        + _trials("reflex", ["stable"] * 20, condition="disturbance", arbiter=True)
        + _trials("reflex", ["stable"] * 18 + ["loose"] * 2, seed=7)
    )
    return ReportInput("unit", tuple(trials), PAPER_BAND, simulator={"cup": {"k0_n_per_m": 110}},
                       main_seed=42)


def test_tables_count_what_the_records_say(data: ReportInput) -> None:
    b = ReportBuilder(data)
    assert b.main_seed == 42  # the plan's first seed, not the lowest
    assert ReportBuilder(ReportInput("u", data.trials, PAPER_BAND)).main_seed == 7
    exp1a = b.exp1a()
    assert [r.cells for r in exp1a.rows] == [
        ("95% (19/20)", "5% (1/20)", "0% (0/20)"),
        ("15% (3/20)", "55% (11/20)", "30% (6/20)"),
        ("50% (10/20)", "0% (0/20)", "50% (10/20)")]
    assert exp1a.rows[0].paper == ("95% (19/20)", "5% (1/20)", "0% (0/20)")
    exp2 = b.exp2()
    # pooled onset occupancy: 20 × 6 / 20 × 9; reduction 1 − 12 / 15 = 20 %.
    assert exp2.rows[0].cells[1] == "66.7%" and exp2.rows[1].cells[3] == "20.0%"
    exp3 = b.exp3()
    assert [r.cells for r in exp3.rows] == [("55% (11/20)", "45% (9/20)"), ("100% (20/20)", "0% (0/20)")]
    binary = {title: c for title, c, _ in b.comparisons()}
    first = binary["ACT reflex vs. visually screened manual-data (stable)"]
    assert format_p(first.p_value) == format_p(fisher_two_sided(19, 20, 3, 20)) == "4.1 × 10^-7"
    multiseed = b.multiseed()
    assert len(multiseed.rows) == 1 and multiseed.rows[0].cells[0] == "2"


def test_html_is_standalone_and_marks_simulated_labels(data: ReportInput, tmp_path) -> None:  # type: ignore[no-untyped-def]
    text = render_html(data)
    assert "simulated</b> five-annotator panel" in text
    assert "<svg" in text and "teacher band 2.41 ± 0.70" in text
    assert not re.search(r"<(script|link)\b", text)  # standalone: no external resources
    path = write_report(data, tmp_path / "out")
    assert path.read_text(encoding="utf-8") == text


def test_record_round_trip_and_bad_outcome() -> None:
    rec = _trials("reflex", ["drop"])[0]
    assert TrialRecord.from_json(rec.to_json()) == rec
    with pytest.raises(ValueError, match="outcome"):
        TrialRecord("reflex", 1, "id", False, 0, 0, "teleported", "x", _regime(0, 0, 0))
