"""The tactile pipeline as it was before issue #19, kept as the in-run baseline of bench_tactile.

Before #19 the deployed pipeline computed ``|d|`` with a float ``cv2.transform``, high-passed the
flow images with ``cv2.GaussianBlur`` (OpenCV's bit-exact uint8 path) and measured shear as the mean
dense DIS flow inside the mask. ``BeforeTactileProcessor`` is today's ``TactileProcessor`` with exactly
those three pieces put back (on today's contact-region and flow-window code, scratch buffers
included), so a benchmark can time the old and the new implementation in the same
run (this machine's speed varies several-fold from one day to the next; only in-run ratios compare).
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from controller.tactile import FlowMethod, SensorCalibration, TactileConfig, TactileProcessor

_CHANNEL_SUM = np.ones((1, 3), dtype=np.float32)


class BeforeTactileProcessor(TactileProcessor):
    """``TactileProcessor`` with the pre-#19 colour difference, high-pass filter and DIS flow."""

    def __init__(self, calibration: SensorCalibration, config: TactileConfig) -> None:
        super().__init__(calibration, replace(config, flow=FlowMethod.DIS))

    def difference(self, image: np.ndarray) -> np.ndarray:
        return cv2.transform(cv2.absdiff(image, self._baseline), _CHANNEL_SUM)

    def _difference(self, image: np.ndarray) -> np.ndarray:
        return self.difference(image)

    def _flow_input(self, gray: np.ndarray, scratch: object = None) -> np.ndarray:
        if self._highpass_radius == 0:
            return gray
        size = 2 * self._highpass_radius + 1
        blurred = cv2.GaussianBlur(gray, (size, size), self.config.flow_highpass_sigma_px)
        return cv2.addWeighted(gray, 4.0, blurred, -4.0, 128.0)
