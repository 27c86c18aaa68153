"""The paper's printed statistics, recomputed to the printed digits (appendix "Statistical Notes")."""

from __future__ import annotations

import pytest

from experiment.statistics import across_seeds, compare, fisher_two_sided, format_p, wilson

# Table "Key binary comparisons": (A successes/20, B successes/20, A text, B text, printed p).
BINARY_TABLE = [
    (19, 3, "95.0% [76.4, 99.1]", "15.0% [5.2, 36.0]", "4.1 × 10^-7"),
    (19, 10, "95.0% [76.4, 99.1]", "50.0% [29.9, 70.1]", "3.3 × 10^-3"),
    (19, 6, "95.0% [76.4, 99.1]", "30.0% [14.5, 51.9]", "3.9 × 10^-5"),
    (19, 1, "95.0% [76.4, 99.1]", "5.0% [0.9, 23.6]", "5.8 × 10^-9"),
    (19, 11, "95.0% [76.4, 99.1]", "55.0% [34.2, 74.2]", "8.4 × 10^-3"),
]


@pytest.mark.parametrize(("a", "b", "a_text", "b_text", "p_text"), BINARY_TABLE)
def test_binary_table_rows(a: int, b: int, a_text: str, b_text: str, p_text: str) -> None:
    row = compare("stable", a, 20, b, 20)
    assert row.a.percent() == a_text
    assert row.b.percent() == b_text
    assert format_p(row.p_value) == p_text


def test_policy_only_vs_arbiter_failure_row() -> None:
    # Experiment 3: failures 9/20 policy-only vs 0/20 with the arbiter; printed with three digits.
    row = compare("failure", 9, 20, 0, 20)
    assert row.a.percent() == "45.0% [25.8, 65.8]"
    assert row.b.percent() == "0.0% [0.0, 16.1]"
    assert format_p(row.p_value, digits=3) == "1.23 × 10^-3"


def test_paper_cup_ood_p_value() -> None:
    # Experiment 1c: 8/10 vs 3/10 stable, "not significant (two-sided Fisher p=0.0698)".
    assert format_p(fisher_two_sided(8, 10, 3, 10), digits=3) == "0.0698"


def test_fisher_is_symmetric_and_one_for_equal_rates() -> None:
    assert fisher_two_sided(5, 10, 5, 10) == pytest.approx(1.0)
    assert fisher_two_sided(19, 20, 3, 20) == pytest.approx(fisher_two_sided(3, 20, 19, 20))


@pytest.mark.parametrize(("k", "n"), [(-1, 5), (6, 5), (0, 0)])
def test_counts_are_checked(k: int, n: int) -> None:
    with pytest.raises(ValueError):
        wilson(k, n)


def test_bool_counts_are_refused() -> None:
    with pytest.raises(TypeError):
        wilson(True, 5)  # type: ignore[arg-type]


def test_across_seeds_mean_and_sample_sd() -> None:
    s = across_seeds([0.70, 0.72, 0.74])
    assert s.mean == pytest.approx(0.72)
    assert s.sd == pytest.approx(0.02)  # sample sd (ddof = 1)
    assert s.text(scale=100, unit="%") == "72.0±2.0%"
    single = across_seeds([0.5])
    assert single.sd is None and "1 seed" in single.text()
    with pytest.raises(ValueError):
        across_seeds([])


def test_format_p_rounding_carries_into_the_exponent() -> None:
    assert format_p(9.96e-4) == "1.0 × 10^-3"
    assert format_p(0.5) == "0.50"
