"""A fixed small CPU workload, measured in the same run as a benchmark, so figures from different days
(this VM's speed varies several-fold) can be compared as ratios to it.

The workload is deliberately boring and stable: a pure-Python integer loop (interpreter speed), a
float64 matrix product (BLAS, single thread) and an OpenCV Gaussian blur of a 320x240 image (the
kind of work the tactile pipeline does). Each is timed as the median of several repetitions.

Usage from a benchmark::

    from benchmarks.machine_reference import measure_reference
    ref = measure_reference()
    print(ref.line())          # one human-readable line
    summary["machine_reference"] = ref.as_dict()

Run alone: ``python benchmarks/machine_reference.py`` prints the line and the JSON.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import cv2
import numpy as np

_REPEATS = 7


def _median_ms(work: Callable[[], object], repeats: int = _REPEATS) -> float:
    work()  # warm caches and lazy initialisation once
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        work()
        samples.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(samples)


def _python_loop() -> int:
    total = 0
    for i in range(200_000):
        total += i * i % 7
    return total


_MAT = np.random.default_rng(0).standard_normal((160, 160))
_IMG = np.random.default_rng(1).integers(0, 255, size=(240, 320, 3), dtype=np.uint8)


def _matmul() -> np.ndarray:
    out = _MAT
    for _ in range(8):
        out = out @ _MAT
        out /= np.abs(out).max()
    return out


def _blur() -> np.ndarray:
    out = _IMG
    for _ in range(10):
        out = cv2.GaussianBlur(out, (0, 0), 3.0)
    return out


@dataclass(frozen=True)
class MachineReference:
    """Median wall times (ms) of the fixed workloads; smaller is a faster machine or a quieter moment."""

    python_loop_ms: float
    matmul_ms: float
    cv_blur_ms: float

    @property
    def score_ms(self) -> float:
        """One number: the sum of the three medians."""
        return self.python_loop_ms + self.matmul_ms + self.cv_blur_ms

    def line(self) -> str:
        return (
            f"machine reference: {self.score_ms:.1f} ms total "
            f"(python loop {self.python_loop_ms:.1f} ms, matmul {self.matmul_ms:.1f} ms, "
            f"cv blur {self.cv_blur_ms:.1f} ms; smaller = faster)"
        )

    def as_dict(self) -> dict[str, float]:
        return {**asdict(self), "score_ms": self.score_ms}


def measure_reference() -> MachineReference:
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return MachineReference(
            python_loop_ms=_median_ms(_python_loop),
            matmul_ms=_median_ms(_matmul),
            cv_blur_ms=_median_ms(_blur),
        )
    finally:
        cv2.setNumThreads(previous)


if __name__ == "__main__":
    ref = measure_reference()
    print(ref.line())
    json.dump(ref.as_dict(), sys.stdout)
    print()
