"""Configuration of a RealSense colour stream."""

from __future__ import annotations

from dataclasses import dataclass

from controller.config_loader import require


@dataclass(frozen=True, slots=True)
class RealSenseCameraConfig:
    """``serial``: the camera's serial number (stable, hardware.md §3.1); colour stream size/fps.
    ``wait_timeout_ms`` bounds one ``wait_for_frames``; ``max_failures`` consecutive timeouts latch
    an error (staleness after ``stale_after_s`` is reported before that); ``connect_timeout_s`` for
    the first frame."""

    serial: str = ""
    width: int = 640
    height: int = 480
    fps: int = 30
    stale_after_s: float = 0.5
    wait_timeout_ms: int = 1000
    max_failures: int = 5
    connect_timeout_s: float = 3.0

    def validate(self) -> None:
        require(self.fps in (6, 15, 30, 60, 90), "fps", "must be a RealSense colour rate (6/15/30/60/90)")
        require(0.05 <= self.stale_after_s <= 10.0, "stale_after_s", "must be 0.05..10 s")
        require(50 <= self.wait_timeout_ms <= 10000, "wait_timeout_ms", "must be 50..10000 ms")
        require(1 <= self.max_failures <= 1000, "max_failures", "must be 1..1000")
        require(0.1 <= self.connect_timeout_s <= 30.0, "connect_timeout_s", "must be 0.1..30 s")
