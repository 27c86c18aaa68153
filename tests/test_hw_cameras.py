"""OpenCV camera driver: a video-file source, negotiated mode, a capture that stalls, unplug."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from controller.hardware.fakes.video import StallingCapture, VideoFileCapture
from controller.hardware.interfaces import Camera, DeviceError, TactileSensor
from controller.hardware.opencv_camera import OpenCVCamera, OpenCVCameraConfig
from controller.hardware.realsense import RealSenseCamera, RealSenseCameraConfig


@pytest.fixture(scope="module")
def video_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "tactile.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
    for k in range(30):
        writer.write(np.full((240, 320, 3), 8 * k % 256, dtype=np.uint8))
    writer.release()
    return str(path)


def test_video_file_source_streams_with_growing_seq_and_real_fps(video_file):
    cam = OpenCVCamera(OpenCVCameraConfig(path=video_file, width=640, height=480, fps=30.0),
                       "tactile_left", capture_factory=lambda cfg: VideoFileCapture(cfg.path, fps=60.0))
    assert isinstance(cam, Camera) and isinstance(cam, TactileSensor)
    cam.connect()
    try:
        # what was negotiated, not what was asked
        assert cam.negotiated is not None and (cam.negotiated.width, cam.negotiated.height) == (320, 240)
        assert cam.negotiated.fps == 60.0
        first = cam.latest_frame()
        time.sleep(0.4)
        later = cam.latest_frame()
        assert first is not None and later is not None and later.seq > first.seq
        assert later.image.shape == (240, 320, 3)
        assert 30.0 < cam.measured_fps() < 75.0
    finally:
        cam.close()


def test_stalled_capture_faults_within_the_stale_horizon_and_close_never_hangs():
    stall = StallingCapture(frames_before_stall=5)
    cam = OpenCVCamera(OpenCVCameraConfig(path="fake", stale_after_s=0.1), "front_camera",
                       capture_factory=lambda cfg: stall)
    cam.connect()
    assert _wait_for_error(cam, 2.0)
    with pytest.raises(DeviceError, match="stalled"):
        cam.latest_frame()
    t0 = time.monotonic()
    cam.close()
    assert time.monotonic() - t0 < 1.5


def test_unplugged_camera_reports_failed_reads():
    class Unplugged(StallingCapture):
        def read(self):
            if self.delivered >= 3:
                return False, None
            return super().read()

    cam = OpenCVCamera(OpenCVCameraConfig(path="fake", max_failures=3), "front_camera",
                       capture_factory=lambda cfg: Unplugged(frames_before_stall=1000))
    cam.connect()
    assert _wait_for_error(cam, 2.0)
    with pytest.raises(DeviceError, match="consecutive failed reads"):
        cam.latest_frame()
    cam.close()


def test_wrong_path_names_the_by_id_directory():
    cam = OpenCVCamera(OpenCVCameraConfig(path="/dev/v4l/by-id/usb-nothing-video-index0"), "front_camera")
    with pytest.raises(DeviceError, match="does not exist"):
        cam.connect()


def test_realsense_without_the_extra_says_how_to_install():
    pytest.importorskip("pytest")
    try:
        import pyrealsense2  # noqa: F401
        pytest.skip("pyrealsense2 installed")
    except ImportError:
        pass
    with pytest.raises(DeviceError, match=r"reflex-station\[realsense\]"):
        RealSenseCamera(RealSenseCameraConfig(serial="123")).connect()


def _wait_for_error(cam: OpenCVCamera, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            cam.latest_frame()
        except DeviceError:
            return True
        time.sleep(0.01)
    return False
