"""Per-frame tactile proxies of one calibrated vision-based tactile sensor.

Pipeline (each step OpenCV, on uint8 images):

1. ``|d|``: ``cv2.absdiff(frame, baseline)`` summed over the B, G, R channels (L1 colour difference,
   saturated at 255), so opposite shifts of the coloured LED shading add up instead of cancelling
   as they would in a grey-level difference.
2. Contact mask: ``|d| > contact_threshold`` (from calibration), opened with a small square kernel to
   drop isolated noise pixels. Below ``min_contact_area`` the frame counts as no contact and every
   proxy is 0.
3. ``fn``, the dimensionless normal-contact proxy F_n (weighted contact intensity)::

       F_n = 100 * mean over ALL pixels of (mask * |d|) / 255

   i.e. the contact region's colour difference as a percentage of a full-scale difference over the
   whole image. It is resolution independent (a mean, not a sum) and exactly 0 without contact.
   The whole |d| of contact pixels counts (not only its excess over the threshold): the dead zone
   at light touch is then only the pixels still below the threshold, which keeps F_n close to
   proportional to the contact load from the first touch on.
   Scale: with the synthetic renderer's defaults (``controller.sim.tactile_render``) and its
   default patch, F_n = (10 +- 1) x normal force in newtons over 0.05-0.6 N (tested to +-25 %), so
   onset 1.5 ~ 0.15 N, the teacher band 2.41 +- 0.7 ~ 0.17-0.31 N and protection ~4.5 ~ 0.45 N,
   below the cup's 0.5 N visible-deformation load. Above ~0.6 N the renderer's brightest contact
   pixels saturate |d| and F_n grows sub-linearly (about 6.4 at 1 N). On the real sensor F_n is on
   the sensor's own, uncalibrated scale.
4. ``contact_area``: fraction of the image in the mask.
5. ``cop_x, cop_y``: the |d|-weighted (F_n-weighted) centroid of the mask (``cv2.moments``),
   normalized to -1..1 with 0 at the image centre, +x right, +y down.
6. Shear: optical flow from the baseline grey image to the current grey image, averaged over the
   contact. Both images are high-passed first (grey minus its Gaussian blur,
   ``flow_highpass_sigma_px``): contact shading otherwise reads as several pixels of false motion,
   while the fine gel texture the flow must track survives. Three methods (``flow``):

   * ``lk`` (default since #19): sparse pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) on a
     regular grid of points inside the mask (``lucas_kanade.grid_px`` apart, coarsened to at most
     ``lucas_kanade.max_points``; the grid is fixed to the image so the same gel points are tracked
     frame after frame), each starting from the previous contact frame's shear (the change since
     then is small at 30 fps, so one pyramid level suffices; ``LucasKanadeParams``); its window is
     the mask's box grown by LK's own reach. Shear is the mean displacement of the points LK
     tracked. The reflex only needs that mean, and a few dozen points carry it: on the renderer's
     moving-contact sequence it reads the ground-truth shear with a smaller error than DIS
     (benchmarks/bench_tactile.py prints both) at a fraction of the cost (DIS has a ~0.4 ms floor per
     call even on a small window). If no point can be tracked the dense DIS mean (on the dense
     methods' window) is used for that frame.
   * ``dis``: dense DIS flow, ULTRAFAST preset at finest scale 1 (half resolution), mean inside the
     mask (the default before #19): FAST/ULTRAFAST at their preset scale 2 under-read shear by up to
     ~50 % on rendered frames, scale 1 reads 91-101 % of it.
   * ``farneback``: dense Farneback flow, mean inside the mask (the benchmark's reference).

   The flow is computed only on the mask's bounding box grown by ``flow_margin_px`` (at least
   ``_MIN_FLOW_SIDE_PX`` per side; the grey crop is filtered with enough context to equal the
   full-frame filter): the mean inside the mask then matches the full-frame flow to a few hundredths
   of a pixel (tested) at a fraction of the cost.
7. ``shear_change_px`` = |shear_t - shear_{t-1}| between consecutive frames that are both in
   contact (0 at contact onset and without contact: there is no earlier in-contact shear to compare
   with); ``slip`` when it exceeds ``slip_threshold_px``.

Cost (#19, results unchanged bit for bit on bench_tactile's sequences): every intermediate image is
written into buffers the processor allocates once (a fresh image per call costs page faults that
take about as long as the arithmetic on a 320x240 frame); LK reads the window views without copies
and its few dozen point displacements (and the grid points) are handled in plain Python (numpy's
per-call overhead dominated). Steps 1-2 run on a window only: the runs of at least k pixels above the
threshold in every k-th row of the frame (a strided view), grown by 2 (k // 2) rows, bound every
k x k square the opening keeps (``controller.tactile.lattice`` proves it), so |d|, the threshold and
the opening are computed on that window, framed by zeros, with the full-frame result (tested on frames
built to trip it). Without an opening (``morph_kernel_px = 1``) they run on the full frame and the
opening on the raw mask's box. The window's intermediates are packed contiguously at the start of the
scratch buffers: on a loaded machine the step is bound by cache misses more than by arithmetic.

``TactileProcessor`` keeps the previous shear and its scratch buffers, so it is not thread-safe: use
one per sensor/thread.
OpenCV calls release the GIL, so two processors in two threads run in parallel.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from controller.config_loader import validate_tree
from controller.tactile.config import DisPreset, FlowMethod, LucasKanadeParams, TactileConfig
from controller.tactile.lattice import ContactLattice
from controller.types import Frame, SideMetrics

if TYPE_CHECKING:
    from controller.tactile.calibration_result import SensorCalibration

FN_SCALE = 100.0
"""F_n = FN_SCALE * mean(mask * |d|) / 255: a percentage of a full-scale difference."""

_MIN_FLOW_SIDE_PX = 32  # DIS needs a few patches per side and at least two pyramid levels
_HIGHPASS_GAIN = 4.0
_KEEP_CACHE_SIZE = 4096

_DIS_PRESETS = {
    DisPreset.ULTRAFAST: cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    DisPreset.FAST: cv2.DISOPTICAL_FLOW_PRESET_FAST,
    DisPreset.MEDIUM: cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass(frozen=True, slots=True)
class ContactRegion:
    """Contact mask of one frame: the mask, its bounding box and its |d| moments."""

    mask: np.ndarray  # h x w uint8 of the box only, 255 in contact (0 everywhere outside the box)
    box: tuple[int, int, int, int]  # x, y, w, h in the image (cv2.boundingRect of the mask)
    pixels: int
    weight_sum: float  # sum of |d| over the mask
    centroid_px: tuple[float, float]  # |d|-weighted centroid (x, y), pixels


def color_difference(image: np.ndarray, baseline: np.ndarray) -> np.ndarray:
    """``|d|`` per pixel: sum over B, G, R of the absolute differences (HxW uint8, saturated).

    Two saturating uint8 adds give exactly min(|dB| + |dG| + |dR|, 255) (every partial sum is
    non-negative), ~3x faster than the float ``cv2.transform`` used before #19 (tested equal).
    """
    blue, green, red = cv2.split(cv2.absdiff(image, baseline))
    return cv2.add(cv2.add(blue, green), red)


def frame_problem(frame: Frame | None, shape: tuple[int, ...]) -> str | None:
    """Why ``frame`` cannot be processed against a baseline of ``shape``, or None if it can."""
    if frame is None:
        return "no frame"
    image = frame.image
    if not isinstance(image, np.ndarray):
        return f"frame image is {type(image).__name__}, not a numpy array"
    if image.dtype != np.uint8:
        return f"frame image dtype is {image.dtype}, expected uint8"
    if image.shape != shape:
        return f"frame image shape is {image.shape}, expected {shape}"
    return None


class TactileProcessor:
    """Turns frames of one calibrated sensor into ``SideMetrics`` (see the module docstring)."""

    def __init__(self, calibration: SensorCalibration, config: TactileConfig) -> None:
        validate_tree(config)
        self.calibration = calibration
        self.config = config
        self._baseline = np.ascontiguousarray(calibration.baseline)
        self._baseline_gray = np.ascontiguousarray(calibration.baseline_gray)
        self._shape = tuple(calibration.image_shape)
        height, width = self._shape[:2]
        self._pixels = height * width
        self._threshold = float(calibration.contact_threshold)
        self._min_pixels = max(1, math.ceil(config.min_contact_area * self._pixels))
        size = config.morph_kernel_px
        self._kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (size, size)) if size > 1 else None
        self._lattice = ContactLattice.build(self._baseline, size)
        self._flow_method = FlowMethod(config.flow)
        self._dis = None
        if self._flow_method in (FlowMethod.DIS, FlowMethod.LK):  # LK falls back to DIS (see docstring)
            self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[DisPreset(config.dis_preset)])
            if config.dis_finest_scale >= 0:
                self._dis.setFinestScale(config.dis_finest_scale)
        lk: LucasKanadeParams = config.lucas_kanade
        self._lk = lk
        # LK reads window_px // 2 around a point at every level, i.e. (window_px // 2) * 2**levels
        # pixels at full resolution on the coarsest one: that (plus a pixel) is all the context its
        # window needs; the dense methods keep flow_margin_px.
        self._flow_margin_px = ((lk.window_px // 2 + 1) * 2 ** lk.levels
                                if self._flow_method is FlowMethod.LK else config.flow_margin_px)
        self._keep: dict[int, list[int]] = {}  # grid points kept per point count (_grid_points)
        self._lk_criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, lk.iterations, lk.epsilon_px)
        self.slip_threshold_px = max(config.slip_min_change_px,
                                     config.slip_noise_factor * calibration.noise.shear_change_px.p99)
        sigma = config.flow_highpass_sigma_px
        self._highpass_radius = math.ceil(3.0 * sigma) if sigma > 0.0 else 0
        # GaussianBlur's bit-exact uint8 path costs ~5x a separable filter with the same kernel on
        # a 19-tap kernel; the results differ by at most one grey level.
        # A float32 kernel filters ~10 % faster than getGaussianKernel's float64 one (the uint8
        # results are identical on bench_tactile's sequences, tested).
        self._highpass_kernel = (cv2.getGaussianKernel(2 * self._highpass_radius + 1, sigma, cv2.CV_32F)
                                 if self._highpass_radius else None)
        self._baseline_flow = self._flow_input(self._baseline_gray)
        self._prev_shear: tuple[float, float] | None = None
        self._scratch = _Scratch.for_shape(height, width)

    @property
    def sensor(self) -> str:
        return self.calibration.sensor

    def reset(self) -> None:
        """Forget the previous shear (e.g. after a stream restart)."""
        self._prev_shear = None

    def continue_from(self, previous: SideMetrics) -> None:
        """Take ``previous`` (another processor's latest result on the same stream) as the frame
        before the next one, so its slip change is measured against it."""
        in_contact = previous.valid and previous.contact_area > 0.0
        self._prev_shear = (previous.shear_x_px, previous.shear_y_px) if in_contact else None

    def process(self, frame: Frame | None) -> SideMetrics:
        """Proxies of ``frame``; an unusable frame gives ``SideMetrics.failed`` (never raises)."""
        problem = frame_problem(frame, self._shape)
        if problem is not None:
            seq = frame.seq if frame is not None else -1
            t_s = frame.t_host_s if frame is not None else float("nan")
            return SideMetrics.failed(f"{self.sensor}: {problem}", seq, t_s)
        assert frame is not None
        try:
            return self._measure(np.ascontiguousarray(frame.image), frame)
        except cv2.error as exc:  # e.g. an exotic memory layout OpenCV refuses
            return SideMetrics.failed(f"{self.sensor}: OpenCV failed on the frame: {exc}", frame.seq,
                                      frame.t_host_s)

    def _measure(self, image: np.ndarray, frame: Frame) -> SideMetrics:
        region = self._region(image)
        if region is None:
            self._prev_shear = None
            return SideMetrics(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False, frame.seq, frame.t_host_s)
        height, width = self._shape[:2]
        fn = FN_SCALE * region.weight_sum / (255.0 * self._pixels)
        cx_px, cy_px = region.centroid_px
        cop_x = (cx_px + 0.5) * 2.0 / width - 1.0
        cop_y = (cy_px + 0.5) * 2.0 / height - 1.0
        shear_x, shear_y = self._shear(image, region.mask, region.box, region.pixels)
        if self._prev_shear is None:
            change = 0.0
        else:
            change = math.hypot(shear_x - self._prev_shear[0], shear_y - self._prev_shear[1])
        self._prev_shear = (shear_x, shear_y)
        return SideMetrics(fn, region.pixels / self._pixels, cop_x, cop_y, shear_x, shear_y, change,
                           change > self.slip_threshold_px, frame.seq, frame.t_host_s)

    def difference(self, image: np.ndarray) -> np.ndarray:
        """Per-pixel intensity difference ``|d|`` (HxW uint8) of ``image`` against the baseline."""
        return color_difference(image, self._baseline)

    def contact_region(self, image: np.ndarray) -> ContactRegion | None:
        """Contact mask and |d| moments of ``image``, or None below the minimum contact area."""
        region = self._region(image)
        return None if region is None else dataclasses.replace(region, mask=region.mask.copy())

    def _difference(self, image: np.ndarray) -> np.ndarray:
        """``difference`` into this processor's scratch buffer (valid until the next frame)."""
        scratch = self._scratch
        cv2.absdiff(image, self._baseline, dst=scratch.absdiff)
        blue, green, red = cv2.split(scratch.absdiff, scratch.channels)
        cv2.add(blue, green, dst=scratch.diff)
        return cv2.add(scratch.diff, red, dst=scratch.diff)

    def _difference_in(self, image: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """``_difference`` of ``[y0:y1, x0:x1]`` only (packed in the scratch buffers, valid until the
        next frame)."""
        scratch = self._scratch
        h, w = y1 - y0, x1 - x0
        absdiff = cv2.absdiff(image[y0:y1, x0:x1], self._baseline[y0:y1, x0:x1],
                              dst=_packed(scratch.absdiff, h, w))
        blue, green, red = cv2.split(absdiff, [_packed(c, h, w) for c in scratch.channels])
        out = _packed(scratch.diff, h, w)
        cv2.add(blue, green, dst=out)
        return cv2.add(out, red, dst=out)

    def _region(self, image: np.ndarray) -> ContactRegion | None:
        """``contact_region`` with the mask a view of the scratch buffers (valid until the next frame).

        Every intermediate image goes to a buffer allocated once: a fresh image per call costs page
        faults that, on a 320x240 frame, take about as long as the arithmetic.
        """
        if self._lattice is None:
            return self._region_full_frame(image)
        window = self._lattice.search_window(image, self._threshold)
        if window is None:  # no sample above the threshold: the opened mask is empty
            return None
        # |d| and the raw mask on the lattice's window only (it holds the whole opened mask), the raw
        # mask framed by a ring of zeros as wide as the kernel's reach (clipped at the image edge),
        # so the opening of the framed window equals the full-frame opening (controller.tactile.lattice).
        # The window's intermediates are packed (contiguous) at the start of the scratch buffers:
        # under load the step is bound by cache misses, and a packed window touches fewer lines.
        gx0, gy0, gx1, gy1 = window
        diff = self._difference_in(image, gx0, gy0, gx1, gy1)  # window coordinates
        height, width = self._shape[:2]
        reach = self._kernel.shape[0] // 2  # type: ignore[union-attr]  # a lattice implies a kernel
        rx0, ry0 = max(0, gx0 - reach), max(0, gy0 - reach)
        rx1, ry1 = min(width, gx1 + reach), min(height, gy1 + reach)
        raw = _packed(self._scratch.raw, ry1 - ry0, rx1 - rx0)
        top, left, bottom, right = gy0 - ry0, gx0 - rx0, gy1 - ry0, gx1 - rx0
        raw[:top] = 0
        raw[bottom:] = 0
        raw[top:bottom, :left] = 0
        raw[top:bottom, right:] = 0
        inner = cv2.threshold(diff, self._threshold, 255, cv2.THRESH_BINARY,
                              dst=raw[top:bottom, left:right])[1]
        if cv2.countNonZero(inner) < self._min_pixels:  # the opened mask is no larger
            return None
        return self._opened_region(diff, gx0, gy0, raw, rx0, ry0)

    def _region_full_frame(self, image: np.ndarray) -> ContactRegion | None:
        """``_region`` without a lattice: |d| and the raw mask over the whole frame."""
        scratch = self._scratch
        diff = self._difference(image)
        _, raw = cv2.threshold(diff, self._threshold, 255, cv2.THRESH_BINARY, dst=scratch.raw)
        # The opening only removes pixels, so the opened mask lies inside the raw mask's bounding
        # box: open just that box (grown by the kernel's reach, outside of which the raw mask is 0, so
        # the result equals the full-frame opening) and skip it when even the raw mask is too small.
        if cv2.countNonZero(raw) < self._min_pixels:
            return None
        x, y, w, h = cv2.boundingRect(raw)
        if self._kernel is None:
            sub_mask = raw[y:y + h, x:x + w]
            return self._weighted_region(diff[y:, x:], sub_mask, x, y, cv2.countNonZero(raw))
        height, width = self._shape[:2]
        reach = self._kernel.shape[0] // 2
        rx0, ry0 = max(0, x - reach), max(0, y - reach)
        rx1, ry1 = min(width, x + w + reach), min(height, y + h + reach)
        return self._opened_region(diff, 0, 0, raw[ry0:ry1, rx0:rx1], rx0, ry0)

    def _opened_region(self, diff: np.ndarray, diff_x: int, diff_y: int, raw: np.ndarray, raw_x: int,
                       raw_y: int) -> ContactRegion | None:
        """The region of the opening of ``raw`` (whose origin in the image is ``raw_x, raw_y``; its
        opening must equal the full-frame opening there and hold all of it), weighted by ``diff``
        (origin ``diff_x, diff_y``; valid wherever the opening is set)."""
        opened = cv2.morphologyEx(raw, cv2.MORPH_OPEN, self._kernel,
                                  dst=_packed(self._scratch.opened, *raw.shape))
        pixels = cv2.countNonZero(opened)
        if pixels < self._min_pixels:
            return None
        bx, by, w, h = cv2.boundingRect(opened)
        return self._weighted_region(diff[raw_y + by - diff_y:, raw_x + bx - diff_x:],
                                     opened[by:by + h, bx:bx + w], raw_x + bx, raw_y + by, pixels)

    def _weighted_region(self, diff: np.ndarray, sub_mask: np.ndarray, x: int, y: int,
                         pixels: int) -> ContactRegion:
        """The region of ``sub_mask`` (its box's origin in the image is ``x, y``) weighted by
        ``diff``, whose origin is that of the box."""
        h, w = sub_mask.shape
        sub_diff = diff[:h, :w]
        # The mask is 0 or 255, so |d| AND mask is |d| inside and 0 outside.
        weighted = cv2.bitwise_and(sub_diff, sub_mask, dst=_packed(self._scratch.weighted, h, w))
        moments = cv2.moments(weighted)
        m00 = moments["m00"]
        centroid = (x + moments["m10"] / m00, y + moments["m01"] / m00)
        return ContactRegion(sub_mask, (x, y, w, h), pixels, m00, centroid)

    def shear_in(self, image: np.ndarray, mask: np.ndarray,
                 box: tuple[int, int, int, int] | None = None) -> tuple[float, float]:
        """Mean flow (x, y) px from the baseline to ``image`` inside ``mask`` (HxW, 255 = inside).

        ``box`` (x, y, w, h) bounds the mask; with ``flow_roi`` the flow is computed on it grown by the
        margin, otherwise on the full frame.
        """
        if box is None:
            box = cv2.boundingRect(mask)
        x, y, w, h = box
        return self._shear(image, mask[y:y + h, x:x + w], box)

    def _shear(self, image: np.ndarray, box_mask: np.ndarray, box: tuple[int, int, int, int],
               inside: int | None = None) -> tuple[float, float]:
        """``shear_in`` with the mask given on its bounding ``box`` only (it is 0 outside); ``inside``
        is its pixel count where the caller knows it."""
        if self._flow_method is FlowMethod.LK:
            previous, current, x0, y0 = self._flow_images(image, box, self._flow_margin_px)
            tracked = self._tracked_shear(previous, current, box_mask, box, x0, y0, inside)
            if tracked is not None:
                return tracked
        # Dense flow (and LK's fallback) on the dense methods' window.
        previous, current, x0, y0 = self._flow_images(image, box, self.config.flow_margin_px)
        flow = self._flow(previous, current)
        bx, by = box[0] - x0, box[1] - y0  # the box in window coordinates
        bh, bw = box_mask.shape
        mean_x, mean_y, _, _ = cv2.mean(flow[by:by + bh, bx:bx + bw], mask=box_mask)
        return float(mean_x), float(mean_y)

    def _flow_images(self, image: np.ndarray, box: tuple[int, int, int, int],
                     margin: int) -> tuple[np.ndarray, np.ndarray, int, int]:
        """The high-passed baseline and current grey images on the flow window around ``box`` (grown
        by ``margin`` with ``flow_roi``, else the full frame), and the window's origin."""
        height, width = self._shape[:2]
        if self.config.flow_roi:
            x0, y0, x1, y1 = self._flow_window(box, width, height, margin)
        else:
            x0, y0, x1, y1 = 0, 0, width, height
        # The current crop is filtered with the filter's reach of context around it, so it equals
        # the same window of the full-frame filtered image (as the precomputed baseline is).
        # LK takes the row-strided window views as they are; DIS needs contiguous copies (_flow).
        pad = self._highpass_radius
        px0, py0 = max(0, x0 - pad), max(0, y0 - pad)
        px1, py1 = min(width, x1 + pad), min(height, y1 + pad)
        scratch = self._scratch
        gray = cv2.cvtColor(image[py0:py1, px0:px1], cv2.COLOR_BGR2GRAY,
                            dst=_packed(scratch.gray, py1 - py0, px1 - px0))
        padded = self._flow_input(gray, scratch)
        current = padded[y0 - py0:y1 - py0, x0 - px0:x1 - px0]
        return self._baseline_flow[y0:y1, x0:x1], current, x0, y0

    def _tracked_shear(self, previous: np.ndarray, current: np.ndarray, box_mask: np.ndarray,
                       box: tuple[int, int, int, int], window_x: int, window_y: int,
                       inside: int | None = None) -> tuple[float, float] | None:
        """Mean LK displacement of grid points inside ``box_mask`` (the mask on ``box``), on the
        flow window ``previous``/``current`` whose origin in the image is ``window_x, window_y``;
        None when no point could be tracked."""
        points = self._grid_points(box_mask, box[0], box[1], box[0] - window_x, box[1] - window_y,
                                   inside)
        if points is None:
            return None
        lk = self._lk
        guess, flags = None, 0
        if self._prev_shear is not None:
            # Start from the previous frame's shear: LK then only has to find the change since the
            # last frame (small at 30 fps except in a slip), so one pyramid level tracks a total
            # shear of 10 px that two levels from zero lose (bench_tactile.py --shear-scale).
            guess = points + np.array(self._prev_shear, dtype=np.float32)
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        moved, status, _ = cv2.calcOpticalFlowPyrLK(previous, current, points, guess,
                                                    winSize=(lk.window_px, lk.window_px),
                                                    maxLevel=lk.levels, criteria=self._lk_criteria,
                                                    flags=flags)
        # A few dozen points: plain Python is cheaper than numpy's per-call overhead here.
        shift = (moved - points).reshape(-1, 2)
        xs, ys = shift[:, 0].tolist(), shift[:, 1].tolist()
        if cv2.countNonZero(status) < len(xs):  # usually every point is tracked
            ok = status.reshape(-1).tolist()
            xs = [x for x, flag in zip(xs, ok, strict=True) if flag == 1]
            ys = [y for y, flag in zip(ys, ok, strict=True) if flag == 1]
            if not xs:
                return None
        # A point LK locked onto the wrong texture is off by pixels, not hundredths: drop points
        # farther than outlier_px from the median displacement before averaging.
        median_x, median_y = _median(xs), _median(ys)
        limit = lk.outlier_px
        inliers = [i for i, (dx, dy) in enumerate(zip(xs, ys, strict=True))
                   if abs(dx - median_x) <= limit and abs(dy - median_y) <= limit]
        if len(inliers) < len(xs):
            if not inliers:
                inliers = list(range(len(xs)))
            xs, ys = [xs[i] for i in inliers], [ys[i] for i in inliers]
        count = len(xs)
        # fsum is exact, so the mean does not depend on the points' order.
        return math.fsum(xs) / count, math.fsum(ys) / count

    def _grid_points(self, mask: np.ndarray, x0: int, y0: int, shift_x: int = 0,
                     shift_y: int = 0, inside: int | None = None) -> np.ndarray | None:
        """Nx1x2 float32 coordinates of the image-fixed grid points inside ``mask`` (whose origin in
        the image is ``x0, y0``), in the mask's coordinates plus ``shift_x, shift_y``; ``inside`` is
        the mask's pixel count when the caller has it."""
        lk = self._lk
        if inside is None:
            inside = cv2.countNonZero(mask)
        if inside == 0:
            return None
        step = max(lk.grid_px, math.ceil(math.sqrt(inside / lk.max_points)))
        # Grid fixed to the image (points at step/2 + k*step), so consecutive frames track the same
        # gel points whatever the window.
        off_x, off_y = (step // 2 - x0) % step, (step // 2 - y0) % step
        # A grid of at most a few hundred cells: plain Python beats numpy's per-call overhead; the
        # points come in row-major order, as np.nonzero gives them.
        base_x, base_y = off_x + shift_x, off_y + shift_y
        coords = [(col * step + base_x, row * step + base_y)
                  for row, cells in enumerate(mask[off_y::step, off_x::step].tolist())
                  for col, cell in enumerate(cells) if cell]
        count = len(coords)
        if count == 0:
            return None
        if count > lk.max_points:
            keep = self._keep.get(count)
            if keep is None:  # the same few dozen counts recur frame after frame
                keep = np.linspace(0, count - 1, lk.max_points).round().astype(np.intp).tolist()
                if len(self._keep) < _KEEP_CACHE_SIZE:
                    self._keep[count] = keep
            coords = [coords[i] for i in keep]
        return np.array(coords, dtype=np.float32).reshape(-1, 1, 2)

    def _flow_input(self, gray: np.ndarray, scratch: _Scratch | None = None) -> np.ndarray:
        """High-pass ``gray`` (texture only, amplified x4 around 128) unless disabled.

        Contact shading changes the low spatial frequencies of the image strongly; left in, it reads
        as motion (up to several pixels of false shear on rendered frames). The gel texture is fine
        grained, so subtracting a Gaussian blur keeps what the flow should track. With ``scratch`` the
        result is a view of its buffers (valid until the next frame).
        """
        if self._highpass_kernel is None:
            return gray
        kernel = self._highpass_kernel
        height, width = gray.shape
        blurred = out = None
        if scratch is not None:
            blurred, out = _packed(scratch.blurred, height, width), _packed(scratch.flow, height, width)
        # Gaussian, reflect-101 border as before
        blurred = cv2.sepFilter2D(gray, -1, kernel, kernel, dst=blurred)
        return cv2.addWeighted(gray, _HIGHPASS_GAIN, blurred, -_HIGHPASS_GAIN, 128.0, dst=out)

    def _flow_window(self, box: tuple[int, int, int, int], width: int, height: int,
                     margin: int) -> tuple[int, int, int, int]:
        x, y, w, h = box
        x0, y0, x1, y1 = x - margin, y - margin, x + w + margin, y + h + margin
        # Grow small windows symmetrically to the minimum side, then shift them inside the image.
        x0, x1 = _grow(x0, x1, min(_MIN_FLOW_SIDE_PX, width), width)
        y0, y1 = _grow(y0, y1, min(_MIN_FLOW_SIDE_PX, height), height)
        return x0, y0, x1, y1

    def _flow(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        previous, current = np.ascontiguousarray(previous), np.ascontiguousarray(current)
        if self._dis is not None:
            return self._dis.calc(previous, current, None)
        fb = self.config.farneback
        return cv2.calcOpticalFlowFarneback(previous, current, None, fb.pyr_scale, fb.levels, fb.winsize,
                                            fb.iterations, fb.poly_n, fb.poly_sigma, 0)


@dataclass(frozen=True, slots=True)
class _Scratch:
    """Per-processor image buffers, allocated once (each frame's intermediates are views of them)."""

    absdiff: np.ndarray  # HxWx3
    channels: tuple[np.ndarray, np.ndarray, np.ndarray]
    diff: np.ndarray
    raw: np.ndarray
    opened: np.ndarray
    weighted: np.ndarray
    gray: np.ndarray
    blurred: np.ndarray
    flow: np.ndarray

    @classmethod
    def for_shape(cls, height: int, width: int) -> _Scratch:
        def plane() -> np.ndarray:
            return np.zeros((height, width), dtype=np.uint8)

        return cls(np.zeros((height, width, 3), dtype=np.uint8), (plane(), plane(), plane()), plane(),
                   plane(), plane(), plane(), plane(), plane(), plane())


def _packed(buffer: np.ndarray, height: int, width: int) -> np.ndarray:
    """A contiguous ``height x width`` (x channels) view of the start of the contiguous ``buffer``."""
    if buffer.ndim == 2:
        return buffer.reshape(-1)[:height * width].reshape(height, width)
    channels = buffer.shape[2]
    return buffer.reshape(-1)[:height * width * channels].reshape(height, width, channels)


def _median(values: list[float]) -> float:
    """Median of a non-empty list (the mean of the two middle values for an even count)."""
    ordered = sorted(values)
    middle = len(ordered) // 2
    if len(ordered) % 2:
        return ordered[middle]
    return 0.5 * (ordered[middle - 1] + ordered[middle])


def _grow(lo: int, hi: int, minimum: int, limit: int) -> tuple[int, int]:
    """Interval [lo, hi) grown to at least ``minimum`` and clipped into [0, limit)."""
    if hi - lo < minimum:
        extra = minimum - (hi - lo)
        lo -= extra // 2
        hi = lo + minimum
    if lo < 0:
        hi, lo = hi - lo, 0
    if hi > limit:
        lo, hi = max(0, lo - (hi - limit)), limit
    return lo, hi
