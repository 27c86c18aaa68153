"""Statistics of the paper's comparisons (appendix "Statistical Notes"), computed with scipy/statsmodels.

* Binary outcomes (stable vs. not stable, failure vs. not): two-sided Fisher exact tests
  (``scipy.stats.fisher_exact``) and 95 % Wilson score intervals
  (``statsmodels.stats.proportion.proportion_confint(method="wilson")``).
* Multi-seed tables: mean ± sample standard deviation (ddof = 1) across seeds.

Nothing here is hand-rolled: the functions only shape inputs and outputs for the report.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from scipy.stats import fisher_exact
from statsmodels.stats.proportion import proportion_confint


def _check_count(successes: int, trials: int) -> None:
    for name, value in (("successes", successes), ("trials", trials)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in 0..{trials}, got {successes}")


@dataclass(frozen=True, slots=True)
class Proportion:
    """``successes`` of ``trials`` with its 95 % Wilson interval (fractions in [0, 1])."""

    successes: int
    trials: int
    low: float
    high: float

    @property
    def rate(self) -> float:
        return self.successes / self.trials

    def percent(self, digits: int = 1) -> str:
        """``95.0% [76.4, 99.1]`` — the layout of the paper's binary-statistics table."""
        return (f"{100 * self.rate:.{digits}f}% [{100 * self.low:.{digits}f}, "
                f"{100 * self.high:.{digits}f}]")


def wilson(successes: int, trials: int, alpha: float = 0.05) -> Proportion:
    """The proportion with its Wilson score interval at confidence ``1 - alpha``."""
    _check_count(successes, trials)
    low, high = proportion_confint(successes, trials, alpha=alpha, method="wilson")
    return Proportion(successes, trials, float(low), float(high))


def fisher_two_sided(a_successes: int, a_trials: int, b_successes: int, b_trials: int) -> float:
    """Two-sided Fisher exact p-value of the 2×2 table (successes / failures of A and B)."""
    _check_count(a_successes, a_trials)
    _check_count(b_successes, b_trials)
    table = [[a_successes, a_trials - a_successes], [b_successes, b_trials - b_successes]]
    return float(fisher_exact(table, alternative="two-sided").pvalue)


@dataclass(frozen=True, slots=True)
class BinaryComparison:
    """One row of the binary-statistics table: condition A vs. B on one endpoint."""

    endpoint: str
    a: Proportion
    b: Proportion
    p_value: float


def compare(endpoint: str, a_successes: int, a_trials: int, b_successes: int,
            b_trials: int) -> BinaryComparison:
    return BinaryComparison(endpoint, wilson(a_successes, a_trials), wilson(b_successes, b_trials),
                            fisher_two_sided(a_successes, a_trials, b_successes, b_trials))


def format_p(p: float, digits: int = 2) -> str:
    """A p-value as the paper prints it, ``digits`` significant: ``0.0698``; below 0.01 ``4.1 × 10^-7``."""
    if not math.isfinite(p) or p < 0:
        raise ValueError(f"not a p-value: {p}")
    if p == 0:
        return "0"
    if p >= 0.01:
        return f"{p:#.{digits}g}"
    exponent = math.floor(math.log10(p))
    mantissa = p / 10**exponent
    text = f"{mantissa:.{digits - 1}f}"
    if text.startswith("10"):  # 9.96e-4 rounds up to 10.0 × 10^-4
        exponent += 1
        text = f"{mantissa / 10:.{digits - 1}f}"
    return f"{text} × 10^{exponent}"


@dataclass(frozen=True, slots=True)
class SeedSummary:
    """Mean ± sample sd across seeds; ``sd`` is None with a single seed (it is undefined)."""

    values: tuple[float, ...]
    mean: float
    sd: float | None

    def text(self, scale: float = 1.0, digits: int = 1, unit: str = "") -> str:
        if self.sd is None:
            return f"{self.mean * scale:.{digits}f}{unit} (1 seed)"
        return f"{self.mean * scale:.{digits}f}±{self.sd * scale:.{digits}f}{unit}"


def across_seeds(values: Sequence[float]) -> SeedSummary:
    vals = tuple(float(v) for v in values)
    if not vals:
        raise ValueError("across_seeds needs at least one value")
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"non-finite value among {vals}")
    sd = statistics.stdev(vals) if len(vals) > 1 else None
    return SeedSummary(vals, statistics.fmean(vals), sd)
