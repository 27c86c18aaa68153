"""The blind labeling service: per-annotator queue, opaque handles, quotas, labels and videos.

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

Videos come from ``storage.clips`` (the dataset file, a stream-copied cut or a transcode). Who asks
is a ``Labeler`` (a user name and whether they administer labels): the server maps its signed-in
principal to one, so this module knows nothing of the server's authentication.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from storage.clips import EpisodeVideoMissing, EpisodeVideoNotFound, PlayableVideo, VideoClips
from storage.keyfile import load_or_create_key
from storage.labeling.config import LabelingConfig

log = logging.getLogger("reflex_station.labeling")

KEY_FILE = "labeling.key"
NEXT_CANDIDATES = 5  # queue entries next_view tries before reporting why none can be shown


class LabelRefused(Exception):
    """A label request that does not fit the episode's state (HTTP ``status`` with the reason)."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status


@dataclass(frozen=True, slots=True)
class Labeler:
    """Who asks, as labeling sees them: the signed-in user's name and whether they administer labels
    (the index records admins with the admin role)."""

    name: str
    admin: bool = False


@dataclass(frozen=True, slots=True)
class IndexUser:
    id: int
    name: str


@dataclass
class LabelingService:
    """Blind queue, handles, labels and videos over one episode index (thread-safe).

    ``video_url_template`` is where each camera's video is served (``{handle}``, ``{camera}``); the
    server passes its route."""

    index_url: str
    data_dir: Path
    config: LabelingConfig = field(default_factory=LabelingConfig)
    key: bytes | None = None
    now: Callable[[], datetime] | None = None
    video_url_template: str = "{handle}/video/{camera}"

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

    def user(self, who: Labeler) -> IndexUser:
        """The index's annotator row for this user (created on first use)."""
        from storage.index.models import AnnotatorRole
        from storage.index.repo import ensure_annotator

        role = AnnotatorRole.ADMIN if who.admin else AnnotatorRole.ANNOTATOR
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
            videos[camera] = {"url": self.video_url_template.format(handle=handle, camera=camera),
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

    def next_view(self, me: IndexUser) -> dict[str, Any]:
        """The first episode of this annotator's queue that can be shown (blind view), or done.

        An episode that filled up meanwhile, or whose video cannot be prepared, must not block the
        queue: the next one is offered (a broken video is logged and stays in the queue). When none
        of the first ``NEXT_CANDIDATES`` can be shown, the last reason is raised."""
        ids = self.queue_ids(me)
        if not ids:
            return {"done": True, "remaining": 0, "episode": None}
        problem: LabelRefused | None = None
        for episode_id in ids[:NEXT_CANDIDATES]:
            try:
                view = self.episode_view(me, episode_id)
            except LabelRefused as exc:
                problem = exc
                continue
            return {"done": False, "remaining": len(ids), "episode": view}
        assert problem is not None
        raise problem

    def _playable(self, access: dict[str, Any], episode_id: int, camera: str) -> PlayableVideo:
        if camera not in self.config.cameras:
            raise LabelRefused(404, f"no camera {camera!r}; cameras: {', '.join(self.config.cameras)}")
        try:
            return self.videos.playable(access["root"], access["episode_index"], camera)
        except EpisodeVideoNotFound as exc:
            raise LabelRefused(404, str(exc)) from None
        except EpisodeVideoMissing as exc:
            raise LabelRefused(409, str(exc)) from None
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
