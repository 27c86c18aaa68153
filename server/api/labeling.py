"""Annotator-facing labeling API: a blind per-annotator queue, episode videos and own labels.

Routes under ``/api/label`` accept **annotators only** (every label names the person who gave it):
no credential gets 401, operator and admin credentials get 403. Sign in with ``reflex-station users
add NAME --role annotator`` and that token (``Authorization: Bearer``, or the session cookie that
``/label``'s sign-in form obtains for it, which also signs in the ``<video>`` requests).

Blind by design: everything an annotator receives is built from a whitelist (an opaque episode
handle, frame count, fps, duration, the camera clips and their own label) — never the collection
mode, task text, dataset name, operator, object, seed, simulation suggestion, other labels or the
consensus, and this holds after submitting too, since labels may change until the outcome is
locked. Handles are ``HMAC(key, annotator, episode id)``, so they reveal neither the episode id nor
its recording order, and two annotators see different handles for the same episode.

Queue: active, unlocked episodes with fewer than ``required_labels`` labels that this annotator has
not labeled, ordered by ``HMAC(key, "order", annotator, episode id)`` — a fixed random order per
annotator (stable across restarts: the key lives in ``<data dir>/labeling.key``). Skipped episodes go
to the end of the queue (kept in memory). A new label on an episode that already has
``required_labels`` labels is refused (409), inside the write transaction (SQLite ``BEGIN
IMMEDIATE`` serializes writers; PostgreSQL locks the episode row), so concurrent annotators never
push an episode past its quota; a change of one's own label is always allowed until the lock.

Video (``VideoClips``): a dataset MP4 that holds exactly the episode in a codec Chromium plays
(H.264, VP8, VP9, AV1 — the station writer's one-file-per-episode layout) is served as it is, with
HTTP Range; a file shared by several episodes (lerobot's own recorder) is cut to the episode by a
stream copy from the keyframe before it (no re-encode) and cached; any other codec is transcoded
to H.264 once and cached. The response says where the episode starts and ends inside the file.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import logging
import os
import secrets
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from datetime import datetime
from fractions import Fraction
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field, StrictBool

from controller.config_loader import require
from server.api.deps import principal
from server.auth import Principal, Role
from server.fields import Text

log = logging.getLogger("reflex_station.labeling")

KEY_FILE = "labeling.key"
HANDLE_PATTERN = r"^[0-9a-f]{16}$"
PLAYABLE_CODECS = frozenset({"h264", "vp8", "vp9", "av1"})
"""Codecs Debian's Chromium decodes in MP4 (checked with ``canPlayType`` and a decoded frame)."""
LABELS = ("stable", "loose", "drop")
NEXT_CANDIDATES = 5  # queue entries /next tries before reporting why none can be shown

# The paper's definitions (Appendix "Metric Roles and Failure Taxonomy"), shown on the page.
LABEL_DEFINITIONS: dict[str, Any] = {
    "source": 'Appendix "Metric Roles and Failure Taxonomy" of the paper',
    "scope": "Whole-episode task outcome, judged from the wrist- and front-camera videos. These are "
             "video outcomes, not force ground truth.",
    "labels": [
        {"label": "stable", "keys": ["1", "S"],
         "definition": "Completed placement followed by secure retention, without visible migration or "
                       "irreversible deformation."},
        {"label": "loose", "keys": ["2", "L"],
         "definition": "The object remains retained but shows visible loosening, migration, deformation, "
                       "or unstable placement."},
        {"label": "drop", "keys": ["3", "D"], "definition": "Object loss."},
    ],
    "deformation": {"keys": ["F"],
                    "definition": "Flag when the object is visibly, irreversibly deformed (dented, creased, "
                                  "crushed) at any time in the episode, whichever outcome you choose."},
}

SHORTCUTS: list[dict[str, str]] = [
    {"keys": "Space", "action": "play / pause"},
    {"keys": "← / → or , / .", "action": "step one frame"},
    {"keys": "Shift+← / Shift+→", "action": "jump 10 frames"},
    {"keys": "Home / End", "action": "first / last frame"},
    {"keys": "[ / ]", "action": "slower / faster (0.25×–4×)"},
    {"keys": "R", "action": "loop on / off"},
    {"keys": "1 / S, 2 / L, 3 / D", "action": "stable, loose, drop"},
    {"keys": "F", "action": "deformation flag"},
    {"keys": "Enter", "action": "submit"},
    {"keys": "N or ↓", "action": "skip to the next episode"},
    {"keys": "Esc", "action": "leave the note field"},
]


@dataclass(frozen=True, slots=True)
class LabelingConfig:
    """``required_labels``: labels per episode (the consensus rule's n); ``cameras``: the videos shown;
    ``clip_cache_dir``: where cut/transcoded clips go (default ``<data dir>/cache/label-clips``)."""

    required_labels: int = 5
    cameras: tuple[str, ...] = ("front", "wrist")
    clip_cache_dir: Path | None = None

    def validate(self) -> None:
        require(1 <= self.required_labels <= 50, "required_labels", "must be 1..50")
        require(len(self.cameras) >= 1, "cameras", "at least one camera")
        require(len(set(self.cameras)) == len(self.cameras), "cameras", "must not repeat")

    def rule(self) -> Any:
        from storage.consensus import ConsensusRule

        return ConsensusRule(required_labels=self.required_labels).validate()


class LabelRefused(Exception):
    """A label request that does not fit the episode's state (HTTP ``status`` with the reason)."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status


# --------------------------------------------------------------------------------------------- video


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
            raise LabelRefused(404, "this episode is not in its dataset on disk")
        if key not in found:
            raise LabelRefused(404, f"this episode has no {camera!r} video")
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
            raise LabelRefused(409, f"the {camera!r} video of this episode is missing on disk")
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


# ------------------------------------------------------------------------------------------- service


def load_or_create_key(path: Path) -> bytes:
    """The labeling secret (32 random bytes, file mode 0600), created atomically on first use."""
    path = Path(path)
    if path.is_file():
        key = bytes.fromhex(path.read_text().strip())
        if len(key) < 16:
            raise ValueError(f"{path}: labeling key too short")
        return key
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(secrets.token_hex(32) + "\n")
    os.chmod(tmp, 0o600)
    try:
        os.link(tmp, path)  # fails if another process created it meanwhile: then use theirs
    except FileExistsError:
        pass
    finally:
        tmp.unlink()
    return bytes.fromhex(path.read_text().strip())


@dataclass(frozen=True, slots=True)
class IndexUser:
    id: int
    name: str


@dataclass
class LabelingService:
    """Blind queue, handles, labels and videos over one episode index (thread-safe)."""

    index_url: str
    data_dir: Path
    config: LabelingConfig = field(default_factory=LabelingConfig)
    key: bytes | None = None
    now: Callable[[], datetime] | None = None

    def __post_init__(self) -> None:
        self.config.validate()
        self.rule = self.config.rule()
        self._lock = threading.Lock()
        self._index: Any = None
        self._users: dict[tuple[str, str], IndexUser] = {}
        self._handles: dict[str, dict[str, int]] = {}  # annotator -> handle -> episode id
        self._skipped: dict[str, list[int]] = {}  # annotator -> skipped episode ids, oldest first
        self.videos = VideoClips(self.config.clip_cache_dir or Path(self.data_dir) / "cache" / "label-clips")

    # --- plumbing --------------------------------------------------------------------------------

    @property
    def index(self) -> Any:
        with self._lock:
            if self._index is None:
                from storage.index import open_index

                self._index = open_index(self.index_url)
            if self.key is None:
                self.key = load_or_create_key(Path(self.data_dir) / KEY_FILE)
            return self._index

    def close(self) -> None:
        with self._lock:
            if self._index is not None:
                self._index.close()
                self._index = None

    def utcnow(self) -> datetime:
        from storage.index.repo import utc_now

        return self.now() if self.now is not None else utc_now()

    def _mac(self, *parts: object) -> str:
        if self.key is None:
            _ = self.index  # opening the index loads (or creates) the key
        assert self.key is not None
        message = "\x1f".join(str(p) for p in parts).encode()
        return hmac.new(self.key, message, hashlib.sha256).hexdigest()

    def handle(self, annotator: str, episode_id: int) -> str:
        return self._mac("handle", annotator, episode_id)[:16]

    def order_key(self, annotator: str, episode_id: int) -> str:
        return self._mac("order", annotator, episode_id)

    def user(self, who: Principal) -> IndexUser:
        """The index's annotator row for this signed-in user (created on first use)."""
        from storage.index.models import AnnotatorRole
        from storage.index.repo import ensure_annotator

        role = AnnotatorRole.ADMIN if who.has(Role.ADMIN) else AnnotatorRole.ANNOTATOR
        cache_key = (who.name, role.value)
        with self._lock:
            known = self._users.get(cache_key)
        if known is not None:
            return known

        def work(session: Any) -> IndexUser:
            row = ensure_annotator(session, who.name, role, now=self.utcnow())
            if role is AnnotatorRole.ADMIN and row.role != role.value:
                row.role = role.value  # users.json is authoritative: this user is an admin now
                session.flush()
            return IndexUser(row.id, row.name)

        found = self.index.run(work)
        with self._lock:
            self._users[cache_key] = found
        return found

    def resolve(self, annotator: str, handle: str) -> int:
        """The episode id behind an annotator's handle (404 when it names no episode)."""
        with self._lock:
            found = self._handles.get(annotator, {}).get(handle)
        if found is not None:
            return found
        from sqlalchemy import select

        from storage.index.models import Episode

        with self.index.session() as session:
            ids = list(session.execute(select(Episode.id)).scalars())
        table = {self.handle(annotator, i): i for i in ids}
        with self._lock:
            self._handles[annotator] = table
        if handle not in table:
            raise LabelRefused(404, f"no episode with handle {handle!r}")
        return table[handle]

    # --- queue -----------------------------------------------------------------------------------

    def queue_ids(self, me: IndexUser) -> list[int]:
        """Episode ids still needing this annotator's label, in their order (skipped ones last)."""
        from sqlalchemy import func, select

        from storage.index.adjudication import ConsensusLock, CuratedSelection
        from storage.index.models import Dataset, Episode, EpisodeStatus, Label

        full = (select(Label.episode_id).group_by(Label.episode_id)
                .having(func.count(Label.id) >= self.config.required_labels))
        mine = select(Label.episode_id).where(Label.annotator_id == me.id)
        locked = select(ConsensusLock.episode_id)
        # Curated copies of already-labeled episodes are not labeled again.
        curated = select(CuratedSelection.output_root).where(CuratedSelection.output_root.is_not(None))
        stmt = (select(Episode.id).join(Dataset, Dataset.id == Episode.dataset_id)
                .where(Episode.status == EpisodeStatus.ACTIVE.value, Episode.length_frames > 0,
                       Episode.id.not_in(full), Episode.id.not_in(mine), Episode.id.not_in(locked),
                       Dataset.root_path.not_in(curated)))
        with self.index.session() as session:
            ids = list(session.execute(stmt).scalars())
        with self._lock:
            skipped = list(self._skipped.get(me.name, ()))
        rank = {eid: n for n, eid in enumerate(skipped)}
        return sorted(ids, key=lambda i: (i in rank, rank.get(i, 0), self.order_key(me.name, i)))

    def skip(self, me: IndexUser, episode_id: int) -> None:
        if episode_id not in self.queue_ids(me):
            raise LabelRefused(409, "this episode is not in your queue (labeled, full, locked or deleted)")
        with self._lock:
            skipped = self._skipped.setdefault(me.name, [])
            if episode_id in skipped:
                skipped.remove(episode_id)
            skipped.append(episode_id)

    # --- episodes and labels -----------------------------------------------------------------------

    def _own_label(self, session: Any, me: IndexUser, episode_id: int) -> Any:
        from sqlalchemy import select

        from storage.index.models import Label

        return session.execute(
            select(Label).where(Label.episode_id == episode_id, Label.annotator_id == me.id)
        ).scalar_one_or_none()

    def _access(self, me: IndexUser, episode_id: int) -> dict[str, Any]:
        """What labeling needs of an episode this annotator may see: one in their queue, or one they
        labeled (``LabelRefused`` otherwise)."""
        from sqlalchemy import func, select

        from storage.index.models import Dataset, Episode, EpisodeStatus, Label
        from storage.outcomes import is_locked

        with self.index.session() as session:
            row = session.execute(select(Episode, Dataset.root_path, Dataset.fps)
                                  .join(Dataset, Dataset.id == Episode.dataset_id)
                                  .where(Episode.id == episode_id)).first()
            if row is None:
                raise LabelRefused(404, "no such episode")
            episode, root, fps = row
            own = self._own_label(session, me, episode_id)
            locked = is_locked(session, episode_id)
            if own is None:
                count = session.execute(select(func.count(Label.id)).where(Label.episode_id == episode_id)
                                        ).scalar_one()
                if episode.status != EpisodeStatus.ACTIVE.value:
                    raise LabelRefused(409, "this episode is no longer offered for labeling")
                if locked:
                    raise LabelRefused(409, "this episode's outcome is final; it takes no more labels")
                if count >= self.config.required_labels:
                    raise LabelRefused(409, f"this episode already has its {self.config.required_labels} "
                                            "labels")
            return {"root": Path(root), "episode_index": int(episode.episode_index), "fps": float(fps),
                    "length": int(episode.length_frames), "duration_s": float(episode.duration_s),
                    "own": None if own is None else _own_json(own), "locked": locked}

    def episode_view(self, me: IndexUser, episode_id: int) -> dict[str, Any]:
        """The blind view of one episode: only what labeling needs (see the module docstring).
        Video URLs carry no token: the browser's session cookie signs them in."""
        access = self._access(me, episode_id)
        handle = self.handle(me.name, episode_id)
        videos = {}
        for camera in self.config.cameras:
            v = self._playable(access, episode_id, camera)
            videos[camera] = {"url": f"/api/label/episodes/{handle}/video/{camera}",
                              "from_s": v.from_s, "to_s": v.to_s}
        return {
            "handle": handle,
            "fps": access["fps"],
            "length_frames": access["length"],
            "duration_s": access["duration_s"],
            "videos": videos,
            "mine": access["own"],
            "editable": not access["locked"],
        }

    def _playable(self, access: dict[str, Any], episode_id: int, camera: str) -> PlayableVideo:
        if camera not in self.config.cameras:
            raise LabelRefused(404, f"no camera {camera!r}; cameras: {', '.join(self.config.cameras)}")
        try:
            return self.videos.playable(access["root"], access["episode_index"], camera)
        except LabelRefused:
            raise
        except Exception as exc:  # unreadable dataset or video: the reason, not a 500
            log.warning("video of episode %s/%s unavailable: %s", episode_id, camera, exc)
            raise LabelRefused(409, f"the {camera!r} video cannot be prepared: {exc}") from exc

    def video(self, me: IndexUser, episode_id: int, camera: str) -> PlayableVideo:
        return self._playable(self._access(me, episode_id), episode_id, camera)

    def submit(self, me: IndexUser, episode_id: int, label: str, deformation: bool, note: str
               ) -> dict[str, Any]:
        """Create or change this annotator's label (refused when locked, full, or not active)."""
        from sqlalchemy import func, select

        from storage.index.models import Episode, EpisodeStatus, Label
        from storage.index.repo import set_label
        from storage.outcomes import ConsensusLockedError, ensure_unlocked

        required = self.config.required_labels

        def work(session: Any) -> dict[str, Any]:
            # FOR UPDATE: on PostgreSQL concurrent label writers of one episode queue here (SQLite
            # already serializes writers with BEGIN IMMEDIATE), so the quota check below holds.
            episode = session.get(Episode, episode_id, with_for_update=True)
            if episode is None:
                raise LabelRefused(404, "no such episode")
            if episode.status != EpisodeStatus.ACTIVE.value:
                raise LabelRefused(409, f"this episode is {episode.status}; only active episodes are labeled")
            try:
                ensure_unlocked(session, episode_id)
            except ConsensusLockedError:
                raise LabelRefused(409, "this episode's outcome is locked; its labels can no longer "
                                        "change") from None
            own = self._own_label(session, me, episode_id)
            if own is None:
                count = session.execute(select(func.count(Label.id)).where(Label.episode_id == episode_id)
                                        ).scalar_one()
                if count >= required:
                    raise LabelRefused(409, f"this episode already has its {required} labels; take the "
                                            "next one in your queue")
            write = set_label(session, episode_id, me.id, label, deformation=deformation, note=note,
                              now=self.utcnow())
            stored = session.get(Label, write.label_id)
            return {**_own_json(stored), "created": write.created}

        result = self.index.run(work)
        with self._lock:
            skipped = self._skipped.get(me.name)
            if skipped and episode_id in skipped:
                skipped.remove(episode_id)
        return {"handle": self.handle(me.name, episode_id), **result}

    def mine(self, me: IndexUser) -> list[dict[str, Any]]:
        """This annotator's own labels, newest change first (handles only, no episode details)."""
        from sqlalchemy import select

        from storage.index.adjudication import ConsensusLock
        from storage.index.models import Label

        with self.index.session() as session:
            rows = session.execute(select(Label).where(Label.annotator_id == me.id)
                                   .order_by(Label.updated_at.desc(), Label.id.desc())).scalars().all()
            locked = set(session.execute(select(ConsensusLock.episode_id).where(
                ConsensusLock.episode_id.in_([r.episode_id for r in rows]))).scalars()) if rows else set()
            return [{"handle": self.handle(me.name, r.episode_id), **_own_json(r),
                     "editable": r.episode_id not in locked} for r in rows]


def _iso(at: datetime) -> str:
    return at.isoformat().replace("+00:00", "Z")


def _own_json(label: Any) -> dict[str, Any]:
    return {"label": label.label, "deformation": bool(label.deformation), "note": label.note,
            "revision": int(label.revision), "updated_at": _iso(label.updated_at)}


# ------------------------------------------------------------------------------------- installation


def install(app: FastAPI, settings: Any) -> LabelingService:
    """Attach the labeling service to ``app`` (index opened on first use, closed at shutdown)."""
    from storage.index import default_url

    runtime = settings.runtime
    config = getattr(settings, "labeling", None) or LabelingConfig()
    service = LabelingService(runtime.index_url or default_url(Path(runtime.data_dir)),
                              Path(runtime.data_dir), config)
    app.state.labeling = service
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: FastAPI) -> AsyncIterator[Any]:
        async with inner(a) as state:
            try:
                yield state
            finally:
                service.close()

    app.router.lifespan_context = lifespan

    web = Path(__file__).resolve().parent.parent.parent / "web"
    for route, page in (("/label", "label.html"), ("/admin", "admin.html")):
        app.add_api_route(route, _page(web / page), methods=["GET"], include_in_schema=False)
    return service


def _page(path: Path) -> Callable[[], FileResponse]:
    def serve() -> FileResponse:
        return FileResponse(path, headers={"Cache-Control": "no-cache"})

    return serve


def labeling_service(request: Request) -> LabelingService:
    service = getattr(request.app.state, "labeling", None)
    if service is None:
        raise HTTPException(503, "the labeling service is not installed on this server")
    return service


def _require_role(who: Principal, role: Role, what: str) -> Principal:
    if not who.has(role):
        raise HTTPException(403, f"user {who.name!r} has role {who.role.value!r}; {what} is for "
                                 f"{role.value}s only")
    return who


def annotator(who: Annotated[Principal, Depends(principal)]) -> Principal:
    return _require_role(who, Role.ANNOTATOR, "labeling")


def admin(who: Annotated[Principal, Depends(principal)]) -> Principal:
    return _require_role(who, Role.ADMIN, "label administration")


def refused(exc: LabelRefused) -> HTTPException:
    return HTTPException(exc.status, str(exc))


# ------------------------------------------------------------------------------------------- routes

router = APIRouter(prefix="/label", tags=["labeling"])
Service = Annotated[LabelingService, Depends(labeling_service)]
Annotator = Annotated[Principal, Depends(annotator)]
Handle = Annotated[str, PathParam(pattern=HANDLE_PATTERN, description="opaque episode handle")]


class LabelBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    label: Literal["stable", "loose", "drop"]
    deformation: StrictBool = False
    note: Text = Field("", max_length=2000)


@router.get("/me")
def me(who: Annotator, service: Service) -> dict[str, Any]:
    """Who is signed in, the labels per episode, the label definitions and the shortcuts."""
    service.user(who)
    return {"annotator": who.name, "role": who.role.value,
            "required_labels": service.config.required_labels, "labels": list(LABELS),
            "definitions": LABEL_DEFINITIONS, "shortcuts": SHORTCUTS}


@router.get("/queue")
def queue(who: Annotator, service: Service,
          limit: Annotated[int, Query(ge=0, le=1000)] = 50) -> dict[str, Any]:
    """How many episodes still need this annotator's label, and the next ``limit`` handles."""
    me_ = service.user(who)
    ids = service.queue_ids(me_)
    return {"remaining": len(ids), "handles": [service.handle(who.name, i) for i in ids[:limit]]}


@router.get("/next")
def next_episode(who: Annotator, service: Service, request: Request) -> dict[str, Any]:
    """The first episode of this annotator's queue (blind view), or ``{"done": true}``."""
    me_ = service.user(who)
    ids = service.queue_ids(me_)
    if not ids:
        return {"done": True, "remaining": 0, "episode": None}
    problem: LabelRefused | None = None
    # An episode that filled up meanwhile, or whose video cannot be prepared, must not block the
    # queue: offer the next one (a broken video is logged and stays in the queue).
    for episode_id in ids[:NEXT_CANDIDATES]:
        try:
            view = service.episode_view(me_, episode_id)
        except LabelRefused as exc:
            problem = exc
            continue
        return {"done": False, "remaining": len(ids), "episode": view}
    assert problem is not None
    raise refused(problem)


@router.get("/mine")
def my_labels(who: Annotator, service: Service) -> dict[str, Any]:
    labels = service.mine(service.user(who))
    return {"count": len(labels), "own_labels": labels}


@router.get("/episodes/{handle}")
def get_episode(handle: Handle, who: Annotator, service: Service, request: Request) -> dict[str, Any]:
    me_ = service.user(who)
    try:
        return service.episode_view(me_, service.resolve(who.name, handle))
    except LabelRefused as exc:
        raise refused(exc) from None


@router.put("/episodes/{handle}/label")
def put_label(handle: Handle, body: LabelBody, who: Annotator, service: Service) -> dict[str, Any]:
    """Submit or change this annotator's label; the change is appended to the audit trail."""
    me_ = service.user(who)
    try:
        return service.submit(me_, service.resolve(who.name, handle), body.label, body.deformation,
                              body.note)
    except LabelRefused as exc:
        raise refused(exc) from None


@router.post("/episodes/{handle}/skip")
def skip(handle: Handle, who: Annotator, service: Service) -> dict[str, Any]:
    me_ = service.user(who)
    try:
        service.skip(me_, service.resolve(who.name, handle))
    except LabelRefused as exc:
        raise refused(exc) from None
    return {"skipped": handle}


@router.get("/episodes/{handle}/video/{camera}")
def video(handle: Handle, camera: Annotated[str, PathParam(max_length=64)], who: Annotator,
          service: Service) -> FileResponse:
    """The camera's MP4 (HTTP Range supported); the episode's bounds are in ``X-Episode-From/To-S``."""
    me_ = service.user(who)
    try:
        v = service.video(me_, service.resolve(who.name, handle), camera)
    except LabelRefused as exc:
        raise refused(exc) from None
    response = FileResponse(
        v.path, media_type="video/mp4",
        headers={"X-Episode-From-S": f"{v.from_s:.6f}", "X-Episode-To-S": f"{v.to_s:.6f}",
                 "Cache-Control": "private, max-age=3600"},
        stat_result=os.stat(v.path),
    )
    # The file's modification time is its recording time: not for a blind annotator. A fixed value
    # (not none: Starlette's If-Range check reads the header) keeps range requests working; the ETag
    # still tells file versions apart.
    response.headers["last-modified"] = "Thu, 01 Jan 1970 00:00:00 GMT"
    return response
