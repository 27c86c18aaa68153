"""RealSense colour camera: a pipeline thread with a latest-frame buffer, like ``OpenCVCamera``.

pyrealsense2 is an optional extra (``pip install 'reflex-station[realsense]'``); without it
``connect`` raises ``DeviceError`` saying so. Not exercised by the test suite (no RealSense and no
pyrealsense2 wheel here); only the missing-library path is tested.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from controller.hardware.interfaces import DeviceError, NotConnectedError
from controller.hardware.realsense.config import RealSenseCameraConfig
from controller.types import Frame


class RealSenseCamera:
    def __init__(self, config: RealSenseCameraConfig, name: str = "wrist_camera",
                 clock: Callable[[], float] = time.monotonic) -> None:
        config.validate()
        self.config = config
        self.name = name
        self._clock = clock
        self._pipeline = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self.error: str | None = None

    @property
    def connected(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def connect(self) -> None:
        if not self.config.serial:
            raise DeviceError(self.name, "no RealSense serial configured (rs-enumerate-devices lists it)")
        try:
            import pyrealsense2 as rs
        except ImportError as exc:
            raise DeviceError(self.name, "pyrealsense2 is not installed: pip install "
                              "'reflex-station[realsense]' (or use backend 'uvc')") from exc
        cfg = self.config
        pipeline = rs.pipeline()
        rs_config = rs.config()
        rs_config.enable_device(cfg.serial)
        rs_config.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.bgr8, cfg.fps)
        try:
            pipeline.start(rs_config)
        except RuntimeError as exc:
            raise DeviceError(self.name, f"RealSense {cfg.serial}: {exc}") from exc
        self._pipeline = pipeline
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._thread = None
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            pipeline.stop()

    def latest_frame(self) -> Frame | None:
        if self._thread is None:
            raise NotConnectedError(self.name, "cannot read a frame: not connected (call connect() first)")
        with self._lock:
            frame, error = self._latest, self.error
        if error is not None:
            raise DeviceError(self.name, error)
        if frame is not None and self._clock() - frame.t_host_s > self.config.stale_after_s:
            raise DeviceError(self.name, "no new frame (camera stalled or unplugged)")
        return frame

    def _run(self) -> None:
        seq = 0
        while not self._stop.is_set():
            ok, frames = self._pipeline.try_wait_for_frames(self.config.wait_timeout_ms)
            if not ok:
                continue  # latest_frame reports staleness
            color = frames.get_color_frame()
            if not color:
                continue
            image = np.asanyarray(color.get_data()).copy()
            image.flags.writeable = False
            with self._lock:
                self._latest = Frame(image=image, seq=seq, t_host_s=self._clock())
            seq += 1
