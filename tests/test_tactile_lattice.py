"""The sampled-rows search window of the contact region (#19): same region as the full-frame opening."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from controller.tactile import SensorCalibration, TactileConfig, TactileProcessor, color_difference
from controller.tactile.lattice import ContactLattice
from controller.types import NoiseStats, SensorNoise

THRESHOLD = 12.0


def _calibration(baseline: np.ndarray) -> SensorCalibration:
    zero = NoiseStats(0.0, 0.0, 0.0)
    noise = SensorNoise(zero, zero, zero, zero, zero, contact_threshold=THRESHOLD)
    return SensorCalibration("left", baseline, cv2.cvtColor(baseline, cv2.COLOR_BGR2GRAY), THRESHOLD,
                             noise, baseline.shape)


def _plain_region(image: np.ndarray, baseline: np.ndarray, kernel_px: int,
                  min_pixels: int) -> tuple[np.ndarray, int, float, tuple[float, float]] | None:
    """Mask, pixels, |d| sum and centroid as the metrics docstring defines them: full-frame opening."""
    diff = color_difference(image, baseline)
    _, mask = cv2.threshold(diff, THRESHOLD, 255, cv2.THRESH_BINARY)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((kernel_px, kernel_px), np.uint8))
    pixels = cv2.countNonZero(mask)
    if pixels < min_pixels:
        return None
    weights = np.where(mask > 0, diff, 0).astype(np.float64)
    ys, xs = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    total = weights.sum()
    centroid = (float((weights * xs).sum() / total), float((weights * ys).sum() / total))
    return mask, pixels, float(total), centroid


def _frame(rng: np.random.Generator, baseline: np.ndarray, kernel_px: int) -> np.ndarray:
    """A frame with what the lattice must not miss or be fooled by: speckle near the threshold
    (isolated pixels, short runs), blobs exactly one kernel wide, blobs clipped by the image edges and
    corners (the border rule keeps a narrower in-image part), and sometimes one large contact."""
    height, width = baseline.shape[:2]
    delta = np.zeros((height, width), dtype=np.int16)
    speckle = rng.random((height, width)) < rng.choice([0.0, 0.01, 0.1])
    delta[speckle] = 15  # above the threshold alone
    for _ in range(int(rng.integers(0, 4))):
        side = int(rng.integers(1, kernel_px + 2))
        y = int(rng.integers(-side + 1, height))
        x = int(rng.integers(-side + 1, width))
        delta[max(0, y):y + side, max(0, x):x + side] = 20
    if rng.random() < 0.5:
        cy, cx = int(rng.integers(0, height)), int(rng.integers(0, width))
        ry, rx = int(rng.integers(2, height // 3)), int(rng.integers(2, width // 3))
        cv2.ellipse(delta, (cx, cy), (rx, ry), 0.0, 0.0, 360.0, 40, -1)
    image = baseline.astype(np.int16)
    image[..., int(rng.integers(0, 3))] += delta
    return np.clip(image, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("height", [*range(6, 40), 240, 241, 242])
@pytest.mark.parametrize("kernel_px", [3, 5, 7])
def test_sampled_rows_leave_no_square_unsampled(height: int, kernel_px: int) -> None:
    """Every k rows in a row (and every in-image part of a square at the top or bottom, at least
    r + 1 rows high) holds a sampled row."""
    baseline = np.zeros((height, 8, 3), dtype=np.uint8)
    lattice = ContactLattice.build(baseline, kernel_px)
    if height < 2 * kernel_px:
        assert lattice is None
        return
    assert lattice is not None
    rows = set(lattice.rows)
    radius = kernel_px // 2
    for centre in range(height):
        square = range(max(0, centre - radius), min(height, centre + radius + 1))
        assert rows.intersection(square), (centre, sorted(rows))


def test_no_lattice_without_an_opening() -> None:
    assert ContactLattice.build(np.zeros((240, 320, 3), dtype=np.uint8), 1) is None


@pytest.mark.parametrize("shape", [(240, 320), (61, 83), (37, 29)])
@pytest.mark.parametrize("kernel_px", [3, 5, 7])
def test_region_equals_the_full_frame_opening(shape: tuple[int, int], kernel_px: int) -> None:
    """Mask, box, pixel count, |d| sum and centroid equal the plain full-frame computation on frames
    built to trip a window that is too small (edge-clipped squares, one-kernel blobs, speckle)."""
    rng = np.random.default_rng(kernel_px * 1000 + shape[0])
    baseline = rng.integers(60, 180, size=(*shape, 3), dtype=np.uint8)
    config = dataclasses.replace(TactileConfig(), morph_kernel_px=kernel_px, min_contact_area=0.0)
    processor = TactileProcessor(_calibration(baseline), config)
    assert processor._lattice is not None
    contacts = 0
    for _ in range(60):
        image = _frame(rng, baseline, kernel_px)
        expected = _plain_region(image, baseline, kernel_px, processor._min_pixels)
        region = processor.contact_region(image)
        if expected is None:
            assert region is None
            continue
        contacts += 1
        assert region is not None
        mask, pixels, weight, centroid = expected
        x, y, w, h = region.box
        assert (x, y, w, h) == tuple(cv2.boundingRect(mask))
        assert np.array_equal(region.mask, mask[y:y + h, x:x + w])
        assert region.pixels == pixels
        assert region.weight_sum == weight
        assert region.centroid_px == pytest.approx(centroid, abs=1e-9)
    assert contacts >= 20


def test_speckle_alone_is_no_contact_and_the_window_skips_it() -> None:
    """Isolated above-threshold pixels (no k x k square) give no contact; beside a contact they do not
    widen the window beyond it by more than the kernel's reach."""
    rng = np.random.default_rng(5)
    baseline = rng.integers(60, 180, size=(240, 320, 3), dtype=np.uint8)
    processor = TactileProcessor(_calibration(baseline), TactileConfig())
    lattice = processor._lattice
    assert lattice is not None
    image = baseline.copy()
    ys, xs = rng.integers(0, 240, 400), rng.integers(0, 320, 400)
    image[ys, xs, 0] = np.clip(image[ys, xs, 0].astype(np.int16) + 30, 0, 255).astype(np.uint8)
    assert processor.contact_region(image) is None
    image[100:140, 150:200, 1] = np.clip(image[100:140, 150:200, 1].astype(np.int16) + 40, 0, 255)
    window = lattice.search_window(image, THRESHOLD)
    assert window is not None
    x0, y0, x1, y1 = window
    assert 150 - 2 <= x0 <= 150 and 200 <= x1 <= 200 + 2 and 100 - 4 <= y0 <= 100 and 140 <= y1 <= 140 + 4


def test_grid_points_equal_the_numpy_formulation() -> None:
    """The grid points (plain Python since #19, kept-point indices cached per count) are those of the
    numpy formulation: image-fixed grid inside the mask, row-major, evenly thinned to max_points."""
    rng = np.random.default_rng(9)
    baseline = rng.integers(60, 180, size=(240, 320, 3), dtype=np.uint8)
    processor = TactileProcessor(_calibration(baseline), TactileConfig())
    lk = processor._lk
    for _ in range(40):
        h, w = int(rng.integers(1, 200)), int(rng.integers(1, 300))
        mask = np.zeros((h, w), dtype=np.uint8)
        cv2.ellipse(mask, (int(rng.integers(0, w)), int(rng.integers(0, h))),
                    (int(rng.integers(1, w + 1)), int(rng.integers(1, h + 1))), 0.0, 0.0, 360.0, 255, -1)
        x0, y0, sx, sy = (int(v) for v in rng.integers(0, 40, 4))
        inside = cv2.countNonZero(mask)
        got = processor._grid_points(mask, x0, y0, sx, sy, inside)
        if inside == 0:
            assert got is None
            continue
        step = max(lk.grid_px, int(np.ceil(np.sqrt(inside / lk.max_points))))
        off_x, off_y = (step // 2 - x0) % step, (step // 2 - y0) % step
        rows, cols = np.nonzero(mask[off_y::step, off_x::step])
        if rows.size == 0:
            assert got is None
            continue
        if rows.size > lk.max_points:
            keep = np.linspace(0, rows.size - 1, lk.max_points).round().astype(np.intp)
            rows, cols = rows[keep], cols[keep]
        expected = np.stack([cols * step + off_x + sx, rows * step + off_y + sy], axis=1)
        assert got is not None and got.dtype == np.float32 and got.shape == (rows.size, 1, 2)
        assert np.array_equal(got.reshape(-1, 2), expected.astype(np.float32))
        again = processor._grid_points(mask, x0, y0, sx, sy)  # counted here, cached thinning
        assert again is not None and np.array_equal(again, got)
