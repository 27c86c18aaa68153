"""The jobs service: submit, queue, start, watch, cancel and resume jobs; state lives in the index.

One scheduler thread (``jobs-scheduler``, never the 25 Hz loop's) polls every ``poll_period_s``: it
reads each running job's new progress lines and its backend state, finishes the jobs that ended,
and starts queued jobs while the backend has room (local: ``max_concurrent``, by default one per
two cores; Ray: the cluster schedules). Every state change is one index transaction through
``storage.index.repo.transition_job``, so only the moves it allows happen (queued → running →
succeeded | failed | cancelled | interrupted; interrupted/failed/cancelled → queued by a resume).

Restart: at ``start`` a job the index says is running was started by a server that is gone. A
local one is interrupted (a child that outlived its server is ended first); a Ray job goes on on the
cluster and is watched again (or finished with the status the cluster reports). A clean shutdown
interrupts the local jobs it ends. ``resume`` re-queues the job; its next attempt continues from its
last checkpoint where the kind is resumable (``train``, ``lerobot-train``) and starts over otherwise.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from controller.config_loader import require
from server.jobs.backends import Backend, Launch, LocalBackend, RayBackend, RunPhase, RunState
from server.jobs.kinds import JobContext, JobKind, KindRegistry, ParamError, ParamErrors, params_json
from server.jobs.progress import ProgressTail, read_all, summarize

log = logging.getLogger("reflex_station.jobs")
ACTIVE = ("queued", "running")
ENDED = ("succeeded", "failed", "cancelled", "interrupted")


def default_lerobot_python() -> str | None:
    """The lerobot 0.6.1 venv of ``tests/lerobot_compat/build_venv.sh`` when it is complete."""
    venv = Path(
        os.environ.get(
            "REFLEX_LEROBOT_VENV", Path.home() / ".cache" / "reflex-station" / "lerobot-0.6.1-py312"
        )
    )
    python = venv / "bin" / "python"
    return str(python) if (venv / ".reflex-station-complete").is_file() and python.exists() else None


@dataclass(frozen=True, slots=True)
class JobsConfig:
    """``max_concurrent`` 0: one local job per two CPU cores (at least one). ``niceness``: added to
    the server's nice value for local children. ``lerobot_python``: None finds the cached venv."""

    backend: Literal["local", "ray"] = "local"
    ray_address: str | None = None
    max_concurrent: int = 0
    niceness: int = 10
    poll_period_s: float = 0.5
    cancel_grace_s: float = 5.0
    lerobot_python: str | None = None
    ray_token_file: Path | None = None
    """The Ray cluster's auth token (``ray get-auth-token``); None: ``RAY_AUTH_TOKEN_PATH`` or none."""
    jobs_dir: Path | None = None
    python: str = field(default_factory=lambda: sys.executable)

    def validate(self) -> JobsConfig:
        require(self.backend in ("local", "ray"), "jobs.backend", "must be 'local' or 'ray'")
        require(
            self.backend != "ray" or bool(self.ray_address),
            "jobs.ray_address",
            "the ray backend needs --ray-address (e.g. http://127.0.0.1:8265)",
        )
        require(0 <= self.max_concurrent <= 256, "jobs.max_concurrent", "must be 0 (auto) .. 256")
        require(0 <= self.niceness <= 19, "jobs.niceness", "must be 0..19")
        require(0.05 <= self.poll_period_s <= 10, "jobs.poll_period_s", "must be 0.05..10 s")
        require(0 <= self.cancel_grace_s <= 120, "jobs.cancel_grace_s", "must be 0..120 s")
        return self

    def local_limit(self) -> int:
        return self.max_concurrent or max(1, (os.cpu_count() or 2) // 2)


class JobRefused(Exception):
    """A request the job's state does not allow (HTTP ``status`` with the reason)."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status


@dataclass
class _Active:
    job_id: int
    kind: JobKind
    params: Any
    backend: Backend
    handle: str
    launch: Launch
    tail: ProgressTail
    cancel_requested: bool = False
    last_artifacts_check: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)  # one reader of its files at a time


def _now() -> datetime:
    return datetime.now(UTC)


def _iso(at: datetime | None) -> str | None:
    return None if at is None else at.isoformat().replace("+00:00", "Z")


class JobService:
    def __init__(
        self,
        index_url: str,
        data_dir: Path,
        config: JobsConfig | None = None,
        kinds: Iterable[JobKind] | None = None,
        clock: Callable[[], datetime] = _now,
    ) -> None:
        from server.jobs.builtin import default_kinds

        self.index_url = index_url
        self.data_dir = Path(data_dir).resolve()
        self.config = (config or JobsConfig()).validate()
        self.kinds = KindRegistry(default_kinds() if kinds is None else kinds)
        self.clock = clock
        self.jobs_dir = Path(self.config.jobs_dir or self.data_dir / "jobs").resolve()
        self.lerobot_python = self.config.lerobot_python or default_lerobot_python()
        self._index: Any = None
        self._backends: dict[str, Backend] = {}
        self._active: dict[int, _Active] = {}
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._version = 0
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = False

    # ----------------------------------------------------------------------------------- lifecycle

    @property
    def index(self) -> Any:
        if self._index is None:
            from storage.index import open_index

            self._index = open_index(self.index_url)
        return self._index

    def start(self) -> JobService:
        with self._lock:
            if self._started:
                return self
            self._started = True
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        self._recover()
        self._thread = threading.Thread(target=self._run, name="jobs-scheduler", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop watching; local children are ended and their jobs interrupted (Ray jobs go on)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(10)
        with self._lock:
            local = [a for a in self._active.values() if a.backend.name == "local"]
        for act in local:
            act.backend.cancel(act.handle)
            self._finish(act, RunState(RunPhase.LOST), interrupted_reason="the server stopped")
        for backend in self._backends.values():
            backend.close()
        if self._index is not None:
            self._index.close()
            self._index = None

    def backend(self, name: str) -> Backend:
        with self._lock:
            if name not in self._backends:
                if name == "local":
                    self._backends[name] = LocalBackend(self.config.niceness, self.config.cancel_grace_s)
                elif name == "ray":
                    if not self.config.ray_address:
                        raise JobRefused(
                            409,
                            "no Ray cluster configured: start the server with --ray-address http://HOST:8265",
                        )
                    try:
                        self._backends[name] = RayBackend(self.config.ray_address, token=self._ray_token())
                    except ImportError:
                        raise JobRefused(
                            409, "the ray backend needs Ray: pip install 'ray[default]'"
                        ) from None
                    except Exception as exc:
                        raise JobRefused(
                            409, f"cannot reach the Ray cluster at {self.config.ray_address}: {exc}"
                        ) from None
                else:
                    raise JobRefused(422, f"unknown backend {name!r}")
            return self._backends[name]

    def _ray_token(self) -> str | None:
        path = self.config.ray_token_file or os.environ.get("RAY_AUTH_TOKEN_PATH")
        if not path:
            return None
        try:
            return Path(path).read_text().strip() or None
        except OSError as exc:
            raise JobRefused(409, f"cannot read the Ray token file {path}: {exc}") from None

    # ------------------------------------------------------------------------------------- requests

    def context(self, job_id: int, attempt: int = 1, resume: bool = False) -> JobContext:
        return JobContext(
            job_id=job_id,
            attempt=attempt,
            run_dir=self.run_dir(job_id),
            data_dir=self.data_dir,
            index_url=self.index_url,
            python=self.config.python,
            resume=resume,
            lerobot_python=self.lerobot_python,
            index=self.index,
        )

    def run_dir(self, job_id: int) -> Path:
        return self.jobs_dir / f"job-{job_id:06d}"

    def submit(
        self,
        kind_name: str,
        raw_params: Mapping[str, Any] | None,
        launched_by: str,
        backend: str | None = None,
    ) -> dict[str, Any]:
        """Validate and queue a job (``ParamErrors`` naming the field when the parameters are bad)."""
        from storage.index.models import Job
        from storage.index.repo import create_job

        self.start()
        if kind_name not in self.kinds:
            raise ParamErrors(
                [
                    ParamError(
                        (), f"unknown job kind {kind_name!r}; kinds: {', '.join(self.kinds.names())}", "enum"
                    )
                ]
            )
        kind = self.kinds.get(kind_name)
        params = kind.parse(raw_params or {})
        backend_name = backend or self.config.backend
        self.backend(backend_name)  # refuses an unconfigured backend before anything is stored
        if kind.check is not None:
            try:
                kind.check(params, self.context(0))
            except ParamError as exc:
                raise ParamErrors([exc]) from None
        stored = params_json(params)

        def work(session: Any) -> int:
            job = create_job(
                session, kind.name, stored, now=self.clock(), backend=backend_name, launched_by=launched_by
            )
            job.run_dir = str(self.run_dir(job.id))
            return job.id

        job_id = self.index.run(work)
        self._bump()
        self._wake.set()
        with self.index.session() as session:
            return self._view(session.get(Job, job_id))

    def list(
        self, *, state: str | None = None, kind: str | None = None, limit: int = 100, offset: int = 0
    ) -> dict[str, Any]:
        from sqlalchemy import func, select

        from storage.index.models import Job

        self.start()
        query = select(Job)
        if state is not None:
            query = query.where(Job.status == state)
        if kind is not None:
            query = query.where(Job.kind == kind)
        with self.index.session() as session:
            total = session.execute(select(func.count()).select_from(query.subquery())).scalar_one()
            rows = session.execute(query.order_by(Job.id.desc()).limit(limit).offset(offset)).scalars().all()
            return {"total": int(total), "jobs": [self._view(r) for r in rows]}

    def get(self, job_id: int) -> dict[str, Any]:
        from storage.index.models import Job

        self.start()
        with self.index.session() as session:
            job = session.get(Job, job_id)
            if job is None:
                raise JobRefused(404, f"no job with id {job_id}")
            return self._view(job)

    def cancel(self, job_id: int) -> dict[str, Any]:
        """Cancel a queued job, or end a running one's whole process tree (blocks until it is gone)."""
        from storage.index.repo import IndexRequestError, transition_job

        job = self.get(job_id)
        if job["state"] == "queued" or job["state"] == "interrupted":
            try:
                self.index.run(
                    lambda s: transition_job(
                        s, job_id, "cancelled", now=self.clock(), result={"cancelled_while": job["state"]}
                    )
                )
            except IndexRequestError:
                pass  # it started meanwhile: cancel the running job below
            else:
                self._bump()
                return self.get(job_id)
        with self._lock:
            act = self._active.get(job_id)
            if act is not None:
                act.cancel_requested = True
        if act is None:
            state = self.get(job_id)["state"]
            if state in ENDED:
                raise JobRefused(
                    409, f"job {job_id} is {state}; only queued, running or interrupted jobs can be cancelled"
                )
            raise JobRefused(409, f"job {job_id} is {state} and not watched by this server")
        act.backend.cancel(act.handle)
        self._watch(act)
        return self.get(job_id)

    def resume(self, job_id: int) -> dict[str, Any]:
        """Queue an interrupted, failed or cancelled job again (next attempt; from its last
        checkpoint when the kind is resumable)."""
        from storage.index.repo import IndexRequestError, transition_job

        job = self.get(job_id)
        if job["state"] not in ("interrupted", "failed", "cancelled"):
            raise JobRefused(
                409,
                f"job {job_id} is {job['state']}; only an interrupted, failed or cancelled "
                "job can be resumed",
            )
        if job["kind"] not in self.kinds:
            raise JobRefused(409, f"this server does not run {job['kind']!r} jobs")
        self.backend(job["backend"])
        try:
            self.index.run(lambda s: transition_job(s, job_id, "queued", now=self.clock()))
        except IndexRequestError as exc:
            raise JobRefused(409, str(exc)) from None
        self._bump()
        self._wake.set()
        return self.get(job_id)

    def log_tail(self, job_id: int, max_bytes: int = 64_000) -> tuple[str, int]:
        """The last ``max_bytes`` of the job's log and the log's full size."""
        job = self.get(job_id)
        path = Path(job["run_dir"]) / "job.log"
        try:
            with path.open("rb") as fh:
                size = fh.seek(0, os.SEEK_END)
                fh.seek(max(0, size - max_bytes))
                data = fh.read()
        except FileNotFoundError:
            return "", 0
        return data.decode("utf-8", "replace"), size

    def progress_points(self, job_id: int, limit: int = 5000) -> list[dict[str, Any]]:
        job = self.get(job_id)
        kind = self.kinds.get(job["kind"]) if job["kind"] in self.kinds else None
        if kind is None:
            return []
        params = kind.parse(job["params"])
        return read_all(kind.progress_files(params, Path(job["run_dir"])), limit)

    def file(self, job_id: int, relative: str) -> Path:
        """A file inside the job's run directory (never outside it)."""
        run = Path(self.get(job_id)["run_dir"]).resolve()
        path = (run / relative).resolve()
        if run not in path.parents or not path.is_file():
            raise JobRefused(404, f"no file {relative!r} in job {job_id}'s run directory")
        return path

    def sources(self) -> dict[str, Any]:
        from sqlalchemy import func, select

        from storage.index.adjudication import CuratedSelection
        from storage.index.models import Dataset, Episode

        with self.index.session() as session:
            datasets = session.execute(
                select(Dataset, func.count(Episode.id))
                .outerjoin(Episode, (Episode.dataset_id == Dataset.id) & (Episode.status == "active"))
                .group_by(Dataset.id)
                .order_by(Dataset.id)
            ).all()
            selections = (
                session.execute(select(CuratedSelection).order_by(CuratedSelection.id)).scalars().all()
            )
            return {
                "datasets": [
                    {"id": d.id, "name": d.name, "root": d.root_path, "episodes": int(n)} for d, n in datasets
                ],
                "selections": [
                    {
                        "id": s.id,
                        "kind": s.kind,
                        "episodes": len(s.selected_episode_ids),
                        "output_root": s.output_root,
                        "created_at": _iso(s.created_at),
                    }
                    for s in selections
                ],
            }

    def kinds_json(self) -> list[dict[str, Any]]:
        return [
            {
                "kind": k.name,
                "description": k.description,
                "resumable": k.resumable,
                "params_schema": k.schema(),
            }
            for k in self.kinds
        ]

    def info(self) -> dict[str, Any]:
        return {
            "default_backend": self.config.backend,
            "backends": ["local"] + (["ray"] if self.config.ray_address else []),
            "local_concurrency": self.config.local_limit(),
            "niceness": self.config.niceness,
            "lerobot_python": self.lerobot_python,
            "kinds": self.kinds.names(),
        }

    # ------------------------------------------------------------------------------ change signals

    @property
    def version(self) -> int:
        return self._version

    def _bump(self) -> None:
        with self._changed:
            self._version += 1
            self._changed.notify_all()

    def wait_for_change(self, version: int, timeout_s: float) -> int:
        with self._changed:
            self._changed.wait_for(lambda: self._version != version, timeout=timeout_s)
            return self._version

    # ------------------------------------------------------------------------------------ scheduler

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # a broken poll must not end the scheduler; the next tick retries
                log.exception("jobs scheduler tick failed")
            self._wake.wait(self.config.poll_period_s)
            self._wake.clear()

    def tick(self) -> None:
        with self._lock:
            active = list(self._active.values())
        for act in active:
            self._watch(act)
        self._start_queued()

    def _start_queued(self) -> None:
        from sqlalchemy import select

        from storage.index.models import Job

        with self.index.session() as session:
            queued = (
                session.execute(select(Job).where(Job.status == "queued").order_by(Job.id)).scalars().all()
            )
        for job in queued:
            if self._stop.is_set():
                return
            if job.backend == "ray" and not self.config.ray_address:
                continue  # this server has no cluster: the job waits (another server, or a restart with one)
            if job.backend == "local":
                with self._lock:
                    running = sum(1 for a in self._active.values() if a.backend.name == "local")
                if running >= self.config.local_limit():
                    continue
            self._launch(job)

    def _launch(self, job: Any) -> None:
        from storage.index.repo import IndexRequestError, transition_job

        resume = job.attempt > 1
        try:
            kind = self.kinds.get(job.kind)
            params = kind.parse(job.params)
            backend = self.backend(job.backend)
            ctx = self.context(job.id, job.attempt, resume=resume and kind.resumable)
            argv = kind.command(params, ctx)
        except (KeyError, ParamError, ParamErrors, JobRefused, ValueError, OSError) as exc:
            reason = (
                f"could not start: {exc}" if not isinstance(exc, KeyError) else f"unknown kind {job.kind!r}"
            )
            self._fail_queued(job.id, reason)
            return
        try:
            self.index.run(lambda s: transition_job(s, job.id, "running", now=self.clock()))
        except IndexRequestError:
            return  # cancelled meanwhile
        launch = Launch(job.id, job.attempt, argv, ctx.run_dir)
        try:
            handle = backend.start(launch)
        except Exception as exc:
            log.exception("job %s did not start", job.id)
            why = f"the {backend.name} backend did not start it: {exc}"
            self.index.run(lambda s: transition_job(s, job.id, "failed", now=self.clock(), error=why))
            self._bump()
            return

        def store(session: Any) -> None:
            from storage.index.models import Job

            row = session.get(Job, job.id)
            row.external_id = handle
            row.run_dir = str(ctx.run_dir)

        self.index.run(store)
        act = _Active(
            job.id,
            kind,
            params,
            backend,
            handle,
            launch,
            ProgressTail(kind.progress_files(params, ctx.run_dir)),
        )
        with self._lock:
            self._active[job.id] = act
        self._bump()

    def _fail_queued(self, job_id: int, reason: str) -> None:
        from storage.index.repo import IndexRequestError, transition_job

        try:
            self.index.run(lambda s: transition_job(s, job_id, "failed", error=reason, now=self.clock()))
        except IndexRequestError:
            return
        self._bump()

    def _watch(self, act: _Active) -> None:
        with act.lock:
            state = act.backend.poll(act.handle, act.launch)
            if act.tail.poll():
                self._store_progress(act)
            if state.ended:
                act.tail.poll()
                self._finish(act, state)

    def _store_progress(self, act: _Active, final: bool = False) -> None:
        import time

        from storage.index.models import Job

        progress = summarize(act.tail.latest(), act.kind.total_steps(act.params))
        artifacts = None
        now = time.monotonic()
        if final or now - act.last_artifacts_check > 5.0:
            act.last_artifacts_check = now
            artifacts = [
                a.to_json(act.launch.run_dir) for a in act.kind.artifacts(act.params, act.launch.run_dir)
            ]

        def work(session: Any) -> None:
            row = session.get(Job, act.job_id)
            if progress is not None:
                row.progress = {**progress, "updated_at": _iso(self.clock())}
            if artifacts is not None:
                row.artifacts = artifacts

        self.index.run(work)
        self._bump()

    def _finish(self, act: _Active, state: RunState, interrupted_reason: str | None = None) -> None:
        from storage.index.repo import IndexRequestError, transition_job

        with self._lock:
            if self._active.get(act.job_id) is not act:
                return  # finished by another thread
            del self._active[act.job_id]
        if isinstance(act.backend, LocalBackend):
            act.backend.forget(act.handle)
        self._store_progress(act, final=True)
        result: dict[str, Any] = {"returncode": state.returncode, "attempt": act.launch.attempt}
        if state.message:
            result["message"] = state.message
        error: str | None = None
        if interrupted_reason is not None or state.phase is RunPhase.LOST:
            target = "interrupted"
            result["reason"] = interrupted_reason or state.message or "the backend lost the job"
        elif act.cancel_requested or state.phase is RunPhase.STOPPED:
            target = "cancelled"
        elif state.returncode == 0:
            target = "succeeded"
        else:
            target = "failed"
            why = _last_error(act.launch.log_path) or state.message or "failed"
            error = f"{why} (exit code {state.returncode})"
        try:
            self.index.run(
                lambda s: transition_job(s, act.job_id, target, result=result, error=error, now=self.clock())
            )
        except IndexRequestError:
            log.warning("job %s: could not record %s", act.job_id, target)
        self._bump()

    def _recover(self) -> None:
        from sqlalchemy import select

        from storage.index.models import Job
        from storage.index.repo import transition_job

        with self.index.session() as session:
            running = session.execute(select(Job).where(Job.status == "running")).scalars().all()
        for job in running:
            reason = "the server stopped while it ran"
            if job.backend == "ray" and job.external_id and job.kind in self.kinds:
                try:
                    backend = self.backend("ray")
                    kind = self.kinds.get(job.kind)
                    params = kind.parse(job.params)
                    run_dir = Path(job.run_dir or self.run_dir(job.id))
                    launch = Launch(job.id, job.attempt, [], run_dir)
                    act = _Active(
                        job.id,
                        kind,
                        params,
                        backend,
                        job.external_id,
                        launch,
                        ProgressTail(kind.progress_files(params, run_dir)),
                    )
                    with self._lock:
                        self._active[job.id] = act
                    continue  # watched again; the next tick finishes it if the cluster says it ended
                except JobRefused as exc:
                    reason = f"the server stopped while it ran and its Ray cluster is unavailable: {exc}"
            elif job.backend == "local" and job.external_id:
                self.backend("local").reattach(job.external_id)
            self.index.run(
                lambda s, job_id=job.id, why=reason: transition_job(
                    s, job_id, "interrupted", now=self.clock(), result={"reason": why}
                )
            )
            log.warning("job %s was running when the server stopped: interrupted", job.id)
        self._bump()

    # ----------------------------------------------------------------------------------------- view

    def _view(self, job: Any) -> dict[str, Any]:
        kind = self.kinds.get(job.kind) if job.kind in self.kinds else None
        return {
            "id": job.id,
            "kind": job.kind,
            "state": job.status,
            "backend": job.backend,
            "launched_by": job.launched_by,
            "params": job.params,
            "attempt": job.attempt,
            "created_at": _iso(job.created_at),
            "started_at": _iso(job.started_at),
            "finished_at": _iso(job.finished_at),
            "progress": job.progress,
            "artifacts": job.artifacts or [],
            "result": job.result,
            "error": job.error,
            "run_dir": job.run_dir,
            "resumable": bool(kind and kind.resumable),
            "can_cancel": job.status in ("queued", "running", "interrupted"),
            "can_resume": job.status in ("interrupted", "failed", "cancelled") and kind is not None,
        }


def _last_error(log_path: Path, max_bytes: int = 16_000) -> str | None:
    """The child's one-line error (``reflex-station X: error: ...``) or the last line of its log."""
    try:
        with log_path.open("rb") as fh:
            size = fh.seek(0, os.SEEK_END)
            fh.seek(max(0, size - max_bytes))
            lines = [ln.strip() for ln in fh.read().decode("utf-8", "replace").splitlines() if ln.strip()]
    except FileNotFoundError:
        return None
    for line in reversed(lines):
        if ": error: " in line or line.startswith(("Error", "RuntimeError", "ValueError")):
            return line[:500]
    return lines[-1][:500] if lines else None
