"""Stats in lerobot's format: exact image histograms, numeric stats, and pooled aggregation."""

from __future__ import annotations

import numpy as np

from storage.stats import QUANTILE_KEYS, QUANTILES, STAT_KEYS, ImageStats, aggregate, numeric_stats


def test_image_stats_match_numpy_on_the_sampled_pixels():
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) // (i + 1) for i in range(7)]
    acc = ImageStats(480, 640, sample_every=2)
    sampled = []
    for i, f in enumerate(frames):
        if acc.wants(i):
            acc.update(f[..., ::-1].copy(), bgr=True)  # BGR input, RGB stats
            sampled.append(f[::4, ::4])  # lerobot's downsampling stride for 640 px
    s = acc.result()
    pix = np.stack(sampled).reshape(-1, 3).astype(np.float64) / 255.0
    assert set(s) == set(STAT_KEYS) and s["count"].tolist() == [4]
    for key in ("min", "max", "mean", "std"):
        assert s[key].shape == (3, 1, 1)
        np.testing.assert_allclose(s[key].reshape(3), getattr(np, key)(pix, axis=0), rtol=1e-12, atol=1e-12)
    for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
        np.testing.assert_allclose(s[key].reshape(3), np.quantile(pix, q, axis=0), atol=1e-12)


def test_numeric_stats_and_aggregation():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(300, 4))
    whole = numeric_stats(x)
    parts = aggregate([numeric_stats(x[:120]), numeric_stats(x[120:])])
    assert whole["count"].tolist() == parts["count"].tolist() == [300]
    for key in ("min", "max", "mean", "std"):
        np.testing.assert_allclose(parts[key], whole[key], rtol=1e-12)
    np.testing.assert_allclose(whole["q50"], np.median(x, axis=0))
    flag = numeric_stats(np.array([True, False, False, True])[:, None])
    assert flag["mean"].tolist() == [0.5] and flag["max"].tolist() == [1.0]
