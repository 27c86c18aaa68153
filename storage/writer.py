"""Streaming, crash-safe recorder of LeRobot v3.0 episodes (``DatasetWriter``).

Recording: ``start_episode`` opens one ``StreamEncoder`` per camera and a ``RowLog`` in the episode's
staging directory. ``add_frame`` validates the frame, hands each image to its encoder queue and
appends the row in memory — it never waits: when any encoder queue is full the WHOLE frame is refused
(no row, no image in any stream, so rows and video frames stay aligned), ``FrameResult.accepted`` is
False, and the refusal is counted per stream and reported in the episode report and its sidecar
record. Camera sequence numbers and host times are stored per frame, so camera-side drops and
repeats are reported too.

Encoders: by default they run in the writer's encoder process (``storage.encoder_process``, started
with the writer; the queue is its shared-memory slots); ``VideoConfig.own_process=False`` keeps them
on threads of this process.

Saving: encoders are drained and closed, then ``storage.commit`` writes the final files into staging
and links them into the live layout, replacing info.json last. When ``save_episode`` returns the
episode is durable; nothing saved before is rewritten. A kill -9 at any moment leaves every saved
episode loadable; the interrupted one is recovered or discarded by ``fsck --repair``.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from storage import layout, tables
from storage.atomic import dumps_json, make_dirs, replace_json_atomic, sync_new_dirs
from storage.commit import EpisodeBundle, apply_commit, prepare_commit
from storage.dataset import DatasetState, info_dict, load_info, load_state, read_json
from storage.encoder_process import EncoderProcess, ProcessStreamEncoder
from storage.errors import (
    DatasetError,
    DatasetLockedError,
    DiskFullError,
    EncoderError,
    EpisodeIndexError,
    FeatureMismatchError,
    FrameError,
    NeedsRepairError,
    NotADatasetError,
    NotRecordingError,
    storage_error,
)
from storage.features import (
    DEFAULT_FEATURES,
    HOST_TIME_KEY,
    FeatureSpec,
    check_image,
    check_value,
    info_features,
    same_schema,
    validate_specs,
)
from storage.metadata import EpisodeMetadata, software_version
from storage.staging import (
    COMMIT_DIR,
    COMMIT_MANIFEST,
    RECORDING,
    ROWS,
    RowLog,
    recording_record,
    staged_episode_dirs,
    video_staging_name,
)
from storage.stats import ImageStats
from storage.video import StreamEncoder, VideoConfig

MAX_LISTED_REFUSALS = 1000
DEFAULT_FPS = 30


@dataclass(frozen=True, slots=True)
class FrameResult:
    """What ``add_frame`` did: ``accepted`` with its ``frame_index``, or refused and why."""

    accepted: bool
    frame_index: int | None
    refused_streams: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class CameraReport:
    """Camera-side continuity of one stream over an episode, from its sequence numbers / host times."""

    dropped: int
    repeated: int
    out_of_order: int
    max_interval_s: float | None

    @staticmethod
    def of(seq: np.ndarray | None, t: np.ndarray | None) -> CameraReport:
        dropped = repeated = backwards = 0
        if seq is not None and len(seq) > 1:
            d = np.diff(seq.astype(np.int64))
            dropped = int((d[d > 1] - 1).sum())
            repeated = int((d == 0).sum())
            backwards = int((d < 0).sum())
        max_dt = float(np.diff(t).max()) if t is not None and len(t) > 1 else None
        return CameraReport(dropped, repeated, backwards, max_dt)


@dataclass(frozen=True)
class EpisodeReport:
    """How the recording of one episode went. ``refused_frames`` were never written (encoder queue
    full or encoder failed); ``refused_at_frame`` lists where (the frame_index they would have had,
    first 1000); ``late_frames`` counts host-time gaps above 1.5 frame periods."""

    episode_index: int
    task: str
    length: int
    duration_s: float
    refused_frames: int
    refused_by_stream: dict[str, int]
    refused_at_frame: tuple[int, ...]
    max_queue_depth: dict[str, int]
    cameras: dict[str, CameraReport]
    late_frames: int
    staging_row_error: str | None = None
    stop_to_durable_s: float | None = None
    recovered: bool = False

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["refused_at_frame"] = list(self.refused_at_frame)
        return out

    @property
    def dropped_camera_frames(self) -> int:
        return sum(c.dropped for c in self.cameras.values())


@dataclass(frozen=True, slots=True)
class RecordingStatus:
    episode_index: int | None
    frames: int
    refused_frames: int
    queue_depths: dict[str, int]


@dataclass
class _Episode:
    index: int
    task: str
    metadata: EpisodeMetadata
    staging: Path
    encoders: dict[str, StreamEncoder | ProcessStreamEncoder]
    image_stats: dict[str, ImageStats]
    rowlog: RowLog
    started_s: float
    columns: dict[str, list[np.ndarray]] = field(default_factory=dict)
    flushed: int = 0
    length: int = 0
    refused: int = 0
    refused_at: list[int] = field(default_factory=list)
    refused_by_stream: dict[str, int] = field(default_factory=dict)
    finished: dict[str, Any] | None = None  # encoder results once stopped
    stopping: bool = False


def _is_camera_frame(value: Any) -> bool:
    return hasattr(value, "image") and hasattr(value, "seq") and hasattr(value, "t_host_s")


class DatasetWriter:
    """Create or reopen a dataset at ``root`` and record episodes into it.

    ``features`` is required to create a dataset; when reopening it must match the dataset's own
    (or be None). ``fps`` (default 30 when creating) must match too when given. A root that exists,
    is not empty and is not a dataset is an error; so is a dataset left in need of repair (run
    ``reflex-station fsck ROOT --repair``), unless ``repair=True`` runs that repair first.
    ``enums`` maps a feature to its code → name list (stored in the sidecar). ``clock`` is the
    monotonic clock used for report timings.
    """

    def __init__(self, root: str | os.PathLike[str], features: Mapping[str, FeatureSpec] | None = None, *,
                 fps: int | None = None, robot_type: str | None = "piper", video: VideoConfig | None = None,
                 enums: Mapping[str, list[str] | tuple[str, ...]] | None = None, repair: bool = False,
                 min_free_bytes: int = 64 << 20, flush_rows_every: int = 30, image_stats_every: int = 3,
                 copy_images: bool = True, clock: Callable[[], float] = time.monotonic,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.root = Path(root)
        self.video = video or VideoConfig()
        self.video.validate()
        if fps is not None and (isinstance(fps, bool) or not isinstance(fps, int) or fps <= 0):
            raise DatasetError(f"fps must be a positive int, got {fps!r}")
        self._clock = clock
        self._wall = wall_clock
        self._min_free = min_free_bytes
        self._flush_every = max(1, flush_rows_every)
        self._stats_every = image_stats_every
        self._copy = copy_images
        self._lock = threading.Lock()
        self._rebuild_lock = threading.Lock()  # one trash / restore rebuild at a time
        self._episode: _Episode | None = None
        self._lock_fd: int | None = None
        self._encoder_process: EncoderProcess | None = None  # own_process: started with the writer
        tables.warm_up()  # at open, not in the first episode's frame batches (see warm_up)

        exists = (self.root / layout.INFO_PATH).is_file()
        if not exists:
            if features is None:
                raise NotADatasetError(f"{self.root}: no dataset here, and no features given to create one")
            self._check_creatable()
        self._acquire_lock()
        try:
            if exists:
                self._state = self._open(features, fps, repair)
            else:
                self._state = self._create(dict(features or {}), fps or DEFAULT_FPS, robot_type, enums or {})
        except BaseException:
            self._release_lock()
            raise
        self._features = self._state.features
        self._videos = {k: s for k, s in self._features.items() if s.is_video}
        if self._videos and self.video.own_process:
            # Start the encoder worker now, in the background (it boots while the caller prepares),
            # so the first episode does not wait for an interpreter start-up.
            with contextlib.suppress(Exception):  # start_episode retries, and reports a failure
                self._encoder_process = self._new_encoder_process()
        self._host_key = HOST_TIME_KEY if HOST_TIME_KEY in self._features else None
        timing = [s.seq_key for s in self._videos.values()] + [s.time_key for s in self._videos.values()]
        self._from_frame = {k for k in timing if k}

    # --- dataset lifecycle ------------------------------------------------------------------------------

    def _check_creatable(self) -> None:
        root = self.root
        if root.exists() and not root.is_dir():
            raise NotADatasetError(f"{root}: exists and is not a directory")
        if root.is_dir():
            leftovers = {p.name for p in root.iterdir()} - {layout.STAGING_DIR, layout.LOCK_PATH, "meta"}
            meta = root / "meta"  # an interrupted create leaves at most the sidecar and temp files
            meta_ok = not meta.exists() or all(
                p.name == "reflex_station.json" or (p.name.startswith(".") and ".tmp-" in p.name)
                for p in meta.iterdir())
            if leftovers or not meta_ok:
                raise NotADatasetError(f"{root}: directory is not empty and is not a LeRobot v3.0 or "
                                       "Reflex Station dataset; refusing to write into it")
        try:
            created = make_dirs(root / "meta")
            probe = root / f".write-probe-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
            sync_new_dirs(created)
        except OSError as exc:
            raise storage_error(exc, f"preparing {root}") from exc

    def _acquire_lock(self) -> None:
        try:
            fd = os.open(self.root / layout.LOCK_PATH, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise storage_error(exc, f"opening {self.root / layout.LOCK_PATH}") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise DatasetLockedError(f"{self.root}: another writer or fsck --repair has it open") from None
        self._lock_fd = fd

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
                os.close(self._lock_fd)
            self._lock_fd = None

    def _create(self, features: dict[str, FeatureSpec], fps: int, robot_type: str | None,
                enums: Mapping[str, Any]) -> DatasetState:
        validate_specs(features)
        for key in enums:
            if key not in features:
                raise FeatureMismatchError(f"enum for unknown feature {key!r}")
        videos = {k: self.video.info(s.shape[0], s.shape[1], fps) for k, s in features.items() if s.is_video}
        sidecar = {
            "format": layout.SIDECAR_FORMAT,
            "version": layout.SIDECAR_VERSION,
            "software_version": software_version(),
            "created_wall_s": self._wall(),
            "enums": {k: list(v) for k, v in enums.items()},
            "camera_timing": {k: {"seq_key": s.seq_key, "time_key": s.time_key}
                              for k, s in features.items() if s.is_video},
            "host_time_key": HOST_TIME_KEY if HOST_TIME_KEY in features else None,
            "video": _video_json(self.video),
        }
        info = info_dict(fps=fps, features_info=info_features(features, videos), total_episodes=0,
                         total_frames=0, total_tasks=0, robot_type=robot_type, has_video=bool(videos))
        replace_json_atomic(self.root / layout.SIDECAR_PATH, sidecar)
        replace_json_atomic(self.root / layout.INFO_PATH, info)  # last: marks a dataset
        return load_state(self.root)

    def _open(self, features: Mapping[str, FeatureSpec] | None, fps: int | None,
              repair: bool) -> DatasetState:
        from storage import fsck

        state = load_state(self.root)
        if features is not None:
            diff = same_schema(dict(features), state.features)
            if diff:
                raise FeatureMismatchError(f"{self.root}: features differ from the dataset's ({diff})")
        if fps is not None and state.fps != fps:
            raise FeatureMismatchError(f"{self.root}: dataset records at {state.fps} fps, not {fps}")
        pending = fsck.check(self.root, deep=False)
        if not pending.clean:
            if not repair:
                raise NeedsRepairError(f"{self.root}: needs repair (run `reflex-station fsck {self.root} "
                                       f"--repair`): " + "; ".join(pending.problems))
            fsck.repair(self.root, locked=True)
            state = load_state(self.root)
        if state.sidecar is None:  # a plain lerobot dataset: adopt it (an added file, nothing rewritten)
            sidecar = {"format": layout.SIDECAR_FORMAT, "version": layout.SIDECAR_VERSION,
                       "software_version": software_version(), "created_wall_s": self._wall(),
                       "adopted": True, "enums": {}, "camera_timing": {}, "host_time_key": None,
                       "video": _video_json(self.video)}
            replace_json_atomic(self.root / layout.SIDECAR_PATH, sidecar)
            state.sidecar = sidecar
        return state

    def close(self) -> None:
        """Discard an unsaved episode (if any) and release the dataset."""
        if self._episode is not None:
            self.discard_episode()
        with self._rebuild_lock:  # a delete / restore rebuild in another thread finishes first
            if self._encoder_process is not None:
                self._encoder_process.close()
                self._encoder_process = None
            self._release_lock()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def features(self) -> dict[str, FeatureSpec]:
        return dict(self._features)

    @property
    def fps(self) -> int:
        return self._state.fps

    @property
    def total_episodes(self) -> int:
        return self._state.total_episodes

    @property
    def total_frames(self) -> int:
        return self._state.total_frames

    # --- recording ----------------------------------------------------------------------------------------

    def start_episode(self, task: str, metadata: EpisodeMetadata | None = None) -> int:
        """Begin recording the next episode; returns its index."""
        if not isinstance(task, str) or not task.strip():
            raise DatasetError("an episode needs a non-empty task text")
        meta = metadata or EpisodeMetadata()
        meta_json = meta.to_json()
        with self._lock:
            if self._episode is not None:
                raise NotRecordingError(f"episode {self._episode.index} is still in progress")
            self._check_free_space(self._min_free)
            index = self._state.total_episodes
            staging = layout.staging_episode_dir(self.root, index)
            if staging.exists():
                raise NeedsRepairError(f"{staging} exists: run `reflex-station fsck {self.root} --repair`")
            # Everything that can refuse the episode (e.g. metadata that is no UTF-8 text) is checked
            # before staging exists: a refused start leaves nothing behind.
            try:
                record_bytes = dumps_json(recording_record(
                    episode_index=index, task=task, metadata=meta_json, fps=self.fps,
                    video=_video_json(self.video), started_wall_s=self._wall()))
            except (TypeError, ValueError) as exc:
                raise DatasetError(f"episode metadata cannot be stored: {exc}") from exc
            try:
                make_dirs(staging)
                (staging / RECORDING).write_bytes(record_bytes)
            except OSError as exc:
                shutil.rmtree(staging, ignore_errors=True)
                raise storage_error(exc, f"creating {staging}") from exc
            encoders: dict[str, StreamEncoder | ProcessStreamEncoder] = {}
            stats: dict[str, ImageStats] = {}
            try:
                for key, spec in self._videos.items():
                    h, w = spec.shape[0], spec.shape[1]
                    stats[key] = ImageStats(h, w, self._stats_every)
                    encoders[key] = self._open_encoder(key, staging / video_staging_name(key), h, w,
                                                       stats[key])
                rowlog = RowLog(staging / ROWS, self._features)
            except Exception as exc:
                for enc in encoders.values():
                    enc.abort()
                shutil.rmtree(staging, ignore_errors=True)
                if isinstance(exc, OSError):
                    raise storage_error(exc, f"starting episode in {staging}") from exc
                raise EncoderError(f"cannot start the video encoders: {exc}") from exc
            self._episode = _Episode(index, task, meta, staging, encoders, stats, rowlog, self._clock(),
                                     columns={k: [] for k, s in self._features.items() if not s.is_video},
                                     refused_by_stream={k: 0 for k in encoders})
            return index

    def _open_encoder(self, key: str, path: Path, height: int, width: int,
                      stats: ImageStats) -> StreamEncoder | ProcessStreamEncoder:
        if not self.video.own_process:
            return StreamEncoder(key, path, height, width, self.fps, self.video, stats)
        process = self._encoder_process
        if process is not None and not process.alive:
            process.close()
            process = None
        if process is None:
            process = self._encoder_process = self._new_encoder_process()
        return process.open_stream(key, path, height, width, self.fps, self.video, stats)

    def _new_encoder_process(self) -> EncoderProcess:
        shapes = {k: s.shape for k, s in self._videos.items()}
        return EncoderProcess(shapes, self.video.queue_frames, lock_fd=self._lock_fd, nice=self.video.nice)

    def _validate(self, frame: Mapping[str, Any]
                  ) -> tuple[dict[str, np.ndarray], dict[str, tuple[np.ndarray, bool]]]:
        if not isinstance(frame, Mapping):
            raise FrameError(f"a frame is a mapping of feature name to value, got {type(frame).__name__}")
        unknown = [k for k in frame if k not in self._features]
        if unknown:
            reserved = [k for k in unknown if k in DEFAULT_FEATURES or k == "task"]
            if reserved:
                raise FrameError(f"{reserved} are filled by the writer and must not be in a frame")
            raise FrameError(f"unknown features {unknown} (the dataset has {list(self._features)})")
        values: dict[str, np.ndarray] = {}
        images: dict[str, tuple[np.ndarray, bool]] = {}
        for key, spec in self._videos.items():
            if key not in frame:
                raise FrameError(f"frame lacks video feature {key!r}")
            value = frame[key]
            if _is_camera_frame(value):
                images[key] = (check_image(key, spec, value.image), True)  # controller Frames are BGR
                if spec.seq_key and spec.seq_key not in frame:
                    values[spec.seq_key] = np.array([value.seq], dtype=np.int64)
                if spec.time_key and spec.time_key not in frame:
                    values[spec.time_key] = np.array([value.t_host_s], dtype=np.float64)
            else:
                images[key] = (check_image(key, spec, value), False)
        for key, spec in self._features.items():
            if spec.is_video or key in values:
                continue
            if key not in frame:
                hint = " (pass a controller Frame for the camera, or the value itself)" \
                    if key in self._from_frame else ""
                raise FrameError(f"frame lacks feature {key!r}{hint}")
            values[key] = check_value(key, spec, frame[key])
        return values, images

    def add_frame(self, frame: Mapping[str, Any]) -> FrameResult:
        """Record one frame without waiting. Raises ``FrameError`` for a malformed frame (nothing is
        recorded) and ``NotRecordingError`` outside an episode; returns ``accepted=False`` (counted,
        reported) when an encoder cannot take the frame right now."""
        values, images = self._validate(frame)
        with self._lock:
            ep = self._episode
            if ep is None or ep.stopping:
                raise NotRecordingError("no episode is being recorded (call start_episode)")
            full = tuple(k for k, enc in ep.encoders.items() if not enc.has_room())
            if full:
                ep.refused += 1
                if len(ep.refused_at) < MAX_LISTED_REFUSALS:
                    ep.refused_at.append(ep.length)
                for k in full:
                    ep.refused_by_stream[k] += 1
                    ep.encoders[k].refused += 1
                return FrameResult(False, None, full)
            index = ep.length
            for key, (image, bgr) in images.items():
                encoder = ep.encoders[key]
                copy = self._copy and not getattr(encoder, "copies_input", False)  # a slot is a copy
                encoder.offer(index, image.copy() if copy else image, bgr)
            for key, value in values.items():
                ep.columns[key].append(value.copy())
            ep.length += 1
            if ep.length - ep.flushed >= self._flush_every:
                ep.rowlog.append({k: v[ep.flushed:ep.length] for k, v in ep.columns.items()})
                ep.flushed = ep.length
            return FrameResult(True, index)

    def wait_for_room(self, timeout_s: float, poll_s: float = 0.002) -> bool:
        """Block until every encoder can take a frame (True) or ``timeout_s`` passes (False).

        For producers that run faster than real time (headless simulation, curation): they may wait
        for the encoders. The real-time loop and camera threads never call this; they use
        ``add_frame`` alone and see refusals counted.
        """
        deadline = self._clock() + timeout_s
        while True:
            with self._lock:
                ep = self._episode
                if ep is None or all(enc.has_room() for enc in ep.encoders.values()):
                    return True
            if self._clock() >= deadline:
                return False
            time.sleep(poll_s)

    def recording_status(self) -> RecordingStatus:
        with self._lock:
            ep = self._episode
            if ep is None:
                return RecordingStatus(None, 0, 0, {})
            return RecordingStatus(ep.index, ep.length, ep.refused,
                                   {k: e.queue_depth() for k, e in ep.encoders.items()})

    def _stop(self, ep: _Episode) -> dict[str, Any]:
        """Drain and close encoders and the row log (once)."""
        if ep.finished is None:
            for enc in ep.encoders.values():
                enc.close_input()  # all encoders drain in parallel, then join each
            results = {k: enc.wait() for k, enc in ep.encoders.items()}
            if ep.length > ep.flushed:
                ep.rowlog.append({k: v[ep.flushed:ep.length] for k, v in ep.columns.items()})
                ep.flushed = ep.length
            ep.rowlog.close()
            ep.finished = results
        return ep.finished

    def save_episode(self, extra_metadata: Mapping[str, Any] | None = None) -> EpisodeReport:
        """Stop recording and make the episode durable; returns its report.

        ``extra_metadata`` is merged into the episode metadata's ``extra`` (facts known only at the
        end, such as the simulator's suggested outcome). On ``StorageError`` (e.g. disk full) nothing
        saved is touched and the episode stays pending: free space and call ``save_episode`` again, or
        ``discard_episode``.
        """
        t0 = self._clock()
        with self._lock:
            ep = self._episode
            if ep is None:
                raise NotRecordingError("no episode to save")
            if extra_metadata:
                merged = replace(ep.metadata, extra={**ep.metadata.extra, **extra_metadata})
                merged.to_json()  # refuses non-JSON values before anything is stopped
                ep.metadata = merged
            ep.stopping = True
        results = self._stop(ep)
        errors = {k: r.error for k, r in results.items() if r.error}
        for r in results.values():
            if r.os_error is not None:  # e.g. the disk filled up while recording
                raise storage_error(r.os_error, f"encoding {r.key}; discard the episode")
        if errors:
            raise EncoderError(f"video encoding failed ({errors}); discard the episode")
        if ep.length == 0:
            raise DatasetError("the episode has no frames; discard it instead")
        short = {k: r.frames for k, r in results.items() if r.frames != ep.length}
        if short:
            raise EncoderError(f"encoders wrote {short} frames for {ep.length} rows; discard the episode")
        columns = {k: np.stack(v) for k, v in ep.columns.items()}
        report = self._report(ep, columns, results)
        record = {"episode_index": ep.index, "task": ep.task, "length": ep.length,
                  "metadata": ep.metadata.to_json(), "report": report.to_json(),
                  "video": _video_json(self.video), "saved_wall_s": self._wall()}
        bundle = EpisodeBundle(ep.index, ep.task, ep.length, columns,
                               {k: r.path for k, r in results.items()},
                               {k: s.result() for k, s in ep.image_stats.items()}, record)
        estimate = sum(r.path.stat().st_size for r in results.values()) + 2 * sum(
            c.nbytes for c in columns.values()) + (1 << 20)
        if not (ep.staging / COMMIT_DIR / COMMIT_MANIFEST).is_file():
            self._check_free_space(estimate)
            try:
                prepare_commit(self._state, ep.staging, bundle)
            except OSError as exc:
                raise storage_error(exc, f"saving episode {ep.index}") from exc
        # A retry after a failed apply resumes the same prepared commit (never re-prepares it).
        apply_commit(self.root, ep.staging)
        with self._lock:
            self._episode = None
        self._state = load_state(self.root)
        return _with_timing(report, self._clock() - t0)

    def discard_episode(self) -> None:
        """Drop the episode in progress (nothing of it reaches the dataset)."""
        with self._lock:
            ep = self._episode
            if ep is None:
                raise NotRecordingError("no episode to discard")
            if (ep.staging / COMMIT_DIR / COMMIT_MANIFEST).is_file():
                raise NeedsRepairError(f"episode {ep.index} is already half committed: call save_episode "
                                       f"again or run `reflex-station fsck {self.root} --repair`")
            ep.stopping = True
        if ep.finished is None:
            for enc in ep.encoders.values():
                enc.abort()
            ep.rowlog.close()
        shutil.rmtree(ep.staging, ignore_errors=True)
        with self._lock:
            self._episode = None

    def _report(self, ep: _Episode, columns: Mapping[str, np.ndarray],
                results: Mapping[str, Any]) -> EpisodeReport:
        cams = {}
        for key, spec in self._videos.items():
            seq = columns[spec.seq_key].reshape(-1) if spec.seq_key else None
            t = columns[spec.time_key].reshape(-1) if spec.time_key else None
            cams[key] = CameraReport.of(seq, t)
        late = 0
        if self._host_key is not None and ep.length > 1:
            dt = np.diff(columns[self._host_key].reshape(-1))
            late = int((dt > 1.5 / self.fps).sum())
        return EpisodeReport(
            episode_index=ep.index, task=ep.task, length=ep.length, duration_s=ep.length / self.fps,
            refused_frames=ep.refused, refused_by_stream=dict(ep.refused_by_stream),
            refused_at_frame=tuple(ep.refused_at),
            max_queue_depth={k: r.max_queue_depth for k, r in results.items()}, cameras=cams,
            late_frames=late, staging_row_error=None if ep.rowlog.error is None else str(ep.rowlog.error))

    def _check_free_space(self, needed: int) -> None:
        try:
            free = shutil.disk_usage(self.root).free
        except OSError as exc:
            raise storage_error(exc, f"checking free space of {self.root}") from exc
        if free < needed:
            raise DiskFullError(f"{self.root}: {free >> 20} MiB free, {needed >> 20} MiB needed")

    # --- episode operations ---------------------------------------------------------------------------

    def _check_index(self, episode: int) -> int:
        if isinstance(episode, bool) or not isinstance(episode, int | np.integer):
            raise EpisodeIndexError(f"episode index must be an int, got {type(episode).__name__}")
        if not 0 <= int(episode) < self._state.total_episodes:
            raise EpisodeIndexError(f"no episode {episode}: the dataset has episodes "
                                    f"0..{self._state.total_episodes - 1}" if self._state.total_episodes
                                    else f"no episode {episode}: the dataset is empty")
        return int(episode)

    def deleted_episodes(self) -> dict[int, dict[str, Any]]:
        """Pending deletes: marked, not yet moved to the trash (an episode was recording)."""
        return load_deleted(self.root)

    def _busy_locked(self) -> bool:
        return self._episode is not None or bool(staged_episode_dirs(self.root))

    def mark_deleted(self, episode: int, reason: str = "") -> None:
        """The quick half of a delete: the mark (out of queues, screening and training at once)."""
        with self._lock:
            e = self._check_index(episode)
            deleted = load_deleted(self.root)
            deleted[e] = {"deleted_wall_s": self._wall(), "reason": reason}
            _write_deleted(self.root, deleted)

    def delete_episode(self, episode: int, reason: str = "") -> bool:
        """Delete: mark the episode, then move it out of the LeRobot files into the trash
        (``storage.trash``). Returns whether it left them now (False: an episode is being recorded;
        ``apply_pending_deletes`` after its save, or start-up recovery, does it)."""
        self.mark_deleted(episode, reason)
        return self.apply_pending_deletes()

    def _swap_locked(self, prepared: Any, before_swap: Any) -> Any:
        """The exchange, under the writer's lock: quick (the tree is fsync'd and its state loaded)."""
        fd = prepared.commit(before_swap)
        self._release_lock()
        self._lock_fd = fd  # the new tree's lock, taken before the swap
        old, self._encoder_process = self._encoder_process, None  # it holds the old tree's lock
        self._state = prepared.state
        if self._videos and self.video.own_process and old is not None:
            with contextlib.suppress(Exception):  # a warm worker again, as at open (start_episode retries)
                self._encoder_process = self._new_encoder_process()
        return old

    def apply_pending_deletes(self, before_swap: Any = None,
                              ready: Callable[[], bool] | None = None) -> bool:
        """Move every marked episode to the trash unless an episode is recording / staged (or
        ``ready()``, the owner's own check, says no); returns whether no mark is left pending. The
        rebuild runs without the writer's lock (recording may start meanwhile); the exchange happens
        only if nothing changed since, else the marks wait for the next call."""
        from storage.trash import pending_marks, prepare_trash

        def busy() -> bool:
            return self._busy_locked() or (ready is not None and not ready())

        with self._rebuild_lock:
            with self._lock:
                if busy():
                    return not pending_marks(self.root, self._state, load_deleted(self.root))
                state, marks = self._state, load_deleted(self.root)
            prepared = prepare_trash(self.root, state, marks, self._wall)
            if prepared is None:
                return True
            with self._lock:
                if (busy() or load_deleted(self.root) != marks
                        or load_info(self.root)["total_episodes"] != state.total_episodes):
                    prepared.abandon()
                    return False
                old = self._swap_locked(prepared, before_swap)
            prepared.finish()
        if old is not None:
            old.close()
        return True

    def restore_episode(self, episode: int) -> None:
        """Clear the mark of a pending delete (one still in the LeRobot files)."""
        with self._lock:
            e = self._check_index(episode)
            deleted = load_deleted(self.root)
            if e not in deleted:
                raise EpisodeIndexError(f"episode {e} is not deleted")
            del deleted[e]
            _write_deleted(self.root, deleted)

    def restore_trashed(self, slot: int, before_swap: Any = None) -> int:
        """Bring trashed episode ``slot`` back as the last episode; returns its new index. Refused
        while an episode is being recorded (it would take that episode's index)."""
        from storage.trash import prepare_restore

        busy = DatasetError("an episode is being recorded or saved; restore after it is saved")
        with self._rebuild_lock:
            with self._lock:
                if self._busy_locked():
                    raise busy
                state = self._state
            prepared = prepare_restore(self.root, state, slot, self._wall)
            with self._lock:
                if self._busy_locked() or load_info(self.root)["total_episodes"] != state.total_episodes:
                    prepared.abandon()
                    raise busy
                old = self._swap_locked(prepared, before_swap)
            prepared.finish()
        if old is not None:
            old.close()
        return state.total_episodes

    def trash(self) -> list[Any]:
        from storage.trash import list_trash

        return list_trash(self.root)

    def purge_deleted(self) -> Any:
        """Empty the trash for good, pending deletes first (``storage.trash.PurgeReport``); refused
        while an episode is being recorded."""
        from storage.trash import PurgeReport, empty_trash, load_compactions, remove_trash_leftovers

        with self._rebuild_lock, self._lock:
            if self._episode is not None:
                raise DatasetError(f"episode {self._episode.index} is being recorded; purge after it "
                                   "is saved or discarded")
            before = len(load_compactions(self.root))
        if not self.apply_pending_deletes():
            raise DatasetError("an episode is being recorded; purge after it is saved or discarded")
        with self._rebuild_lock:
            with self._lock:
                history = load_compactions(self.root)
                trashed = next((c for c in history[before:] if c.kind == "trash"), None)
                items, c = empty_trash(self.root, self._wall, sweep=False)
            remove_trash_leftovers(self.root)  # the files, after the lock
        return PurgeReport(self.root, trashed, tuple(items), c)


def load_deleted(root: Path) -> dict[int, dict[str, Any]]:
    path = root / layout.DELETED_PATH
    if not path.is_file():
        return {}
    data = read_json(path)
    return {int(k): v for k, v in data.get("deleted", {}).items()}


def _write_deleted(root: Path, deleted: Mapping[int, Any]) -> None:
    path = root / layout.DELETED_PATH
    sync_new_dirs(make_dirs(path.parent))
    replace_json_atomic(path, {"deleted": {str(k): v for k, v in sorted(deleted.items())}})


def _video_json(cfg: VideoConfig) -> dict[str, Any]:
    return {"codec": cfg.codec, "encoder": cfg.encoder_name, "crf": cfg.crf, "preset": cfg.preset,
            "gop": cfg.gop, "pix_fmt": cfg.pix_fmt, "queue_frames": cfg.queue_frames,
            "threads": cfg.threads, "extra_options": dict(cfg.extra_options), "nice": cfg.nice}


def _with_timing(report: EpisodeReport, seconds: float) -> EpisodeReport:
    from dataclasses import replace

    return replace(report, stop_to_durable_s=seconds)

