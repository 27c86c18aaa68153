"""Vision-based tactile processing: calibration, per-frame proxies, concurrent acquisition."""

from controller.tactile.acquisition import (
    DualTactilePipeline,
    DualTactileProcessor,
    FrameSource,
    SensorWorker,
    calibrate_from_source,
)
from controller.tactile.calibration import CalibrationError, SensorCalibration, calibrate, noise_stats
from controller.tactile.config import DisPreset, FarnebackParams, FlowMethod, LucasKanadeParams, TactileConfig
from controller.tactile.metrics import FN_SCALE, TactileProcessor, color_difference

__all__ = [
    "FN_SCALE",
    "CalibrationError",
    "DisPreset",
    "DualTactilePipeline",
    "DualTactileProcessor",
    "FarnebackParams",
    "FlowMethod",
    "FrameSource",
    "LucasKanadeParams",
    "SensorCalibration",
    "SensorWorker",
    "TactileConfig",
    "TactileProcessor",
    "calibrate",
    "calibrate_from_source",
    "color_difference",
    "noise_stats",
]
