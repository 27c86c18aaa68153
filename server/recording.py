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
        self._save_unindexed = True  # no trash rebuild may renumber episodes until this one is indexed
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
            finally:
                self._save_unindexed = False
            self._episodes_saved += 1
            self._last_episode = summary
        except BaseException as exc:
            self._save_unindexed = False
            self._saving = None
            future.set_exception(exc)
        else:
            self._saving = None
            future.set_result(summary)
            self._apply_pending_deletes_async()  # deletes that waited for this save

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

        from storage.index.compaction import TRASH_SUFFIX, dataset_row_kind
        from storage.index.models import Dataset, Episode

        with self._index.session() as session:
            rows = session.execute(
                select(Episode, Dataset.name, Dataset.root_path)
                .join(Dataset)
                .order_by(Episode.created_at.desc(), Episode.id.desc())
            ).all()
            live = {root: (i, name) for i, name, root in session.execute(
                select(Dataset.id, Dataset.name, Dataset.root_path)).all()}
            out = []
            for ep, name, root in rows:
                item = _episode_dict(ep, name)
                in_trash = root.endswith(TRASH_SUFFIX)
                # The dataset on disk the row belongs to (a trashed row's own dataset row is the trash).
                owner = live.get(root[: -len(TRASH_SUFFIX)] if in_trash else root)
                item["in_trash"] = in_trash
                gone = dataset_row_kind(root) == "purge_archive" or owner is None
                item["dataset_id"] = None if gone else owner[0]
                item["dataset_name"] = None if gone else owner[1]
                out.append(item)
            return out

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

    # --- deleting, the trash and purging (issue #16, ``storage.trash``) --------------------------------

    def _episode_row(self, episode_id: int) -> tuple[str, int, str, str]:
        """(live dataset root, episode_index, status, where): ``where`` is ``dataset`` or ``trash``
        (then ``episode_index`` is the trash slot)."""
        from storage.index.compaction import TRASH_SUFFIX
        from storage.index.models import Episode, EpisodeStatus

        with self._index.session() as session:
            ep = session.get(Episode, episode_id)
            if ep is None:
                raise LookupError(f"no episode with id {episode_id}")
            if ep.status == EpisodeStatus.MISSING.value:
                raise RuntimeConflict(f"episode {episode_id} is not on disk any more (missing or purged)")
            root = ep.dataset.root_path
            if root.endswith(TRASH_SUFFIX):
                return root[: -len(TRASH_SUFFIX)], ep.episode_index, ep.status, "trash"
            return root, ep.episode_index, ep.status, "dataset"

    def _trash_guard(self) -> Any:
        """Serializes delete / restore / purge and the after-save apply with their index sync, so no
        request reads an episode index that a rebuild has just renumbered (not the runtime lock)."""
        import threading

        return self.__dict__.setdefault("_trash_lock", threading.RLock())

    def _trash_ready(self) -> bool:
        """The station's own check for a rebuild: not recording, and the last save is indexed."""
        return self._recording is None and not getattr(self, "_save_unindexed", False)

    def _synced_row(self, episode_id: int) -> tuple[str, int, str, str]:
        """``_episode_row`` after the index has followed every change on disk (e.g. a CLI purge)."""
        from storage.recovery import sync_index

        root = self._episode_row(episode_id)[0]
        if Path(root, "meta", "info.json").is_file():
            sync_index(self._index, Path(root))
        return self._episode_row(episode_id)

    def _own_writer(self, root: Any) -> Any:
        """The station's writer when it holds ``root`` (else None: open one for the call)."""
        with self._lock:
            if self._writer is not None and Path(root).resolve() == self.dataset_root.resolve():
                return self._writer
        return None

    def _with_writer(self, root: Any, action: Any) -> Any:
        """``action(writer)`` with the station's own writer for its dataset, else with a writer opened
        for the call (409 when another process holds it). Never under the runtime lock: a rebuild
        takes seconds, and the writer takes its own lock only for the exchange."""
        from storage.writer import DatasetWriter

        own = self._own_writer(root)
        if own is not None:
            return action(own)
        with DatasetWriter(Path(root)) as writer:
            return action(writer)

    def _set_status(self, episode_id: int, status: Any) -> None:
        from storage.index.models import Episode
        from storage.index.repo import utc_now

        def mark(session: Any) -> None:
            ep = session.get(Episode, episode_id)
            ep.status, ep.updated_at = status.value, utc_now()

        self._index.run(mark)

    def set_episode_deleted(self, episode_id: int, deleted: bool, reason: str = "") -> dict[str, Any]:
        """Delete (or restore) an episode. A delete leaves queues, screening and training at once and
        the LeRobot files too (into the trash) unless an episode is recording, saving or staged: then
        after that save (``removed_from_dataset: false``). A restore brings a trashed episode back as
        the last episode, or clears the mark of a delete still pending."""
        return self.delete_episode(episode_id, reason) if deleted else self.restore_episode(episode_id)

    def delete_episode(self, episode_id: int, reason: str = "") -> dict[str, Any]:
        from storage.index.models import EpisodeStatus
        from storage.recovery import sync_index

        with self._trash_guard():
            root, index, _status, where = self._synced_row(episode_id)
            if where == "trash":
                raise RuntimeConflict(f"episode {episode_id} is already in the trash")
            self._with_writer(root, lambda w: w.mark_deleted(index, reason=reason))
            self._set_status(episode_id, EpisodeStatus.DELETED)
            own = self._own_writer(root) is not None  # (another dataset: no station save to wait for)
            removed = self._with_writer(root, lambda w: w.apply_pending_deletes(
                ready=self._trash_ready if own else None))
            if removed:
                sync_index(self._index, Path(root))
        return {"id": episode_id, "episode_index": index, "status": EpisodeStatus.DELETED.value,
                "removed_from_dataset": bool(removed),
                "detail": "moved to the trash: lerobot no longer loads it" if removed else
                "an episode is being recorded or saved: it leaves the dataset after that save"}

    def restore_episode(self, episode_id: int) -> dict[str, Any]:
        from storage.index.models import EpisodeStatus
        from storage.recovery import sync_index

        with self._trash_guard():
            root, index, status, where = self._synced_row(episode_id)
            if where == "dataset":
                if status != EpisodeStatus.DELETED.value:
                    raise RuntimeConflict(f"episode {episode_id} is not deleted")
                self._with_writer(root, lambda w: w.restore_episode(index))  # pending: the mark only
                self._set_status(episode_id, EpisodeStatus.ACTIVE)
                return {"id": episode_id, "episode_index": index, "status": EpisodeStatus.ACTIVE.value,
                        "restored_to_dataset": False, "detail": "the delete was still pending: mark cleared"}
            if self._own_writer(root) is not None and not self._trash_ready():
                raise RuntimeConflict("an episode is being recorded or saved; restore after it is saved")
            new = self._with_writer(root, lambda w: w.restore_trashed(index))
            sync_index(self._index, Path(root))
        return {"id": episode_id, "episode_index": new, "status": EpisodeStatus.ACTIVE.value,
                "restored_to_dataset": True, "detail": f"appended to the dataset as episode {new}"}

    def _apply_pending_deletes_async(self) -> None:
        """After a save: move the deletes that waited for it to the trash, off the real-time loop."""
        import threading

        from storage.recovery import sync_index
        from storage.writer import load_deleted

        writer, root, index = self._writer, self.dataset_root, self._index
        if writer is None or index is None or not load_deleted(root):
            return  # (shutting down: start-up recovery applies them)

        def run() -> None:
            try:
                with self._trash_guard():
                    if writer.apply_pending_deletes(ready=self._trash_ready):
                        sync_index(index, root)
            except Exception as exc:  # the marks stay; the next save or start-up applies them
                self._errors.append(f"moving deleted episodes to the trash failed: {exc}")
                log.error("moving deleted episodes of %s to the trash failed: %s", root, exc)

        threading.Thread(target=run, name="apply-deletes", daemon=True).start()

    def _dataset_root(self, dataset_id: int) -> str:
        from storage.index.compaction import dataset_row_kind
        from storage.index.models import Dataset

        with self._index.session() as session:
            ds = session.get(Dataset, dataset_id)
            if ds is None:
                raise LookupError(f"no dataset with id {dataset_id}")
            root = ds.root_path
        if dataset_row_kind(root) != "dataset":
            raise RuntimeConflict(f"dataset {dataset_id} is the archive of a purge or a trash, "
                                  "not a dataset on disk")
        return root

    def dataset_trash(self, dataset_id: int) -> dict[str, Any]:
        """The dataset's deleted episodes: in the trash, or still pending (recording was busy)."""
        from sqlalchemy import select

        from storage.index.compaction import TRASH_SUFFIX
        from storage.index.models import Dataset, Episode, EpisodeStatus

        root = self._dataset_root(dataset_id)
        with self._index.session() as session:
            rows = session.execute(
                select(Episode, Dataset.root_path).join(Dataset)
                .where(Dataset.root_path.in_([root, root + TRASH_SUFFIX]),
                       Episode.status == EpisodeStatus.DELETED.value)
                .order_by(Episode.updated_at.desc(), Episode.id.desc())).all()
            items = []
            for ep, where in rows:
                trash = (ep.extra or {}).get("trash") or {}
                pending = where == root
                items.append({
                    "id": ep.id, "task": ep.task, "length_frames": ep.length_frames,
                    "duration_s": ep.duration_s, "mode": ep.mode, "pending": pending,
                    "episode_index": ep.episode_index if pending else None,
                    "deleted_from_index": ep.episode_index if pending else trash.get("episode_index"),
                    "labels": len(ep.labels)})
        return {"dataset_id": dataset_id, "count": len(items), "episodes": items}

    def purge_dataset(self, dataset_id: int) -> dict[str, Any]:
        """Empty a dataset's trash for good, pending deletes first (``storage.trash``); the index
        keeps the purged rows and their labels in an archive row. Irreversible."""
        from storage.recovery import sync_index

        root = self._dataset_root(dataset_id)
        with self._lock:
            own = self._writer is not None and Path(root).resolve() == self.dataset_root.resolve()
            if own and self._recording is not None:
                raise RuntimeConflict(f"episode {self._recording['episode_index']} is being recorded; "
                                      "purge after it is saved or discarded")
            if getattr(self, "_purging", False):
                raise RuntimeConflict("a purge is already running")
            self._join_save()
            self._purging = True  # start_recording refuses meanwhile; teleop goes on (lock released)
        try:
            with self._trash_guard():
                report = self._with_writer(root, lambda w: w.purge_deleted())
                if report.changed:
                    sync_index(self._index, Path(root))
        finally:
            with self._lock:
                self._purging = False
        return {"dataset_id": dataset_id, "purged": len(report.emptied),
                "episodes": [{"task": e.task, "deleted_from_index": e.original_episode_index}
                             for e in report.emptied],
                "irreversible": True, "summary": report.line()}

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
