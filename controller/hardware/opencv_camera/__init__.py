"""UVC cameras (front camera, MC-Tac tactile sensors) through OpenCV, by stable path."""

from controller.hardware.opencv_camera.camera import CameraMode, OpenCVCamera
from controller.hardware.opencv_camera.config import OpenCVCameraConfig

__all__ = ["CameraMode", "OpenCVCamera", "OpenCVCameraConfig"]
