"""Baseline, contact threshold and noise statistics of one tactile sensor from non-contact frames.

Calibration runs once per sensor before streaming (paper, App. "Implementation Notes"): the sensor
must see ``config.calibration_frames`` frames without contact. Steps:

1. Check the frames: enough of them, none missing, uint8 HxWx3 of one shape, strictly increasing
   ``seq`` (a repeated frame would understate the noise).
2. Screen for a touch with a robust (per-pixel median) baseline: a frame with more than
   ``touch_max_area`` of its pixels far above the noise (``max(touch_min_level, touch_noise_factor *
   median |d|)``, after a small opening) shows a touch, or an unstable image (exposure/light jump).
3. Baseline = per-pixel mean of the frames (lower noise than the median once no touch is present).
4. Contact threshold = ``max(threshold_floor, threshold_margin * P)``, ``P`` the
   ``contact_percentile`` of ``|d|`` (frame vs baseline) over every calibration pixel.
5. Plausibility: a camera whose frames do not change (mean ``|d|`` < ``min_noise_level``) is frozen;
   a featureless baseline (spatial std < ``min_image_contrast``) is a dead or covered camera; a
   threshold above ``max_contact_threshold`` means the noise drowns contact.
6. Noise statistics of every proxy: the per-frame pipeline (``TactileProcessor``) is run over the
   calibration frames against the new baseline. Shear is measured inside a central probe ellipse of
   ``noise_probe_area`` instead of the (empty) contact mask, so the slip threshold reflects the flow
   noise of a typical contact region; its p99 above ``max_shear_noise_px`` is refused too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from controller.config_loader import validate_tree
from controller.tactile.calibration_result import SensorCalibration
from controller.tactile.config import TactileConfig
from controller.tactile.metrics import TactileProcessor, color_difference
from controller.types import Frame, NoiseStats, SensorNoise


class CalibrationError(ValueError):
    """Calibration of one sensor was refused; the message says what is wrong and for which sensor."""

    def __init__(self, sensor: str, reason: str) -> None:
        super().__init__(f"tactile calibration of sensor {sensor!r} failed: {reason}")
        self.sensor = sensor
        self.reason = reason


def noise_stats(values: Sequence[float] | np.ndarray) -> NoiseStats:
    """Mean, standard deviation and 99th percentile of a proxy's non-contact samples."""
    data = np.asarray(values, dtype=np.float64)
    return NoiseStats(float(data.mean()), float(data.std()), float(np.percentile(data, 99.0)))


def calibrate(frames: Sequence[Frame | None], config: TactileConfig, sensor: str) -> SensorCalibration:
    """Calibrate ``sensor`` from non-contact ``frames``; raises ``CalibrationError`` when refused."""
    validate_tree(config)
    images = _checked_images(frames, config, sensor)
    stack = np.stack(images)  # N x H x W x 3 uint8
    shape = images[0].shape

    _screen_for_touch(stack, config, sensor)

    baseline = np.clip(np.rint(stack.mean(axis=0, dtype=np.float64)), 0, 255).astype(np.uint8)
    baseline_gray = cv2.cvtColor(baseline, cv2.COLOR_BGR2GRAY)
    diffs = np.stack([color_difference(image, baseline) for image in images])
    noise_level = float(diffs.mean())
    if noise_level < config.min_noise_level or not np.any(stack != stack[0]):
        raise CalibrationError(sensor, f"the camera looks frozen: the {len(images)} frames are (nearly) "
                               f"identical (mean |d| {noise_level:.3f} < {config.min_noise_level} levels)")
    contrast = float(baseline_gray.std())
    if contrast < config.min_image_contrast:
        raise CalibrationError(sensor, f"the camera looks dead or covered: the baseline is featureless "
                               f"(spatial std {contrast:.2f} < {config.min_image_contrast} levels)")
    percentile = float(np.percentile(diffs, config.contact_percentile))
    threshold = max(config.threshold_floor, config.threshold_margin * percentile)
    if threshold > config.max_contact_threshold:
        raise CalibrationError(sensor, f"the image is too noisy: contact threshold {threshold:.1f} "
                               f"(p{config.contact_percentile:g} of |d| = {percentile:.1f}) exceeds "
                               f"{config.max_contact_threshold} levels")

    # The proxies' noise is measured by running the pipeline itself against the new baseline, which
    # needs a calibration object first: build it with zero noise, then the real one from the result.
    zero_noise = SensorNoise(*(NoiseStats(0.0, 0.0, 0.0) for _ in range(5)), contact_threshold=threshold)
    draft = SensorCalibration(sensor, _frozen(baseline), _frozen(baseline_gray), threshold, zero_noise,
                              shape, noise_level, len(images))
    noise = _proxy_noise(draft, images, config)
    if noise.shear_mag_px.p99 > config.max_shear_noise_px:
        raise CalibrationError(sensor, f"the image is too noisy for shear: flow noise p99 "
                               f"{noise.shear_mag_px.p99:.2f} px exceeds {config.max_shear_noise_px} px")
    return SensorCalibration(sensor, draft.baseline, draft.baseline_gray, threshold, noise, shape,
                             noise_level, len(images))


def _checked_images(frames: Sequence[Frame | None], config: TactileConfig, sensor: str) -> list[np.ndarray]:
    needed = config.calibration_frames
    if len(frames) < needed:
        raise CalibrationError(sensor, f"missing frames: got {len(frames)}, need {needed}")
    images: list[np.ndarray] = []
    previous_seq: int | None = None
    for index, frame in enumerate(frames):
        where = f"calibration frame {index}"
        if frame is None:
            raise CalibrationError(sensor, f"missing frames: {where} is None")
        image = frame.image
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 \
                or image.shape[2] != 3:
            got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
            raise CalibrationError(sensor, f"{where} is not an HxWx3 uint8 BGR image (got {got})")
        if image.shape[0] < 16 or image.shape[1] < 16:
            raise CalibrationError(sensor, f"{where} is too small ({image.shape})")
        if images and image.shape != images[0].shape:
            raise CalibrationError(sensor, f"{where} has shape {image.shape}, frame 0 had {images[0].shape}")
        if previous_seq is not None and frame.seq <= previous_seq:
            raise CalibrationError(sensor, f"{where} has seq {frame.seq} after seq {previous_seq}: "
                                   "frames repeated or out of order")
        previous_seq = frame.seq
        images.append(image)
    return images


def _screen_for_touch(stack: np.ndarray, config: TactileConfig, sensor: str) -> None:
    """Refuse frames whose difference to the per-pixel median shows a large region above the noise."""
    median = np.median(stack, axis=0).astype(np.uint8)
    diffs = [color_difference(image, median) for image in stack]
    typical = float(np.median(np.stack(diffs)))
    level = max(config.touch_min_level, config.touch_noise_factor * typical)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
    pixels = diffs[0].size
    worst_index, worst_fraction = -1, 0.0
    for index, diff in enumerate(diffs):
        _, mask = cv2.threshold(diff, level, 255, cv2.THRESH_BINARY)
        fraction = cv2.countNonZero(cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)) / pixels
        if fraction > worst_fraction:
            worst_index, worst_fraction = index, fraction
    if worst_fraction > config.touch_max_area:
        raise CalibrationError(sensor, f"calibration frame {worst_index} differs from the baseline over "
                               f"{100 * worst_fraction:.2f} % of the image (by more than {level:.1f} "
                               f"levels): the gel was touched or the image is unstable; keep the sensor "
                               "free of contact during calibration")


def _proxy_noise(calibration: SensorCalibration, images: Sequence[np.ndarray],
                 config: TactileConfig) -> SensorNoise:
    processor = TactileProcessor(calibration, config)
    probe = _probe_mask(calibration.image_shape[:2], config.noise_probe_area)
    probe_box = cv2.boundingRect(probe)
    fn, area, cop, shear_mag, shear_change = [], [], [], [], []
    previous: tuple[float, float] | None = None
    for seq, image in enumerate(images):
        metrics = processor.process(Frame(image, seq, 0.0))
        fn.append(metrics.fn)
        area.append(metrics.contact_area)
        cop.append(math.hypot(metrics.cop_x, metrics.cop_y))
        shear = processor.shear_in(image, probe, probe_box)
        shear_mag.append(math.hypot(*shear))
        if previous is not None:
            shear_change.append(math.hypot(shear[0] - previous[0], shear[1] - previous[1]))
        previous = shear
    return SensorNoise(noise_stats(fn), noise_stats(area), noise_stats(cop), noise_stats(shear_mag),
                       noise_stats(shear_change), contact_threshold=calibration.contact_threshold)


def _probe_mask(shape: tuple[int, int], area: float) -> np.ndarray:
    """Centred ellipse with the image's aspect covering ``area`` of the image (255 inside)."""
    height, width = shape
    scale = math.sqrt(4.0 * area / math.pi)  # normalized semi-axis of both axes
    mask = np.zeros((height, width), dtype=np.uint8)
    axes = (max(1, round(scale * width / 2.0)), max(1, round(scale * height / 2.0)))
    cv2.ellipse(mask, (width // 2, height // 2), axes, 0.0, 0.0, 360.0, 255, thickness=-1)
    return mask


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.flags.writeable = False
    return array
