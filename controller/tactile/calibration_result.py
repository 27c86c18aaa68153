"""``SensorCalibration``: what one sensor's calibration produced and ``TactileProcessor`` compares against.

Its own module so that ``metrics`` (which uses it) and ``calibration`` (which makes it, using
``metrics``) do not import each other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.types import SensorNoise


@dataclass(frozen=True, slots=True, eq=False)  # numpy fields: compare explicitly, not with ==
class SensorCalibration:
    """Result of calibrating one sensor: what ``TactileProcessor`` compares frames against.

    ``baseline`` HxWx3 uint8 BGR mean of the calibration frames, ``baseline_gray`` its grey image (for
    optical flow); ``contact_threshold`` in grey levels of ``|d|``; ``noise`` the non-contact noise of
    every proxy (``noise.contact_threshold`` repeats the threshold); ``image_noise_level`` the mean
    ``|d|`` of the calibration frames (grey levels); ``frames_used`` how many frames were averaged.
    """

    sensor: str
    baseline: np.ndarray
    baseline_gray: np.ndarray
    contact_threshold: float
    noise: SensorNoise
    image_shape: tuple[int, int, int]
    image_noise_level: float = 0.0
    frames_used: int = 0
