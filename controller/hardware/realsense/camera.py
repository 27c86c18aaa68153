"""RealSense colour camera: a pipeline thread with a latest-frame buffer, like ``OpenCVCamera``.

pyrealsense2 is an optional extra (``pip install 'reflex-station[realsense]'``); without it
``connect`` raises ``DeviceError`` saying so. The calls are the ones lerobot's RealSense camera
makes (hardware.md §3.1): ``config.enable_device(serial)``, ``enable_stream(color, w, h, bgr8,
fps)``, ``pipeline.start`` and a thread on ``wait_for_frames(timeout_ms)``, which raises
``RuntimeError`` when no frameset arrives in time.

Negotiation: the exact request first; when librealsense cannot resolve it (``Couldn't resolve
requests``: e.g. a USB 2 link without that rate) the same size at any rate, and ``negotiated``
reports what the pipeline profile says was granted. Faults: a frame older than ``stale_after_s``
makes ``latest_frame`` raise (a stall); a timeout while the serial has left
``rs.context().query_devices()`` latches "unplugged" at once; ``max_failures`` consecutive timeouts
latch an error. Tested against a fake ``pyrealsense2`` (``controller.hardware.fakes.realsense``).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from controller.hardware.interfaces import DeviceError, NotConnectedError
from controller.hardware.opencv_camera.camera import CameraMode
from controller.hardware.realsense.config import RealSenseCameraConfig
from controller.types import Frame


class RealSenseCamera:
    def __init__(self, config: RealSenseCameraConfig, name: str = "wrist_camera",
                 clock: Callable[[], float] = time.monotonic) -> None:
        config.validate()
        self.config = config
        self.name = name
        self._clock = clock
        self._rs: Any = None
        self._pipeline: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._arrivals: deque[float] = deque(maxlen=64)
        self.error: str | None = None
        self.negotiated: CameraMode | None = None

    @property
    def connected(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def connect(self) -> None:
        if self.connected:
            return
        cfg = self.config
        if not cfg.serial:
            raise DeviceError(self.name, "no RealSense serial configured (rs-enumerate-devices lists it)")
        try:
            import pyrealsense2 as rs
        except ImportError as exc:
            raise DeviceError(self.name, "pyrealsense2 is not installed: pip install "
                              "'reflex-station[realsense]' (or use backend 'uvc')") from exc
        self._rs = rs
        pipeline, profile = self._start(rs)
        video = profile.get_stream(rs.stream.color).as_video_stream_profile()
        self.negotiated = CameraMode(int(video.width()), int(video.height()), float(video.fps()),
                                     str(getattr(video.format(), "name", video.format())).split(".")[-1])
        self._pipeline = pipeline
        self.error = None
        self._latest = None
        self._arrivals.clear()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        # Wall time, not the station clock: a paused (simulated) station clock must not hang connect.
        deadline = time.monotonic() + cfg.connect_timeout_s
        while self._latest is None and self.error is None and time.monotonic() < deadline:
            time.sleep(0.005)
        if self._latest is None:
            reason = self.error or f"no frame within {cfg.connect_timeout_s:g} s"
            self.close()
            raise DeviceError(self.name, f"RealSense {cfg.serial}: {reason}")

    def _start(self, rs: Any) -> tuple[Any, Any]:
        cfg = self.config
        last: RuntimeError | None = None
        for fps in (cfg.fps, 0):  # 0: any rate at the requested size
            pipeline = rs.pipeline()
            rs_config = rs.config()
            rs_config.enable_device(cfg.serial)
            rs_config.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.bgr8, fps)
            try:
                return pipeline, pipeline.start(rs_config)
            except RuntimeError as exc:
                last = exc
                if "resolve" not in str(exc):
                    break
        if last is not None and "No device" in str(last):
            raise DeviceError(self.name, f"RealSense {cfg.serial} not found ({last}); "
                              "rs-enumerate-devices lists the connected serials") from last
        raise DeviceError(self.name, f"RealSense {cfg.serial}: {cfg.width}x{cfg.height} BGR8 "
                          f"not available ({last})") from last

    def close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            with contextlib.suppress(RuntimeError):  # stop() on a vanished device may raise
                pipeline.stop()  # also ends a wait_for_frames in progress
        if thread is not None and thread is not threading.current_thread():
            thread.join(1.0)

    def latest_frame(self) -> Frame | None:
        if self._thread is None:
            raise NotConnectedError(self.name, "cannot read a frame: not connected (call connect() first)")
        with self._lock:
            frame, error = self._latest, self.error
        if error is not None:
            raise DeviceError(self.name, error)
        if frame is not None:
            age = self._clock() - frame.t_host_s
            if age > self.config.stale_after_s:
                raise DeviceError(
                    self.name, f"no new frame for {age * 1e3:.0f} ms (camera stalled or unplugged)"
                )
        return frame

    def measured_fps(self) -> float:
        with self._lock:
            times = list(self._arrivals)
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def _present(self) -> bool:
        try:
            devices = self._rs.context().query_devices()
            return any(d.get_info(self._rs.camera_info.serial_number) == self.config.serial for d in devices)
        except RuntimeError:
            return False

    def _latch(self, reason: str) -> None:
        with self._lock:
            self.error = self.error or reason

    def _run(self) -> None:
        seq, failures = 0, 0
        pipeline = self._pipeline
        while not self._stop.is_set():
            try:
                frames = pipeline.wait_for_frames(self.config.wait_timeout_ms)
            except RuntimeError as exc:
                if self._stop.is_set():
                    return
                if not self._present():
                    self._latch(f"RealSense {self.config.serial} unplugged "
                                f"(gone from the device list: {exc})")
                    return
                failures += 1
                if failures >= self.config.max_failures:
                    self._latch(f"{failures} consecutive frame timeouts ({exc})")
                    return
                continue  # latest_frame reports the staleness meanwhile
            failures = 0
            color = frames.get_color_frame()
            if not color:
                continue
            image = np.asanyarray(color.get_data()).copy()
            image.flags.writeable = False
            now = self._clock()
            with self._lock:
                self._latest = Frame(image=image, seq=seq, t_host_s=now)
                self._arrivals.append(now)
            seq += 1
