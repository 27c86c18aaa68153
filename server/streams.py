"""Camera streams: one JPEG encoder thread per stream, the latest frame fanned out to every client.

Each ``StreamEncoder`` thread polls its frame source (the runtime's latest camera frame, never the
control loop), encodes a *new* frame once with ``cv2.imencode`` (JPEG, 640×480 by default: the
320×240 tactile images are scaled up so every view has the same size) and publishes it to a
``LatestValue``. Clients await the next version and always get the newest frame: a slow client
skips frames, it never builds a backlog or slows the encoder. Encoders work only while somebody
watches (``LatestValue.watchers``), so an idle server costs no JPEG encoding.

Two transports read the same encoded frames:

* ``/ws/video?streams=front,wrist``: JPEG over one WebSocket, each message ``u32 header length``
  (little-endian) + JSON header ``{stream, seq, t_capture_s, t_sent_wall_s, width, height}`` +
  JPEG bytes. The console uses it: one connection carries every camera (browsers allow only ~6
  HTTP/1.1 connections per origin, and five MJPEG streams would take them all).
* ``/api/streams/{name}.mjpg``: MJPEG ``multipart/x-mixed-replace`` for an ``<img>`` without JavaScript.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import cv2
import numpy as np

from controller.types import Frame

T = TypeVar("T")


class LatestValue(Generic[T]):
    """Latest-only value published from any thread and awaited by asyncio tasks.

    ``publish`` stores the value, bumps ``version`` and wakes every waiter through its own event
    loop's ``call_soon_threadsafe``; it never waits for a reader.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: T | None = None
        self._version = 0
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()
        self.watchers = 0
        """Clients currently interested (encoders skip work when zero)."""

    @property
    def version(self) -> int:
        return self._version

    def get(self) -> tuple[int, T | None]:
        with self._lock:
            return self._version, self._value

    def publish(self, value: T) -> None:
        with self._lock:
            self._value = value
            self._version += 1
            waiters = tuple(self._waiters)
        for loop, event in waiters:
            with contextlib.suppress(RuntimeError):  # that client's event loop is closed
                loop.call_soon_threadsafe(event.set)

    async def next(self, after_version: int, timeout_s: float | None = None) -> tuple[int, T | None]:
        """The value once ``version > after_version`` (or the current one after ``timeout_s``)."""
        version, value = self.get()
        if version > after_version:
            return version, value
        event = asyncio.Event()
        key = (asyncio.get_running_loop(), event)
        with self._lock:
            self._waiters.add(key)
        try:
            while True:
                version, value = self.get()
                if version > after_version:
                    return version, value
                try:
                    await asyncio.wait_for(event.wait(), timeout_s)
                except TimeoutError:
                    return self.get()
                event.clear()
        finally:
            with self._lock:
                self._waiters.discard(key)

    def watch(self) -> _Watch:
        return _Watch(self)


class _Watch:
    def __init__(self, value: LatestValue[Any]) -> None:
        self._value = value

    def __enter__(self) -> None:
        with self._value._lock:
            self._value.watchers += 1

    def __exit__(self, *exc: object) -> None:
        with self._value._lock:
            self._value.watchers -= 1


@dataclass(frozen=True, slots=True)
class EncodedFrame:
    stream: str
    seq: int
    t_capture_s: float
    """Host arrival time of the source frame (station clock)."""
    t_encoded_wall_s: float
    """``time.time()`` when the JPEG was ready (latency measurements)."""
    width: int
    height: int
    jpeg: bytes
    encode_s: float


@dataclass(frozen=True, slots=True)
class StreamConfig:
    width: int = 640
    height: int = 480
    jpeg_quality: int = 70
    poll_interval_s: float = 0.004
    """How often an encoder looks for a new source frame (bounds the added latency)."""


class StreamEncoder:
    """Thread that JPEG-encodes each new frame of one source while anyone watches."""

    def __init__(
        self,
        name: str,
        source: Callable[[], Frame | None],
        config: StreamConfig,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.name = name
        self._source = source
        self._config = config
        self._wall = wall_clock
        self.latest: LatestValue[EncodedFrame] = LatestValue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.encoded = 0
        self.errors = 0
        self.last_error: str | None = None

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"stream-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def encode(self, frame: Frame) -> EncodedFrame:
        cfg = self._config
        t0 = time.perf_counter()
        image = frame.image
        if image.shape[1] != cfg.width or image.shape[0] != cfg.height:
            image = cv2.resize(image, (cfg.width, cfg.height), interpolation=cv2.INTER_LINEAR)
        ok, buf = cv2.imencode(
            ".jpg", np.ascontiguousarray(image), [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality]
        )
        if not ok:
            raise RuntimeError(f"JPEG encoding of {self.name} failed")
        return EncodedFrame(
            self.name,
            frame.seq,
            frame.t_host_s,
            self._wall(),
            cfg.width,
            cfg.height,
            buf.tobytes(),
            time.perf_counter() - t0,
        )

    def _run(self) -> None:
        last_seq: int | None = None
        while not self._stop.is_set():
            if self.latest.watchers <= 0:
                last_seq = None
                self._stop.wait(0.05)
                continue
            try:
                frame = self._source()
                if frame is None or frame.seq == last_seq:
                    self._stop.wait(self._config.poll_interval_s)
                    continue
                last_seq = frame.seq
                self.latest.publish(self.encode(frame))
                self.encoded += 1
            except Exception as exc:  # keep streaming the other frames; show the error in /api/status
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                self._stop.wait(0.1)


class CameraStreams:
    """All stream encoders of the station."""

    def __init__(
        self,
        names: tuple[str, ...],
        source: Callable[[str], Frame | None],
        config: StreamConfig | None = None,
    ) -> None:
        self.config = config or StreamConfig()
        self.encoders = {n: StreamEncoder(n, (lambda n=n: source(n)), self.config) for n in names}

    def start(self) -> None:
        for enc in self.encoders.values():
            enc.start()

    def stop(self) -> None:
        for enc in self.encoders.values():
            enc.stop()

    def status(self) -> dict[str, Any]:
        return {
            n: {
                "encoded": e.encoded,
                "errors": e.errors,
                "last_error": e.last_error,
                "watchers": e.latest.watchers,
            }
            for n, e in self.encoders.items()
        }


def pack_ws_frame(frame: EncodedFrame, sent_wall_s: float) -> bytes:
    """One ``/ws/video`` message: u32-LE header length, JSON header, JPEG bytes."""
    import json

    header = json.dumps(
        {
            "stream": frame.stream,
            "seq": frame.seq,
            "t_capture_s": frame.t_capture_s,
            "t_encoded_wall_s": frame.t_encoded_wall_s,
            "t_sent_wall_s": sent_wall_s,
            "width": frame.width,
            "height": frame.height,
        }
    ).encode()
    return len(header).to_bytes(4, "little") + header + frame.jpeg


def unpack_ws_frame(message: bytes) -> tuple[dict[str, Any], bytes]:
    import json

    n = int.from_bytes(message[:4], "little")
    return json.loads(message[4 : 4 + n]), message[4 + n :]
