"""Configuration of an OpenCV (V4L2) camera."""

from __future__ import annotations

from dataclasses import dataclass

from controller.config_loader import require


@dataclass(frozen=True, slots=True)
class OpenCVCameraConfig:
    """``path``: a stable device path (``/dev/v4l/by-id/usb-…-video-index0``; ``/dev/videoN``
    numbers change with plug order) or a video file; ``fourcc`` MJPG (needed for 30 fps at VGA on
    USB2, hardware.md §3.1), set before size and fps; ``stale_after_s``: no new frame for this long
    is a device fault (a stalled or unplugged camera); ``max_failures`` consecutive failed reads
    before the camera counts as lost (lerobot tolerates 10); ``connect_timeout_s`` for the first frame.

    Defaults: 640×480 at 30 fps (the front camera); the MC-Tac tactile sensors stream 320×240.
    """

    path: str = ""
    width: int = 640
    height: int = 480
    fps: float = 30.0
    fourcc: str = "MJPG"
    backend: str = "v4l2"
    stale_after_s: float = 0.5
    max_failures: int = 10
    connect_timeout_s: float = 3.0

    def validate(self) -> None:
        # ``path`` is checked where the camera is selected (an unused camera needs none).
        require(16 <= self.width <= 7680 and 16 <= self.height <= 4320, "width", "16..7680 x 16..4320")
        require(1.0 <= self.fps <= 240.0, "fps", "must be 1..240")
        require(len(self.fourcc) == 4, "fourcc", "must be four characters (MJPG, YUYV)")
        require(self.backend in ("v4l2", "any"), "backend", "must be v4l2 or any")
        require(0.05 <= self.stale_after_s <= 10.0, "stale_after_s", "must be 0.05..10 s")
        require(1 <= self.max_failures <= 1000, "max_failures", "must be 1..1000")
        require(0.1 <= self.connect_timeout_s <= 30.0, "connect_timeout_s", "must be 0.1..30 s")


@dataclass(frozen=True, slots=True)
class TactileCameraConfig(OpenCVCameraConfig):
    """A vision-based tactile sensor as a UVC camera: QVGA at 30 fps (MC-Tac / DIGIT class,
    hardware.md §3.2), the size the tactile pipeline is tuned for."""

    width: int = 320
    height: int = 240
