"""Recording and the episode index of the live station (moved from ``server/runtime.py``).

``RecordingMixin`` is part of ``StationRuntime`` (``server.runtime``): its methods use the runtime's
lock, rig, writer, index and recording state, and are called with the lock held where their name
ends in ``_locked``.
"""

from __future__ import annotations

import logging
import math
import threading
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np

from controller.config_loader import to_mapping
from controller.hardware.interfaces import DeviceError, FollowerState
from controller.loop import StepRecord
from controller.sim.outcome import judge_outcome
from controller.types import TactileMetrics
from server.rig import _Rig
from server.runtime_config import RuntimeConflict

log = logging.getLogger("reflex_station.runtime")


class RecordingMixin:
    # --- recording ----------------------------------------------------------------------------------

    def start_recording(self, task: str, operator: str = "", extra: dict[str, Any] | None = None,
                        mode: str | None = None) -> int:
        """``mode``: the episode's collection mode when not the session's (a policy rollout)."""
        self._join_save()  # before the lock: teleop goes on while the last episode is saved
        with self._lock:
            self._rig_or_conflict()
            self._refuse_if_estopped("start recording")
            if self._recording is not None:
                raise RuntimeConflict(f"episode {self._recording['episode_index']} is already recording")
            if getattr(self, "_purging", False):
                raise RuntimeConflict("a purge of the dataset is running; record when it is done")
            return self._start_recording_locked(task, operator, extra or {}, mode)

    def _start_recording_locked(self, task: str, operator: str, extra: dict[str, Any],
                                mode: str | None = None) -> int:
        from storage.metadata import CollectionMode, EpisodeMetadata

        rig = self._rig
        assert rig is not None
        if not task.strip():
            raise ValueError("task must not be empty")
        condition = "disturbance" if rig.disturbance else "nominal"
        mode = mode or self._mode.value
        meta = EpisodeMetadata(
            collection_mode=CollectionMode(mode),
            operator=operator,
            object_name=rig.object_name,
            condition=condition,
            seed=rig.seed,
            station_config=to_mapping(self.config.station),
            extra=dict(extra),
        )
        self._join_save()  # the writer holds one episode at a time: the last one's save finishes first
        index = self._writer.start_episode(task, meta)
        self._recording = {
            "episode_index": index,
            "task": task,
            "mode": mode,
            "started_wall_s": self._wall(),
            "started_sim_s": rig.station.now_s,
            "frames": 0,
            "skipped": 0,
            "fn_min": [],
            "operator": operator,
            "object": rig.object_name,
            "condition": condition,
            "seed": rig.seed,
        }
        self._pending_frame = None
        return index

    def stop_recording(self) -> dict[str, Any]:
        """Stop and save the open episode; returns its summary."""
        with self._lock:
            if self._recording is None:
                raise RuntimeConflict("nothing is being recorded")
            if self._scripted is not None and self._scripted_record:
                self._scripted = None
                self._last_scripted = {"finished": False, "reason": "stopped by the operator"}
                self._scripted_record = False
            if self._recording["frames"] == 0:
                self._discard_locked()
                raise RuntimeConflict("the episode had no frames yet and was discarded")
            saved = self._begin_save_locked()
        return saved.result()  # the HTTP caller waits for the save; the station does not

    def discard_recording(self) -> None:
        with self._lock:
            if self._recording is None:
                raise RuntimeConflict("nothing is being recorded")
            if self._scripted is not None and self._scripted_record:
                self._stop_scripted("recording discarded")
                return
            self._discard_locked()

    def _discard_locked(self) -> None:
        self._recording = None
        self._pending_frame = None
        self._writer.discard_episode()

    def _save_locked(self) -> dict[str, Any]:
        """Save the open episode and wait for it (shutdown; callers that cannot go on without it)."""
        return self._begin_save_locked().result()

    def _begin_save_locked(self) -> Future[dict[str, Any]]:
        """Close the open episode and save it on its own thread; returns the summary's future.

        The save (the encoders' last frames, the parquet, the commit; about a second) runs without
        the runtime lock, so teleoperation, arming and the stop go on meanwhile. The next recording
        start, a delete or purge, and shutdown wait for it (``_join_save``)."""
        rec = self._recording
        assert rec is not None
        if self._pending_frame is not None:
            self._offer(self._pending_frame)
            self._pending_frame = None
        self._recording = None
        rig = self._rig
        suggested: dict[str, Any] = {}
        if rig is not None and rig.station.world is not None:
            outcome = judge_outcome(rig.station.world)
            suggested = {
                "suggested_outcome": outcome.label.value,
                "suggested_deformation": outcome.deformed,
                "outcome_reasons": list(outcome.reasons),
            }
        log_src = rig.loop.log_path if rig is not None else None
        step_log = None
        if log_src is not None:
            from storage.steplogs import episode_log_name

            step_log = episode_log_name(rec["episode_index"])
        clock = "wall" if rig is not None and rig.station.realtime else "simulated"
        self._join_save()  # one save at a time (a start already waited; this is for safety)
        self._saving = {"episode_index": rec["episode_index"], "since_wall_s": self._wall()}
        future: Future[dict[str, Any]] = Future()
        thread = threading.Thread(target=self._save_worker, name=f"save-episode-{rec['episode_index']}",
                                  args=(rec, suggested, log_src, step_log, clock, future), daemon=True)
        self._save_thread = thread
        thread.start()
        return future

    def _join_save(self, timeout_s: float | None = None) -> None:
        thread = getattr(self, "_save_thread", None)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    def _save_worker(self, rec: dict[str, Any], suggested: dict[str, Any], log_src: Path | None,
                     step_log: str | None, clock: str, future: Future[dict[str, Any]]) -> None:
        # Touches no state the runtime lock guards except by single assignments the status reads.
        try:
            report = self._writer.save_episode(
                extra_metadata=None if step_log is None else {"step_log": step_log})
            if log_src is not None and step_log is not None:
                try:
                    from storage.steplogs import copy_complete_rows

                    copy_complete_rows(log_src, self.dataset_root / step_log)
                except OSError as exc:  # the episode is saved; only its timing log is missing
                    self._errors.append(f"step log of episode {rec['episode_index']} not kept: {exc}")
            summary = {
                "episode_index": rec["episode_index"],
                "task": rec["task"],
                "mode": rec["mode"],
                "frames": report.length,
                "duration_s": report.duration_s,
                "duration_clock": f"dataset time: frames / {self.config.teleop_hz} fps ({clock} clock)",
                "wall_duration_s": self._wall() - rec["started_wall_s"],
                "dropped_frames": report.refused_frames,
                "camera_frames_skipped": report.dropped_camera_frames,
                "skipped_frames": rec["skipped"],
                **suggested,
            }
            try:
                self._index_episode(rec, summary)
            except Exception as exc:  # the episode is durable on disk; `reindex` can repair the index
                self._errors.append(f"indexing episode {rec['episode_index']} failed: {exc}")
                log.error("indexing episode %s failed: %s", rec["episode_index"], exc)
            self._episodes_saved += 1
            self._last_episode = summary
        except BaseException as exc:
            self._saving = None
            future.set_exception(exc)
        else:
            self._saving = None
            future.set_result(summary)

    def _index_episode(self, rec: dict[str, Any], summary: dict[str, Any]) -> None:
        from storage.episode_recorder import index_saved_episode

        meta = {key: rec[key] for key in ("mode", "operator", "object", "condition", "seed")}
        if "suggested_outcome" in summary:
            meta["suggested_outcome"] = summary["suggested_outcome"]
            meta["suggested_deformation"] = summary["suggested_deformation"]
        index_saved_episode(self._index, self.dataset_root, rec["episode_index"], summary["frames"],
                            rec["task"], meta, rec["fn_min"], summary["dropped_frames"])

    def episodes(self) -> list[dict[str, Any]]:
        from sqlalchemy import select

        from storage.index.models import Dataset, Episode

        with self._index.session() as session:
            rows = session.execute(
                select(Episode, Dataset.name)
                .join(Dataset)
                .order_by(Episode.created_at.desc(), Episode.id.desc())
            ).all()
            return [_episode_dict(ep, name) for ep, name in rows]

    def episode(self, episode_id: int) -> dict[str, Any] | None:
        from sqlalchemy import select

        from storage.index.models import Dataset, Episode

        with self._index.session() as session:
            row = session.execute(
                select(Episode, Dataset.name).join(Dataset).where(Episode.id == episode_id)
            ).first()
            if row is None:
                return None
            ep, name = row
            out = _episode_dict(ep, name)
            out["extra"] = dict(ep.extra or {})
            out["labels"] = [
                {"annotator_id": lb.annotator_id, "label": lb.label, "deformation": lb.deformation}
                for lb in ep.labels
            ]
            return out

    # --- deleting and purging episodes (issue #16) ---------------------------------------------------

    def _episode_root(self, episode_id: int) -> tuple[Any, int]:
        from storage.index.models import Episode, EpisodeStatus

        with self._index.session() as session:
            ep = session.get(Episode, episode_id)
            if ep is None:
                raise LookupError(f"no episode with id {episode_id}")
            if ep.status == EpisodeStatus.MISSING.value:
                raise RuntimeConflict(f"episode {episode_id} is not on disk any more (missing or purged)")
            return ep.dataset.root_path, ep.episode_index

    def _with_writer(self, root: Any, action: Any) -> Any:
        """Run ``action(writer)`` with the station's own writer for its dataset (under the runtime
        lock, so no save interleaves), else with a writer opened for the call (409 when locked)."""
        from storage.writer import DatasetWriter

        root = Path(root)
        with self._lock:
            if self._writer is not None and root.resolve() == self.dataset_root.resolve():
                self._join_save()
                return action(self._writer)
        with DatasetWriter(root) as writer:
            return action(writer)

    def set_episode_deleted(self, episode_id: int, deleted: bool, reason: str = "") -> dict[str, Any]:
        """Soft-delete (or restore) an episode: it leaves queues, screening and training; lerobot still
        loads it until a purge. The index's status follows at once."""
        from storage.index.models import Episode, EpisodeStatus

        root, index = self._episode_root(episode_id)
        self._with_writer(root, lambda w: w.delete_episode(index, reason=reason) if deleted
                          else w.restore_episode(index))
        status = EpisodeStatus.DELETED if deleted else EpisodeStatus.ACTIVE

        def mark(session: Any) -> None:
            session.get(Episode, episode_id).status = status.value

        self._index.run(mark)
        return {"id": episode_id, "episode_index": index, "status": status.value}

    def purge_dataset(self, dataset_id: int) -> dict[str, Any]:
        """Physically remove a dataset's soft-deleted episodes (``storage.compact``); the index follows."""
        from storage.index.models import Dataset
        from storage.recovery import sync_index

        with self._index.session() as session:
            ds = session.get(Dataset, dataset_id)
            if ds is None:
                raise LookupError(f"no dataset with id {dataset_id}")
            root = ds.root_path
        if "#purged-" in root:
            raise RuntimeConflict(f"dataset {dataset_id} is the archive of a purge, not a dataset on disk")
        from storage.writer import DatasetWriter

        with self._lock:
            own = self._writer if self._writer is not None and \
                Path(root).resolve() == self.dataset_root.resolve() else None
            if own is not None and self._recording is not None:
                raise RuntimeConflict(f"episode {self._recording['episode_index']} is being recorded; "
                                      "purge after it is saved or discarded")
            if getattr(self, "_purging", False):
                raise RuntimeConflict("a purge is already running")
            self._join_save()
            self._purging = True  # start_recording refuses meanwhile; teleop goes on (lock released)
        try:
            if own is not None:
                report = own.purge_deleted()
            else:
                with DatasetWriter(root) as writer:
                    report = writer.purge_deleted()
        finally:
            with self._lock:
                self._purging = False
        c = report.compaction
        if c is not None:
            sync_index(self._index, Path(root))
        return {"dataset_id": dataset_id, "purged": [] if c is None else list(c.purged),
                "episodes": None if c is None else c.episodes_after,
                "renumbered": {} if c is None else {str(k): v for k, v in c.renumbered.items() if k != v},
                "compaction": None if c is None else c.id, "summary": report.line()}

    def _record_frame(
        self, rig: _Rig, state: FollowerState, leader, record: StepRecord | None, leader_gripper_mm: float
    ) -> None:
        from storage.features import station_frame

        rec = self._recording
        assert rec is not None
        st = rig.station
        try:
            cams = {
                "front": st.front_camera.latest_frame(),
                "wrist": st.wrist_camera.latest_frame(),
                "tactile_left": st.tactile_left.latest_frame(),
                "tactile_right": st.tactile_right.latest_frame(),
            }
        except DeviceError as exc:  # a stalled or unplugged camera: no frame, and a latched fault
            st.faults.report(exc.device, exc.reason)
            rec["skipped"] += 1
            return
        if record is None or any(f is None for f in cams.values()):
            rec["skipped"] += 1
            return
        metrics: TactileMetrics = record.metrics
        if not metrics.valid:
            rec["skipped"] += 1
            return
        leader_cmd = [math.degrees(v) for v in leader.joints_rad] + [leader_gripper_mm]
        vector = state.as_vector()
        frame = station_frame(
            state=vector,
            action=vector,
            leader_command=leader_cmd,
            metrics=metrics,
            reflex_state=record.state,
            cameras=cams,
            t_s=st.now_s,
        )
        if self._pending_frame is not None:
            # The action is realized: the follower state one frame later (as the headless runner).
            self._pending_frame["action"] = np.asarray(vector, dtype=np.float32)
            self._offer(self._pending_frame)
        self._pending_frame = frame

    def _offer(self, frame: dict[str, Any]) -> None:
        rec = self._recording
        result = self._writer.add_frame(frame)
        if rec is not None and result.accepted:
            rec["frames"] += 1
            rec["fn_min"].append(float(frame["tactile.fn_min"][0]))


def _episode_dict(ep: Any, dataset_name: str) -> dict[str, Any]:
    return {
        "id": ep.id,
        "dataset": dataset_name,
        "episode_index": ep.episode_index,
        "mode": ep.mode,
        "operator": ep.operator,
        "object": ep.object,
        "condition": ep.condition,
        "seed": ep.seed,
        "task": ep.task,
        "length_frames": ep.length_frames,
        "duration_s": ep.duration_s,
        "suggested_outcome": ep.suggested_outcome,
        "status": ep.status,
        "dropped_frames": ep.dropped_frames,
        "cq_frames": ep.cq_frames,
        "teacher_near_frames": ep.teacher_near_frames,
        "created_at": ep.created_at.isoformat() if ep.created_at else None,
    }
