"""A fake ``pyrealsense2`` module: the part of its API the RealSense driver uses, with a camera behind it.

Shaped after librealsense's Python bindings (checked against the librealsense ``rs_pipeline.h`` docs
and public uses of pyrealsense2; see ``tests/test_hw_realsense.py``):

- ``rs.pipeline()``, ``rs.config()`` with ``enable_device(serial)`` and
  ``enable_stream(stream, width, height, format, framerate)``; 0 means "any" for size and rate;
- ``pipeline.start(config)`` returns a ``pipeline_profile``; a request no mode satisfies raises
  ``RuntimeError("Couldn't resolve requests")``, an absent serial ``RuntimeError("No device
  connected")``; ``profile.get_stream(rs.stream.color).as_video_stream_profile()`` has
  ``width() height() fps() format()``;
- ``pipeline.wait_for_frames(timeout_ms=15000)`` (``RS2_DEFAULT_TIMEOUT``) blocks for the next
  frameset and raises ``RuntimeError("Frame didn't arrive within <timeout_ms>")`` when none comes;
  ``frames.get_color_frame()`` is falsy when the set has no colour frame; ``get_data()`` exposes
  the pixels through the buffer protocol (``np.asanyarray``), plus ``get_frame_number()``;
- ``rs.context().query_devices()`` lists devices; ``dev.get_info(rs.camera_info.serial_number)``.

``FakeRealSenseCamera`` is the device: its modes, ``stalled`` (frames stop, the device stays
enumerated) and ``unplugged`` (frames stop and the device leaves ``query_devices``).
"""

from __future__ import annotations

import enum
import threading
import time
import types

import numpy as np


class stream(enum.Enum):
    color = 2
    depth = 1


class format(enum.Enum):  # pyrealsense2 names it so (shadows the builtin here only)
    z16 = 1
    rgb8 = 5
    bgr8 = 6


class camera_info(enum.Enum):
    name = 0
    serial_number = 1


class FakeRealSenseCamera:
    """One camera: ``modes`` are (width, height, format, fps) colour profiles it offers."""

    def __init__(self, serial: str = "123456789012",
                 modes: tuple[tuple[int, int, format, int], ...] = (
                     (640, 480, format.bgr8, 30), (640, 480, format.bgr8, 15),
                     (1280, 720, format.bgr8, 15), (640, 480, format.rgb8, 30))) -> None:
        self.serial = serial
        self.modes = modes
        self.stalled = False
        self.unplugged = False
        self.started = 0
        self.stopped = 0

    def module(self) -> types.ModuleType:
        """A ``pyrealsense2`` module bound to this camera (put it in ``sys.modules``)."""
        cam = self
        mod = types.ModuleType("pyrealsense2")
        mod.stream = stream
        mod.format = format
        mod.camera_info = camera_info

        class device:
            def get_info(self, info: camera_info) -> str:
                if info is camera_info.serial_number:
                    return cam.serial
                return "Intel RealSense D405 (fake)"

        class context:
            def query_devices(self) -> list[device]:
                return [] if cam.unplugged else [device()]

        class config:
            def __init__(self) -> None:
                self.serial: str | None = None
                self.requests: list[tuple[stream, int, int, format, int]] = []

            def enable_device(self, serial: str) -> None:
                self.serial = serial

            def enable_stream(self, stream_type: stream, width: int = 0, height: int = 0,
                              fmt: format = format.rgb8, framerate: int = 0) -> None:
                self.requests.append((stream_type, width, height, fmt, framerate))

        class video_stream_profile:
            def __init__(self, mode: tuple[int, int, format, int]) -> None:
                self._mode = mode

            def width(self) -> int:
                return self._mode[0]

            def height(self) -> int:
                return self._mode[1]

            def format(self) -> format:
                return self._mode[2]

            def fps(self) -> int:
                return self._mode[3]

            def as_video_stream_profile(self) -> video_stream_profile:
                return self

        class pipeline_profile:
            def __init__(self, mode: tuple[int, int, format, int]) -> None:
                self._mode = mode

            def get_stream(self, stream_type: stream) -> video_stream_profile:
                if stream_type is not stream.color:
                    raise RuntimeError("Profile does not contain the requested stream")
                return video_stream_profile(self._mode)

        class video_frame:
            def __init__(self, image: np.ndarray | None, number: int) -> None:
                self._image, self._number = image, number

            def __bool__(self) -> bool:
                return self._image is not None

            def get_data(self) -> memoryview:
                return memoryview(self._image)

            def get_frame_number(self) -> int:
                return self._number

        class composite_frame:
            def __init__(self, color: video_frame) -> None:
                self._color = color

            def get_color_frame(self) -> video_frame:
                return self._color

        class pipeline:
            def __init__(self) -> None:
                self._mode: tuple[int, int, format, int] | None = None
                self._next_t = 0.0
                self._number = 0
                self._stopped = threading.Event()

            def start(self, cfg: config) -> pipeline_profile:
                if cam.unplugged or (cfg.serial is not None and cfg.serial != cam.serial):
                    raise RuntimeError("No device connected")
                colour = [r for r in cfg.requests if r[0] is stream.color]
                want = colour[-1] if colour else (stream.color, 0, 0, format.rgb8, 0)
                for mode in cam.modes:
                    w, h, f, fps = mode
                    if ((want[1] in (0, w)) and (want[2] in (0, h)) and want[3] is f
                            and (want[4] in (0, fps))):
                        self._mode = mode
                        break
                else:
                    raise RuntimeError("Couldn't resolve requests")
                cam.started += 1
                self._next_t = time.monotonic()
                return pipeline_profile(self._mode)

            def wait_for_frames(self, timeout_ms: int = 15000) -> composite_frame:
                mode = self._mode
                if mode is None:
                    raise RuntimeError("wait_for_frames cannot be called before start()")
                deadline = time.monotonic() + timeout_ms / 1000.0
                while cam.stalled or cam.unplugged:
                    if self._stopped.wait(min(0.01, max(0.0, deadline - time.monotonic()))):
                        raise RuntimeError("wait_for_frames cannot be called before start()")
                    if time.monotonic() >= deadline:
                        raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
                w, h, _, fps = mode
                delay = self._next_t - time.monotonic()
                if delay > 0:
                    self._stopped.wait(delay)
                self._next_t = max(self._next_t + 1.0 / fps, time.monotonic() - 1.0 / fps)
                self._number += 1
                image = np.full((h, w, 3), self._number % 256, dtype=np.uint8)
                return composite_frame(video_frame(image, self._number))

            def stop(self) -> None:
                if self._mode is None:
                    raise RuntimeError("stop() cannot be called before start()")
                self._mode = None
                self._stopped.set()
                cam.stopped += 1

        mod.pipeline = pipeline
        mod.config = config
        mod.context = context
        mod.pipeline_profile = pipeline_profile
        mod.video_stream_profile = video_stream_profile
        return mod
