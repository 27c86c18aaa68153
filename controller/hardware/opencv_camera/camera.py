"""An OpenCV camera with one capture thread and a latest-frame buffer (hardware.md §3.1).

The thread blocks on ``read()``; ``latest_frame`` never does. It stamps each frame with the host
monotonic arrival time and a growing sequence number. A camera that stops delivering (stalled
driver, unplugged cable, ``read()`` hanging) is reported by ``latest_frame`` raising
``DeviceError`` once its newest frame is older than ``stale_after_s``; the tactile worker turns that
into a failed metric, so the reflex faults on it within a tick. ``close`` releases the capture from
the caller's thread and never waits more than a second for a hung reader.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2

from controller.hardware.interfaces import DeviceError, NotConnectedError
from controller.hardware.opencv_camera.config import OpenCVCameraConfig
from controller.types import Frame

CaptureFactory = Callable[[OpenCVCameraConfig], Any]
"""Opens something with ``cv2.VideoCapture``'s ``isOpened/set/get/read/release``."""


@dataclass(frozen=True, slots=True)
class CameraMode:
    """What the driver actually negotiated (it may differ from what was asked)."""

    width: int
    height: int
    fps: float
    fourcc: str

    def describe(self) -> str:
        return f"{self.width}x{self.height} @ {self.fps:g} fps {self.fourcc}"


def open_v4l2(config: OpenCVCameraConfig) -> Any:
    api = cv2.CAP_V4L2 if config.backend == "v4l2" else cv2.CAP_ANY
    cap = cv2.VideoCapture(config.path, api)
    if cap.isOpened():
        # FOURCC before size and fps (Linux), as lerobot's OpenCVCamera does.
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*config.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, config.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, config.height)
        cap.set(cv2.CAP_PROP_FPS, config.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    return cap


def _fourcc_text(value: float) -> str:
    code = int(value)
    text = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))
    return text if text.isprintable() and text.strip() else "?"


class OpenCVCamera:
    """``Camera`` and ``TactileSensor`` for UVC devices."""

    def __init__(
        self,
        config: OpenCVCameraConfig,
        name: str,
        capture_factory: CaptureFactory | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        config.validate()
        self.config = config
        self.name = name
        self._factory = capture_factory or open_v4l2
        self._clock = clock
        self._cap: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._seq = 0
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
        if not cfg.path:
            raise DeviceError(self.name, "no camera path configured ([hardware.<camera>] path)")
        if self._factory is open_v4l2 and not os.path.exists(cfg.path):
            raise DeviceError(self.name, f"camera path {cfg.path} does not exist (see `ls /dev/v4l/by-id/`)")
        cap = self._factory(cfg)
        if cap is None or not cap.isOpened():
            raise DeviceError(self.name, f"cannot open camera {cfg.path} (permissions? `groups` needs video)")
        self.negotiated = CameraMode(
            int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            float(cap.get(cv2.CAP_PROP_FPS)),
            _fourcc_text(cap.get(cv2.CAP_PROP_FOURCC)),
        )
        self._cap = cap
        self.error = None
        self._latest = None
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        # Wall time, not the station clock: a paused (simulated) station clock must not hang connect.
        deadline = time.monotonic() + cfg.connect_timeout_s
        while self._latest is None and time.monotonic() < deadline and self.error is None:
            time.sleep(0.005)
        if self._latest is None:
            reason = self.error or f"no frame within {cfg.connect_timeout_s:g} s"
            self.close()
            raise DeviceError(self.name, f"camera {cfg.path}: {reason}")

    def close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        cap, self._cap = self._cap, None
        # Let the reader leave read() first: releasing a capture mid-read is unsafe in FFmpeg/V4L2.
        if thread is not None and thread is not threading.current_thread():
            thread.join(1.0)
        if cap is not None:
            with contextlib.suppress(Exception):
                cap.release()  # a reader still stuck in read() (hung driver) is unblocked by this
        if thread is not None and thread.is_alive():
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
        """Arrival rate over the last (up to 64) frames."""
        with self._lock:
            times = list(self._arrivals)
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            cap = self._cap
            if cap is None:
                return
            try:
                ok, image = cap.read()
            except Exception as exc:  # a driver error: report it, stop reading
                ok, image = False, None
                failures = self.config.max_failures
                self.error = f"read failed: {type(exc).__name__}: {exc}"
            if self._stop.is_set():
                return
            if not ok or image is None:
                failures += 1
                if failures >= self.config.max_failures:
                    with self._lock:
                        self.error = self.error or f"{failures} consecutive failed reads (unplugged?)"
                    return
                time.sleep(0.005)
                continue
            failures = 0
            now = self._clock()
            with self._lock:
                image.flags.writeable = False
                self._latest = Frame(image=image, seq=self._seq, t_host_s=now)
                self._seq += 1
                self._arrivals.append(now)
