"""Episode videos the browser can play: the dataset file as it is, a stream-copied cut, or a transcode.

A dataset MP4 that holds exactly the episode in a codec Chromium plays (H.264, VP8, VP9, AV1 — the
station writer's one-file-per-episode layout) is used as it is; a file shared by several episodes
(lerobot's own recorder) is cut to the episode by a stream copy from the keyframe before it (no
re-encode) and cached; any other codec is transcoded to H.264 once and cached. ``PlayableVideo``
says where the episode starts and ends inside the file. Decoding itself is ``storage.video``'s.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

PLAYABLE_CODECS = frozenset({"h264", "vp8", "vp9", "av1"})
"""Codecs Debian's Chromium decodes in MP4 (checked with ``canPlayType`` and a decoded frame)."""


class EpisodeVideoNotFound(LookupError):
    """The dataset on disk has no such episode, or the episode has no video for that camera."""


class EpisodeVideoMissing(Exception):
    """The dataset names the episode's video file, but the file is not on disk."""


@dataclass(frozen=True, slots=True)
class PlayableVideo:
    """A file the browser can play and where the episode lies in it (seconds, [from_s, to_s))."""

    path: Path
    from_s: float
    to_s: float
    codec: str
    prepared: str  # "direct" (the dataset file), "cut" (stream copy) or "transcoded"


def _probe(path: Path) -> tuple[str, float, Fraction]:
    """Codec, duration (s) and frame rate of the first video stream."""
    import av

    with av.open(str(path), "r") as c:
        s = c.streams.video[0]
        rate = s.average_rate or s.guessed_rate or Fraction(30)
        if s.duration is not None and s.time_base is not None:
            duration = float(s.duration * s.time_base)
        else:
            duration = (c.duration or 0) / 1e6
        return s.codec_context.codec.canonical_name, duration, Fraction(rate)


def cut_clip(src: Path, from_s: float, to_s: float, dst: Path) -> tuple[float, float]:
    """Stream-copy the packets of ``src`` covering ``[from_s, to_s)`` into the MP4 ``dst``.

    Copying starts at the keyframe at or before ``from_s`` (so the first frame decodes) and the
    timestamps are shifted to start at 0; returns where the episode lies inside the clip.
    """
    import av

    eps = 1e-4
    with av.open(str(src), "r") as inp:
        s = inp.streams.video[0]
        tb = s.time_base
        inp.seek(max(0, int(from_s / tb)), stream=s, backward=True, any_frame=False)
        with av.open(str(dst), "w", format="mp4", options={"movflags": "+faststart"}) as out:
            # opaque: copy the codec parameters only (no encoder is needed, e.g. AV1 decoded by dav1d)
            o = out.add_stream_from_template(s, opaque=True)
            first: int | None = None
            for packet in inp.demux(s):
                if packet.dts is None or packet.pts is None:
                    continue
                if first is None:
                    if not packet.is_keyframe:
                        continue  # a seek that landed between keyframes: wait for the next one
                    if float(packet.pts * tb) > from_s + eps:
                        raise ValueError(f"{src}: no keyframe at or before {from_s:.3f} s")
                    first = packet.dts
                if float(packet.dts * tb) >= to_s - eps:
                    break  # dts <= pts: every packet shown before to_s has been copied
                packet.pts -= first
                packet.dts -= first
                packet.stream = o
                out.mux(packet)
    if first is None:
        raise ValueError(f"{src}: no video packets in [{from_s:.3f}, {to_s:.3f}) s")
    shift = float(first * tb)
    return from_s - shift, to_s - shift


def transcode_clip(src: Path, from_s: float, to_s: float, dst: Path) -> tuple[float, float]:
    """Decode ``[from_s, to_s)`` of ``src`` and encode it as H.264 (libx264) MP4 starting at 0 s."""
    import av

    from storage.video import decode_rgb

    _codec, _duration, rate = _probe(src)
    frames = 0
    with av.open(str(dst), "w", format="mp4", options={"movflags": "+faststart"}) as out:
        stream = None
        for _t, image in decode_rgb(src, from_s, to_s):
            if stream is None:
                stream = out.add_stream("libx264", rate=rate)
                stream.height, stream.width = image.shape[0] // 2 * 2, image.shape[1] // 2 * 2
                stream.pix_fmt = "yuv420p"
                stream.time_base = Fraction(1, 1) / rate
                stream.options = {"preset": "veryfast", "crf": "20", "bf": "0", "g": str(max(1, int(rate)))}
            frame = av.VideoFrame.from_ndarray(image[: stream.height, : stream.width], format="rgb24")
            frame.pts = frames
            for packet in stream.encode(frame):
                out.mux(packet)
            frames += 1
        if stream is None:
            raise ValueError(f"{src}: no frames in [{from_s:.3f}, {to_s:.3f}) s")
        for packet in stream.encode():
            out.mux(packet)
    return 0.0, frames / float(rate)


Locator = Callable[[Path, int, str], tuple[Path, float, float]]


class DatasetVideoLocator:
    """Finds an episode's video file and bounds from ``meta/episodes`` without loading the dataset.

    ``DatasetReader`` reads every episode's metadata up front (seconds for a large dataset); this
    reads each metadata parquet once, only the video columns, and keeps the committed rows (episode
    index below ``info.json``'s ``total_episodes``). Saved metadata files never change, so a file
    holding only committed rows is not read again; files are read in order until the episode asked
    for is found, and new files are picked up on a later miss.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._scanned: dict[Path, set[Path]] = {}
        self._refs: dict[Path, dict[int, dict[str, tuple[Path, float, float]]]] = {}

    def __call__(self, root: Path, episode_index: int, camera: str) -> tuple[Path, float, float]:
        from storage.features import image_key

        root, key = Path(root), image_key(camera)
        with self._lock:
            found = self._refs.get(root, {}).get(episode_index)
            if found is None:
                self._scan(root, episode_index)
                found = self._refs.get(root, {}).get(episode_index)
        if found is None:
            raise EpisodeVideoNotFound("this episode is not in its dataset on disk")
        if key not in found:
            raise EpisodeVideoNotFound(f"this episode has no {camera!r} video")
        return found[key]

    def _scan(self, root: Path, wanted: int) -> None:
        import pyarrow.parquet as pq

        from storage.dataset import episode_meta_files, load_info

        info = load_info(root)
        total = int(info.get("total_episodes", 0))
        keys = [k for k, f in info["features"].items() if isinstance(f, dict) and f.get("dtype") == "video"]
        scanned = self._scanned.setdefault(root, set())
        refs = self._refs.setdefault(root, {})
        for path in episode_meta_files(root):
            if path in scanned:
                continue
            names = set(pq.read_schema(path).names)
            columns = ["episode_index"] + [f"videos/{k}/{c}" for k in keys
                                           for c in ("chunk_index", "file_index", "from_timestamp",
                                                     "to_timestamp") if f"videos/{k}/{c}" in names]
            complete = True
            for row in pq.read_table(path, columns=columns).to_pylist():
                e = int(row["episode_index"])
                if e >= total:
                    complete = False  # not committed yet: read the file again later
                    continue
                refs[e] = {k: _video_ref(root, k, row) for k in keys if f"videos/{k}/chunk_index" in row}
            if complete:
                scanned.add(path)
            if wanted in refs:
                return  # later files are read when an episode in them is asked for


def _video_ref(root: Path, key: str, row: dict[str, Any]) -> tuple[Path, float, float]:
    from storage import layout

    prefix = f"videos/{key}/"
    loc = layout.FileLoc(int(row[prefix + "chunk_index"]), int(row[prefix + "file_index"]))
    return root / layout.video_path(key, loc), float(row[prefix + "from_timestamp"]), float(
        row[prefix + "to_timestamp"])


class VideoClips:
    """Resolves an episode's camera video to a playable file, preparing and caching clips as needed."""

    def __init__(self, cache_dir: Path, locate: Locator | None = None) -> None:
        self.cache_dir = Path(cache_dir)
        self._locate = locate or DatasetVideoLocator()
        self._lock = threading.Lock()
        self._resolved: dict[tuple[str, int, str], PlayableVideo] = {}
        self._building: dict[str, threading.Lock] = {}

    def playable(self, dataset_root: Path, episode_index: int, camera: str) -> PlayableVideo:
        key = (str(dataset_root), episode_index, camera)
        with self._lock:
            known = self._resolved.get(key)
        if known is not None and known.path.is_file():
            return known
        video = self._prepare(dataset_root, episode_index, camera)
        with self._lock:
            self._resolved[key] = video
        return video

    def _prepare(self, root: Path, episode_index: int, camera: str) -> PlayableVideo:
        path, from_s, to_s = self._locate(root, episode_index, camera)
        if not path.is_file():
            raise EpisodeVideoMissing(f"the {camera!r} video of this episode is missing on disk")
        codec, duration, rate = _probe(path)
        half_frame = 0.5 / float(rate)
        whole_file = from_s <= half_frame and to_s >= duration - half_frame
        if codec in PLAYABLE_CODECS and whole_file:
            return PlayableVideo(path, from_s, to_s, codec, "direct")
        how = "cut" if codec in PLAYABLE_CODECS else "transcoded"
        stat = path.stat()
        digest = hashlib.sha256(
            f"{how}:{path.resolve()}:{stat.st_size}:{stat.st_mtime_ns}:{from_s!r}:{to_s!r}".encode()
        ).hexdigest()[:32]
        clip = self.cache_dir / f"{digest}.mp4"
        bounds = self.cache_dir / f"{digest}.range"
        with self._lock:
            build_lock = self._building.setdefault(digest, threading.Lock())
        with build_lock:  # one build per clip; a concurrent request waits for it
            if not (clip.is_file() and bounds.is_file()):
                self.cache_dir.mkdir(parents=True, exist_ok=True)
                tmp = clip.with_name(f".{clip.name}.{os.getpid()}.{threading.get_ident()}.tmp")
                try:
                    make = cut_clip if how == "cut" else transcode_clip
                    start, end = make(path, from_s, to_s, tmp)
                    bounds.write_text(f"{start!r} {end!r}\n")
                    os.replace(tmp, clip)
                finally:
                    with contextlib.suppress(FileNotFoundError):
                        tmp.unlink()
            start_text, end_text = bounds.read_text().split()
        out_codec = codec if how == "cut" else "h264"
        return PlayableVideo(clip, float(start_text), float(end_text), out_codec, how)
