"""Per-feature statistics in lerobot's format: ``min, max, mean, std, count, q01, q10, q50, q90, q99``.

Numeric features get per-dimension stats over the episode's frames (shape (D,), ``count`` (1,)).
Cameras get per-channel stats in [0, 1] of shape (3, 1, 1), computed like lerobot from sampled,
downsampled frames — but incrementally while recording: ``ImageStats.update`` adds a frame's
per-channel 256-bin histogram (exact for uint8), so ``save`` only reads a few histograms.
Aggregation across episodes follows lerobot's ``aggregate_feature_stats`` (count-weighted mean,
pooled variance, min/max, count-weighted quantiles).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)

Stats = dict[str, np.ndarray]


def numeric_stats(values: np.ndarray) -> Stats:
    """Stats of an (N, D) array along the frames axis (N >= 1)."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.shape[0] == 0:
        raise ValueError("stats of an empty episode")
    out: Stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    qs = np.quantile(x, QUANTILES, axis=0)
    for key, q in zip(QUANTILE_KEYS, qs, strict=True):
        out[key] = q
    return out


def downsample_factor(height: int, width: int, target: int = 150, threshold: int = 300) -> int:
    """lerobot's ``auto_downsample_height_width`` stride: images under 300 px stay full size."""
    if max(height, width) < threshold:
        return 1
    return max(1, int(max(height, width) / target))


class ImageStats:
    """Running per-channel histogram of sampled frames of one camera (RGB order)."""

    def __init__(self, height: int, width: int, sample_every: int = 3) -> None:
        self.sample_every = max(1, sample_every)
        self.stride = downsample_factor(height, width)
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.frames = 0

    def wants(self, frame_index: int) -> bool:
        return frame_index % self.sample_every == 0

    def update(self, image: np.ndarray, bgr: bool = False) -> None:
        small = image[:: self.stride, :: self.stride]
        for c in range(3):
            src = 2 - c if bgr else c
            self.hist[c] += np.bincount(small[..., src].ravel(), minlength=256)
        self.frames += 1

    def result(self) -> Stats:
        if self.frames == 0:
            raise ValueError("no frame sampled")
        return histogram_stats(self.hist, self.frames)


def histogram_stats(hist: np.ndarray, frames: int) -> Stats:
    """(3,1,1) stats in [0, 1] from per-channel uint8 histograms; quantiles as ``np.quantile``."""
    values = np.arange(256, dtype=np.float64)
    out: dict[str, list[float]] = {k: [] for k in STAT_KEYS if k != "count"}
    for c in range(3):
        h = hist[c]
        n = int(h.sum())
        nz = np.nonzero(h)[0]
        mean = float((h * values).sum() / n)
        var = float((h * (values - mean) ** 2).sum() / n)
        out["min"].append(float(nz[0]))
        out["max"].append(float(nz[-1]))
        out["mean"].append(mean)
        out["std"].append(var ** 0.5)
        cdf = np.cumsum(h)
        for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
            pos = q * (n - 1)
            lo, hi = int(np.floor(pos)), int(np.ceil(pos))
            v_lo = float(np.searchsorted(cdf, lo, side="right"))
            v_hi = float(np.searchsorted(cdf, hi, side="right"))
            out[key].append(v_lo + (pos - lo) * (v_hi - v_lo))
    stats: Stats = {k: (np.array(v) / 255.0).reshape(3, 1, 1) for k, v in out.items()}
    stats["count"] = np.array([frames], dtype=np.int64)
    return {k: stats[k] for k in STAT_KEYS}


def aggregate(stats_list: Iterable[Mapping[str, np.ndarray]]) -> Stats:
    """Combine per-episode stats of one feature exactly as lerobot's ``aggregate_feature_stats``."""
    items = [{k: np.asarray(v, dtype=np.float64) for k, v in s.items()} for s in stats_list]
    if not items:
        raise ValueError("nothing to aggregate")
    means = np.stack([s["mean"] for s in items])
    variances = np.stack([s["std"] ** 2 for s in items])
    counts = np.stack([s["count"] for s in items])
    total = counts.sum(axis=0)
    while counts.ndim < means.ndim:
        counts = np.expand_dims(counts, -1)
    mean = (means * counts).sum(axis=0) / total
    var = ((variances + (means - mean) ** 2) * counts).sum(axis=0) / total
    out: Stats = {
        "min": np.min(np.stack([s["min"] for s in items]), axis=0),
        "max": np.max(np.stack([s["max"] for s in items]), axis=0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": total.astype(np.int64),
    }
    for key in QUANTILE_KEYS:
        out[key] = (np.stack([s[key] for s in items]) * counts).sum(axis=0) / total
    return {k: out[k] for k in STAT_KEYS}


def aggregate_all(per_episode: Iterable[Mapping[str, Mapping[str, np.ndarray]]]) -> dict[str, Stats]:
    eps = list(per_episode)
    keys: list[str] = []
    for ep in eps:
        keys += [k for k in ep if k not in keys]
    return {k: aggregate([ep[k] for ep in eps if k in ep]) for k in keys}


def to_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


def from_json(data: Mapping[str, Mapping[str, Any]]) -> dict[str, Stats]:
    return {f: {k: np.asarray(v, dtype=np.int64 if k == "count" else np.float64) for k, v in s.items()}
            for f, s in data.items()}
