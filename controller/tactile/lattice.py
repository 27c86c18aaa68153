"""Where in a frame the opened contact mask can lie, found from every k-th row of the frame (#19).

The contact mask is the raw mask ``|d| > threshold`` opened with a k x k square (k = 2r + 1). An opening
keeps exactly the pixels of the k x k squares that lie wholly in the raw mask (at the image border,
where OpenCV's erosion treats outside pixels as set, the in-image part of such a square, at least
r + 1 rows high). If the sampled rows are k apart, the first at most r below the top edge and the last
at most r above the bottom edge, every such square holds a sampled row, whose pixels in the square are
above the threshold. So the opened mask lies inside the bounding box of the above-threshold pixels of
the sampled rows grown by 2r (a square reaches at most 2r from any of its pixels), and a frame with no
such pixel has no contact at all. Better still, a square's pixels in a sampled row are a run of k
set pixels, which survive a 1 x k opening of the sampled rows (with the same border rule), while the
isolated noise pixels around a contact do not: so the box's columns are those of the 1 x k-opened sampled
rows, and only its rows need growing by 2r. The exact computation then runs on that window only, with the same
result as on the full frame. The sampled rows are a strided view of the frame (no copy), so finding the
window costs about 1/k of a full-frame pass.

Such a start row always exists: of the r + 1 candidate starts 0..r, the distance of the last sampled row
from the bottom, ``(height - 1 - start) mod k``, takes r + 1 consecutive values mod k, and they cannot
all exceed r.
"""

from __future__ import annotations

import cv2
import numpy as np


class ContactLattice:
    """Every ``kernel_px``-th row of one sensor's frames, enough to bound a ``kernel_px`` opening."""

    def __init__(self, baseline: np.ndarray, kernel_px: int, first_row: int) -> None:
        self.kernel_px = kernel_px
        self.first_row = first_row
        self.reach_px = 2 * (kernel_px // 2)
        self._height, self._width = baseline.shape[:2]
        self._baseline = np.ascontiguousarray(baseline[first_row::kernel_px])
        rows, width = self._baseline.shape[:2]
        self._absdiff = np.zeros_like(self._baseline)
        self._channels = tuple(np.zeros((rows, width), dtype=np.uint8) for _ in range(3))
        self._diff = np.zeros((rows, width), dtype=np.uint8)
        self._mask = np.zeros((rows, width), dtype=np.uint8)
        self._runs = np.zeros((rows, width), dtype=np.uint8)
        self._row_kernel = np.ones((1, kernel_px), dtype=np.uint8)

    @classmethod
    def build(cls, baseline: np.ndarray, kernel_px: int) -> ContactLattice | None:
        """The sampling for ``baseline``'s shape (HxWx3 uint8); None without an opening (every pixel
        counts) or for an image too small to gain from it."""
        height = baseline.shape[0]
        if kernel_px <= 1 or baseline.ndim != 3 or baseline.shape[2] != 3 or height < 2 * kernel_px:
            return None
        radius = kernel_px // 2
        first = next(start for start in range(radius + 1) if (height - 1 - start) % kernel_px <= radius)
        return cls(baseline, kernel_px, first)

    @property
    def rows(self) -> range:
        """The sampled rows of the image."""
        return range(self.first_row, self._height, self.kernel_px)

    def search_window(self, image: np.ndarray, threshold: float) -> tuple[int, int, int, int] | None:
        """``x0, y0, x1, y1`` (end exclusive) of the image part that holds the opened contact mask of
        ``image`` (``|d| > threshold`` opened with the lattice's kernel), or None when it is empty."""
        cv2.absdiff(image[self.first_row::self.kernel_px], self._baseline, dst=self._absdiff)
        blue, green, red = cv2.split(self._absdiff, self._channels)
        cv2.add(blue, green, dst=self._diff)
        diff = cv2.add(self._diff, red, dst=self._diff)
        _, mask = cv2.threshold(diff, threshold, 255, cv2.THRESH_BINARY, dst=self._mask)
        runs = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._row_kernel, dst=self._runs)
        sx, sy, sw, sh = cv2.boundingRect(runs)
        if sw == 0:
            return None
        reach = self.reach_px
        top = self.first_row + sy * self.kernel_px
        bottom = self.first_row + (sy + sh - 1) * self.kernel_px
        return sx, max(0, top - reach), sx + sw, min(self._height, bottom + reach + 1)
