"""Camera test doubles: a video file played at its own fps, and a capture that stalls."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np


class VideoFileCapture:
    """``cv2.VideoCapture`` on a file, paced at ``fps`` (a file reads as fast as it decodes, a
    camera delivers one frame per period) and looping at the end. Reports the file's size and fps
    as the negotiated mode."""

    def __init__(self, path: str, fps: float | None = None, loop: bool = True) -> None:
        self._cap = cv2.VideoCapture(path)
        self.fps = fps or self._cap.get(cv2.CAP_PROP_FPS) or 30.0
        self.loop = loop
        self._next = time.monotonic()

    def isOpened(self) -> bool:
        return self._cap.isOpened()

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_FPS:
            return float(self.fps)
        if prop == cv2.CAP_PROP_FOURCC:
            return float(cv2.VideoWriter_fourcc(*"MJPG"))
        return self._cap.get(prop)

    def set(self, prop: int, value: float) -> bool:
        return False  # a file's mode cannot be changed, like a camera that ignores a request

    def read(self) -> tuple[bool, np.ndarray | None]:
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._next = max(self._next + 1.0 / self.fps, time.monotonic() - 1.0 / self.fps)
        ok, image = self._cap.read()
        if not ok and self.loop:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = self._cap.read()
        return ok, image

    def release(self) -> None:
        self._cap.release()


class StallingCapture:
    """Delivers ``frames_before_stall`` synthetic frames at ``fps``, then blocks in ``read()``
    (a hung UVC driver) until ``release()`` or ``resume()``."""

    def __init__(self, frames_before_stall: int, fps: float = 30.0, shape=(240, 320, 3)) -> None:
        self.frames_before_stall = frames_before_stall
        self.fps = fps
        self.shape = shape
        self.delivered = 0
        self._released = threading.Event()
        self._resumed = threading.Event()

    def isOpened(self) -> bool:
        return not self._released.is_set()

    def get(self, prop: int) -> float:
        props = {cv2.CAP_PROP_FRAME_WIDTH: self.shape[1], cv2.CAP_PROP_FRAME_HEIGHT: self.shape[0],
                 cv2.CAP_PROP_FPS: self.fps, cv2.CAP_PROP_FOURCC: cv2.VideoWriter_fourcc(*"MJPG")}
        return float(props.get(prop, 0.0))

    def set(self, prop: int, value: float) -> bool:
        return True

    def resume(self) -> None:
        self._resumed.set()

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.delivered >= self.frames_before_stall and not self._resumed.is_set():
            while not (self._released.is_set() or self._resumed.is_set()):
                self._released.wait(0.05)
            if self._released.is_set():
                return False, None
        time.sleep(1.0 / self.fps)
        self.delivered += 1
        image = np.full(self.shape, self.delivered % 256, dtype=np.uint8)
        return True, image

    def release(self) -> None:
        self._released.set()
