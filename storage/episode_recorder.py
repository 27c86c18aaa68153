"""Record simulated (or replayed) episodes into a LeRobot dataset and the SQLite index.

Used by ``reflex-station collect``: each episode's ``FrameRecord``s (``controller.sim.episode``) become
``station_features`` frames; after ``save_episode`` the episode is indexed with its tactile summary
and the simulator's suggested outcome. The producer here runs faster than real time, so it waits for
encoder room instead of dropping frames (``DatasetWriter.wait_for_room``); the live station never
waits and counts refusals instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from storage.errors import DatasetError
from storage.features import station_features, station_frame
from storage.metadata import CollectionMode, EpisodeMetadata
from storage.writer import DatasetWriter, EpisodeReport

ROOM_TIMEOUT_S = 30.0
"""How long a faster-than-real-time producer waits for an encoder before giving up on the episode."""


@dataclass(frozen=True, slots=True)
class RecordedEpisode:
    """What one saved episode became: its index in the dataset and the writer's report."""

    episode_index: int
    report: EpisodeReport
    skipped_frames: int


@dataclass(slots=True)
class _Open:
    task: str
    metadata: EpisodeMetadata
    fn_min: list[float] = field(default_factory=list)
    skipped: int = 0
    pending: dict[str, Any] | None = None


class EpisodeRecorder:
    """Dataset writer + index for a series of episodes (one dataset, appended across runs)."""

    def __init__(self, dataset_root: Path, index_url: str | None = None, *, tactile_video: bool = True,
                 image_shape: tuple[int, int, int] = (480, 640, 3),
                 tactile_shape: tuple[int, int, int] = (240, 320, 3)) -> None:
        from storage.features import reflex_state_names
        from storage.recovery import recover_dataset, sync_index

        self.root = Path(dataset_root)
        recover_dataset(self.root)  # an episode a crash or kill left in staging
        self._writer = DatasetWriter(
            self.root, station_features(tactile_video, image_shape, tactile_shape),
            enums={"reflex.state": list(reflex_state_names())},
        )
        self._tactile_video = tactile_video
        self._index = None
        if index_url is not None:
            from storage.index.schema import open_index

            self._index = open_index(index_url)
            sync_index(self._index, self.root)  # saved (or recovered) but never indexed
        self._open: _Open | None = None

    # --- episode lifecycle ------------------------------------------------------------------------

    @property
    def next_episode_index(self) -> int:
        """The index the next ``start`` gives (episodes are numbered in save order)."""
        return self._writer.total_episodes

    def start(self, task: str, mode: str, *, operator: str, object_name: str, condition: str, seed: int,
              station_config: dict[str, Any] | None = None, extra: dict[str, Any] | None = None) -> int:
        metadata = EpisodeMetadata(
            collection_mode=CollectionMode(mode), operator=operator, object_name=object_name,
            condition=condition, seed=seed, station_config=station_config or {}, extra=extra or {},
        )
        index = self._writer.start_episode(task, metadata)
        self._open = _Open(task, metadata)
        return index

    def add(self, record: Any) -> bool:
        """Add one ``FrameRecord``; returns False (counted) when it has no images or valid metrics.

        The action of a frame is the follower state of the NEXT frame (realized action), so each
        frame is held back one step and written when its successor arrives.
        """
        ep = self._require_open()
        cameras = {name: frame for name, frame in record.images.items()
                   if self._tactile_video or not name.startswith("tactile")}
        # Frames before the sensors have produced valid metrics (or with a failed sensor) are not
        # recorded: NaN rows would poison the dataset statistics that training normalizes with.
        if record.tactile is None or not record.tactile.valid or any(f is None for f in cameras.values()):
            ep.skipped += 1
            return False
        leader_cmd = [math.degrees(v) for v in record.leader.joints_rad] + [record.leader_gripper_mm]
        frame = station_frame(state=record.state, action=record.state, leader_command=leader_cmd,
                              metrics=record.tactile, reflex_state=record.controller_state,
                              cameras=cameras, t_s=record.t_s)
        if ep.pending is not None:
            ep.pending["action"] = np.asarray(record.state, dtype=np.float32)
            self._write(ep, ep.pending)
        ep.pending = frame
        return True

    def save(self, suggested: dict[str, Any] | None = None) -> RecordedEpisode:
        """Make the episode durable, then index it (``suggested``: the simulator's outcome fields)."""
        ep = self._require_open()
        if ep.pending is not None:
            self._write(ep, ep.pending)
            ep.pending = None
        report = self._writer.save_episode(extra_metadata=suggested)
        self._open = None
        if self._index is not None:
            self._index_episode(report, ep, suggested or {})
        return RecordedEpisode(report.episode_index, report, ep.skipped)

    def discard(self) -> None:
        if self._open is not None:
            self._writer.discard_episode()
            self._open = None

    def close(self) -> None:
        self.discard()
        self._writer.close()
        if self._index is not None:
            self._index.close()

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- internals --------------------------------------------------------------------------------

    def _require_open(self) -> _Open:
        if self._open is None:
            raise DatasetError("no episode is open (call start first)")
        return self._open

    def _write(self, ep: _Open, frame: dict[str, Any]) -> None:
        if not self._writer.wait_for_room(ROOM_TIMEOUT_S):
            raise DatasetError(f"video encoders made no progress for {ROOM_TIMEOUT_S:.0f} s")
        result = self._writer.add_frame(frame)
        if not result.accepted:  # only possible if an encoder failed meanwhile
            raise DatasetError(f"frame refused by {', '.join(result.refused_streams)}")
        ep.fn_min.append(float(frame["tactile.fn_min"][0]))

    def _index_episode(self, report: EpisodeReport, ep: _Open, suggested: dict[str, Any]) -> None:
        meta = ep.metadata
        metadata = {"mode": CollectionMode(meta.collection_mode).value, "operator": meta.operator,
                    "object": meta.object_name, "condition": meta.condition, "seed": meta.seed, **suggested}
        assert self._index is not None
        index_saved_episode(self._index, self.root, report.episode_index, report.length, ep.task, metadata,
                            ep.fn_min, report.refused_frames)


def index_saved_episode(index: Any, root: Path, episode_index: int, length: int, task: str,
                        metadata: dict[str, Any], fn_min: Any, dropped_frames: int) -> None:
    """Add (or update) one saved episode's index row, with its tactile summary from ``fn_min``.

    ``metadata`` holds mode, operator, object, condition, seed and optionally the simulator's
    ``suggested_outcome`` / ``suggested_deformation``; ``index`` is an open ``IndexDB``.
    """
    from storage.index.reindex import EpisodeRecord, ensure_dataset, index_episode, read_dataset_info

    info = read_dataset_info(root)
    record = EpisodeRecord(index=episode_index, length=length, fps=info.fps, task=task, metadata=metadata,
                           fn_min=np.asarray(fn_min, dtype=np.float64), dropped_frames=dropped_frames)
    with index.transaction() as session:
        dataset = ensure_dataset(session, root, info)
        index_episode(session, dataset, record)
