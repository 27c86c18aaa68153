"""Video streams with PyAV: one background encoder thread per camera, remux, probe and decode.

While recording, each ``StreamEncoder`` owns a bounded queue and a thread that encodes frames into a
*fragmented* MP4 in the episode's staging directory (``empty_moov`` + a fragment per keyframe), so a
killed recorder leaves a file that is readable up to its last fragment and fsck can recover it.
At save the fragmented file is remuxed (stream copy, no re-encode) into a plain MP4 for the dataset.
Constant frame rate: the encoder time base is 1/fps and frame n gets pts n, so its timestamp is n/fps.
No B-frames, so packets are in presentation order and a stream copy of the first n packets is valid.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

from controller.config_loader import require
from storage.stats import ImageStats

FRAGMENTED_MOVFLAGS = "frag_keyframe+empty_moov+default_base_moof"


@dataclass(frozen=True, slots=True)
class VideoConfig:
    """Encoder settings. Default: H.264 (libx264) ``ultrafast``/``zerolatency``, CRF 23, GOP 10.

    Measured on this 2-core machine, two 480x640 + two 240x320 streams encode ~6.7x faster than real
    time with these settings (``superfast`` 4.7x; libsvtav1 preset 12, lerobot's default, only ~1.0x —
    no headroom next to the control loop). ``gop`` is the keyframe interval in frames (lerobot uses 2
    for fast random access; 10 = 1/3 s at 30 fps keeps files ~2.5x smaller). ``queue_frames`` bounds
    each encoder's queue (frames waiting to be encoded); a full queue refuses the frame, counted.
    ``nice`` lowers the CPU priority of each encoder thread (and of the codec threads it starts) so
    the control loop and camera threads win the CPU when both want it (Linux; ignored elsewhere).
    ``own_process`` runs the encoders in a separate process (``storage.encoder_process``) so the
    recorder's process keeps only the frame hand-off; False encodes on threads of the caller's process.
    """

    codec: str = "libx264"
    crf: int = 23
    preset: str | int | None = "ultrafast"
    gop: int = 10
    pix_fmt: str = "yuv420p"
    queue_frames: int = 60
    threads: int | None = None
    extra_options: Mapping[str, str] = field(default_factory=dict)
    nice: int = 10
    own_process: bool = True

    def validate(self) -> None:
        require(self.codec in av.codecs_available, "codec", f"{self.codec!r} is not in this PyAV build")
        require(av.codec.Codec(self.codec, "w").type == "video", "codec", "not a video encoder")
        require(0 <= self.crf <= 63, "crf", "must be in 0..63")
        require(self.gop >= 1, "gop", "must be >= 1")
        require(self.queue_frames >= 1, "queue_frames", "must be >= 1")
        require(self.threads is None or self.threads >= 1, "threads", "must be >= 1 or unset")
        require(0 <= self.nice <= 19, "nice", "must be in 0..19")

    @property
    def encoder_name(self) -> str:
        return av.codec.Codec(self.codec, "w").name

    @property
    def canonical_codec(self) -> str:
        return av.codec.Codec(self.codec, "w").canonical_name

    def options(self) -> dict[str, str]:
        name = self.encoder_name
        opts = {"g": str(self.gop), "crf": str(self.crf)}
        if name in ("libx264", "libx265"):
            opts.update({"bf": "0", "tune": "zerolatency"})
            if self.preset is not None:
                opts["preset"] = str(self.preset)
        elif name == "libsvtav1":
            opts["preset"] = str(12 if self.preset is None else self.preset)
            params = "fast-decode=0" + (f":lp={self.threads}" if self.threads else "")
            opts["svtav1-params"] = params
        elif name == "libaom-av1":
            opts.update({"cpu-used": str(8 if self.preset is None else self.preset), "lag-in-frames": "0"})
        if self.threads and name != "libsvtav1":
            opts["threads"] = str(self.threads)
        opts.update({str(k): str(v) for k, v in self.extra_options.items()})
        return opts

    def info(self, height: int, width: int, fps: int) -> dict[str, Any]:
        """The ``info`` block lerobot stores per video feature in info.json (same keys and order)."""
        return {
            "video.height": height, "video.width": width, "video.codec": self.canonical_codec,
            "video.pix_fmt": self.pix_fmt, "video.fps": fps, "video.channels": 3, "has_audio": False,
            "video.g": self.gop, "video.crf": self.crf, "video.preset": self.preset,
            "video.fast_decode": 0, "video.video_backend": "pyav",
            "video.extra_options": dict(self.extra_options), "is_depth_map": False,
        }


@dataclass(frozen=True, slots=True)
class StreamResult:
    key: str
    path: Path
    frames: int
    max_queue_depth: int
    refused: int
    error: str | None
    os_error: OSError | None = None


class StreamEncoder:
    """Encodes one camera's frames on a background thread from a bounded queue.

    ``offer`` never blocks: it returns False when the queue is full (the writer then refuses the whole
    frame and counts it) or when the encoder has failed. ``finish`` drains, flushes and closes.
    """

    def __init__(self, key: str, path: Path, height: int, width: int, fps: int, config: VideoConfig,
                 image_stats: ImageStats | None = None, queue_frames: int | None = None,
                 on_done: Callable[[int, bool], None] | None = None) -> None:
        """``queue_frames`` overrides ``config.queue_frames``; ``on_done(index, encoded)`` is called on
        the encoder thread once a queued frame's image is no longer needed (encoded and sampled, or
        skipped after a failure): the encoder process uses it to hand the image's slot back."""
        self.key = key
        self.path = path
        self._shape = (height, width)
        self._fps = fps
        self._config = config
        self._stats = image_stats
        self._queue: queue.Queue[tuple[int, np.ndarray, bool] | None] = queue.Queue(
            config.queue_frames if queue_frames is None else queue_frames)
        self._on_done = on_done
        self._error: BaseException | None = None
        self._encoded = 0
        self.max_queue_depth = 0
        self.refused = 0
        self._thread = threading.Thread(target=self._run, name=f"encoder-{key}", daemon=True)
        # flush_packets: each finished fragment reaches the file at once (not held in avio's buffer),
        # so a killed recorder leaves every fragment up to the last keyframe readable.
        self._container = av.open(str(path), "w", format="mp4",
                                  options={"movflags": FRAGMENTED_MOVFLAGS, "flush_packets": "1"})
        stream = self._container.add_stream(config.codec, rate=fps, options=config.options())
        stream.width, stream.height = width, height
        stream.pix_fmt = config.pix_fmt
        stream.time_base = Fraction(1, fps)
        self._stream = stream
        self._thread.start()

    @property
    def error(self) -> str | None:
        return None if self._error is None else f"{type(self._error).__name__}: {self._error}"

    def has_room(self) -> bool:
        return self._error is None and not self._queue.full()

    def offer(self, index: int, image: np.ndarray, bgr: bool) -> bool:
        if self._error is not None:
            self.refused += 1
            return False
        try:
            self._queue.put_nowait((index, image, bgr))
        except queue.Full:
            self.refused += 1
            return False
        self.max_queue_depth = max(self.max_queue_depth, self._queue.qsize())
        return True

    def queue_depth(self) -> int:
        return self._queue.qsize()

    def _run(self) -> None:
        lower_thread_priority(self._config.nice)
        try:
            while True:
                item = self._queue.get()
                if item is None:
                    break
                index, image, bgr = item
                if self._error is not None:
                    self._done(index, False)
                    continue  # keep draining so finish() never waits on a full queue
                encoded = False
                try:
                    frame = av.VideoFrame.from_ndarray(image, format="bgr24" if bgr else "rgb24")
                    frame.pts = index
                    for packet in self._stream.encode(frame):
                        self._container.mux(packet)
                    self._encoded += 1
                    if self._stats is not None and self._stats.wants(index):
                        self._stats.update(image, bgr=bgr)
                    encoded = True
                finally:
                    self._done(index, encoded)
            if self._error is None:
                for packet in self._stream.encode():
                    self._container.mux(packet)
        except Exception as exc:  # reported through finish()/error, never swallowed
            self._error = exc
            while (item := self._queue.get()) is not None:
                self._done(item[0], False)
        finally:
            with contextlib.suppress(Exception):
                self._container.close()

    def _done(self, index: int, encoded: bool) -> None:
        if self._on_done is not None:
            self._on_done(index, encoded)

    def close_input(self) -> None:
        """No more frames: the thread drains the queue, flushes the encoder and closes the file."""
        self._queue.put(None)

    def wait(self) -> StreamResult:
        self._thread.join()
        os_error = self._error if isinstance(self._error, OSError) else None
        return StreamResult(self.key, self.path, self._encoded, self.max_queue_depth, self.refused,
                            self.error, os_error)

    def finish(self) -> StreamResult:
        """Wait for every queued frame, flush the encoder and close the file."""
        self.close_input()
        return self.wait()

    def abort(self) -> None:
        """Stop without caring about the output (discard)."""
        self._error = self._error or RuntimeError("aborted")
        self._queue.put(None)
        self._thread.join()


def lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's nice value by ``nice`` (Linux: per-thread; threads it starts
    inherit it). Needs no privilege; silently does nothing where unsupported."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    with contextlib.suppress(OSError):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))


def remux(src: Path, dst: Path, max_frames: int | None = None) -> int:
    """Stream-copy the first ``max_frames`` video packets of ``src`` into a plain MP4 ``dst``.

    Tolerates a truncated ``src`` (a killed recorder): copying stops at the first unreadable packet.
    Returns the number of packets (= frames) written.
    """
    written = 0
    with av.open(str(src), "r") as inp:
        in_stream = inp.streams.video[0]
        with av.open(str(dst), "w", format="mp4") as out:
            out_stream = out.add_stream_from_template(in_stream)
            try:
                for packet in inp.demux(in_stream):
                    if packet.dts is None:
                        continue
                    if max_frames is not None and written >= max_frames:
                        break
                    packet.stream = out_stream
                    out.mux(packet)
                    written += 1
            except (av.error.InvalidDataError, av.error.EOFError, EOFError):
                pass
    return written


def count_packets(path: Path) -> int:
    """Readable video packets in ``path`` (0 when it cannot be opened at all)."""
    n = 0
    try:
        with av.open(str(path), "r") as c:
            for packet in c.demux(c.streams.video[0]):
                if packet.dts is not None:
                    n += 1
    except (av.error.FFmpegError, EOFError, IndexError):
        pass
    return n


@dataclass(frozen=True, slots=True)
class VideoProbe:
    frames: int
    width: int
    height: int
    codec: str
    pts_s: tuple[float, ...]


def probe(path: Path) -> VideoProbe:
    """Frame count, size, codec and every packet's presentation time (s) of an MP4."""
    with av.open(str(path), "r") as c:
        s = c.streams.video[0]
        tb = s.time_base
        pts = sorted(float(p.pts * tb) for p in c.demux(s) if p.pts is not None)
        return VideoProbe(len(pts), s.codec_context.width, s.codec_context.height, s.codec_context.name,
                          tuple(pts))


def decode_rgb(path: Path, start_s: float = 0.0,
               end_s: float | None = None) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(t_s, HxWx3 uint8 RGB)`` for every frame with ``start_s <= t < end_s`` (1e-4 s slack)."""
    eps = 1e-4
    with av.open(str(path), "r") as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        if start_s > 0:
            c.seek(int(start_s / s.time_base), stream=s, backward=True, any_frame=False)
        for frame in c.decode(s):
            t = float(frame.pts * s.time_base)
            if t < start_s - eps:
                continue
            if end_s is not None and t >= end_s - eps:
                break
            yield t, frame.to_ndarray(format="rgb24")
