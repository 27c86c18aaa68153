"""Intel RealSense wrist camera through pyrealsense2 (optional extra ``realsense``)."""

from controller.hardware.realsense.camera import RealSenseCamera
from controller.hardware.realsense.config import RealSenseCameraConfig

__all__ = ["RealSenseCamera", "RealSenseCameraConfig"]
