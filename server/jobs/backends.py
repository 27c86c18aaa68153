"""Where a job's child runs: ``LocalBackend`` (a child process of the server) or ``RayBackend`` (a
Ray job on a cluster, through Ray's Job Submission API).

Both take the same ``Launch`` (argv, environment, run directory) and answer ``poll`` with a
``RunState``. The local child runs in its own session (so its process group is the whole tree it
starts, and ``cancel`` ends all of it: SIGTERM, then SIGKILL after a grace period) at a lower CPU
priority (``nice``), with stdout and stderr appended to ``RUN/job.log``. Its handle
``pid:start_ticks`` (the kernel's start time of the process) tells a live child of an earlier
server from an unrelated process that reused the pid. A Ray job's handle is its submission id; its
log is mirrored into ``RUN/job.log`` on each poll, so both backends read the log the same way.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol

log = logging.getLogger("reflex_station.jobs")
LOG_NAME = "job.log"


class RunPhase(StrEnum):
    STARTING = "starting"
    RUNNING = "running"
    EXITED = "exited"  # with ``returncode``
    STOPPED = "stopped"  # cancelled on the backend
    LOST = "lost"  # the backend no longer knows it


@dataclass(frozen=True, slots=True)
class RunState:
    phase: RunPhase
    returncode: int | None = None
    message: str | None = None

    @property
    def ended(self) -> bool:
        return self.phase in (RunPhase.EXITED, RunPhase.STOPPED, RunPhase.LOST)


@dataclass(frozen=True, slots=True)
class Launch:
    job_id: int
    attempt: int
    argv: list[str]
    run_dir: Path
    env: Mapping[str, str] = field(default_factory=dict)
    """Added to (or, with value "", removed from) the server's environment."""
    num_cpus: float = 1.0

    @property
    def log_path(self) -> Path:
        return self.run_dir / LOG_NAME


class Backend(Protocol):
    name: str

    def start(self, launch: Launch) -> str: ...
    def poll(self, handle: str, launch: Launch | None) -> RunState: ...
    def cancel(self, handle: str) -> None: ...
    def reattach(self, handle: str) -> bool:
        """After a server restart: True if the run goes on and can be watched again (else it is
        ended here, and the job becomes interrupted)."""
        ...

    def close(self) -> None: ...


def child_env(extra: Mapping[str, str]) -> dict[str, str]:
    env = dict(os.environ)
    for key, value in extra.items():
        if value == "":
            env.pop(key, None)
        else:
            env[key] = value
    return env


def _start_ticks(pid: int) -> str | None:
    """Field 22 of /proc/PID/stat: the process's start time in clock ticks since boot."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass
class _Child:
    proc: subprocess.Popen[bytes] | None  # None: a child of an earlier server (not ours to wait for)
    pid: int
    cancelled: bool = False


class LocalBackend:
    """Child processes of this server, each in its own session, at ``nice`` + ``niceness``."""

    name = "local"

    def __init__(self, niceness: int = 10, cancel_grace_s: float = 5.0) -> None:
        self.niceness = niceness
        self.cancel_grace_s = cancel_grace_s
        self._children: dict[str, _Child] = {}
        self._lock = threading.Lock()

    def start(self, launch: Launch) -> str:
        launch.run_dir.mkdir(parents=True, exist_ok=True)
        with open(launch.log_path, "ab") as log_file:
            log_file.write(f"--- attempt {launch.attempt}: {' '.join(launch.argv)}\n".encode())
            log_file.flush()
            proc = subprocess.Popen(
                launch.argv,
                cwd=launch.run_dir,
                env=child_env(launch.env),
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                close_fds=True,
            )
        # Lower the priority at once (the interpreter is still starting; everything it forks later
        # inherits it). Not preexec_fn: that is unsafe in a threaded server.
        with contextlib.suppress(OSError):
            os.setpriority(
                os.PRIO_PROCESS, proc.pid, min(19, os.getpriority(os.PRIO_PROCESS, 0) + self.niceness)
            )
        handle = f"{proc.pid}:{_start_ticks(proc.pid) or '?'}"
        with self._lock:
            self._children[handle] = _Child(proc, proc.pid)
        return handle

    def poll(self, handle: str, launch: Launch | None = None) -> RunState:
        with self._lock:
            child = self._children.get(handle)
        if child is None:
            return RunState(RunPhase.LOST, message="the job's process is not a child of this server")
        if child.proc is None:
            alive = _group_alive(child.pid)
            return RunState(RunPhase.RUNNING) if alive else RunState(RunPhase.LOST, message="process ended")
        rc = child.proc.poll()
        if rc is None:
            return RunState(RunPhase.RUNNING)
        if child.cancelled:
            return RunState(RunPhase.STOPPED, rc)
        return RunState(RunPhase.EXITED, rc)

    def cancel(self, handle: str) -> None:
        """End the child's whole process group (SIGTERM, SIGKILL after the grace period); blocks
        until it is gone or ``cancel_grace_s`` + 2 s have passed."""
        with self._lock:
            child = self._children.get(handle)
        if child is None:
            return
        child.cancelled = True
        _end_group(child.pid, child.proc, self.cancel_grace_s)

    def reattach(self, handle: str) -> bool:
        """A child of a server that died: end its process group (it writes into a run directory no
        one watches) and report it interrupted."""
        pid_text, _, ticks = handle.partition(":")
        try:
            pid = int(pid_text)
        except ValueError:
            return False
        if ticks and ticks != "?" and _start_ticks(pid) == ticks:
            _end_group(pid, None, self.cancel_grace_s)
        return False

    def close(self) -> None:
        with self._lock:
            handles = list(self._children)
        for handle in handles:
            self.cancel(handle)

    def forget(self, handle: str) -> None:
        with self._lock:
            self._children.pop(handle, None)


def _end_group(pgid: int, proc: subprocess.Popen[bytes] | None, grace_s: float) -> None:
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 2.0)):
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            break
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if proc is not None:
                proc.poll()  # reap the leader so its group can empty
            if not _group_alive(pgid):
                return
            time.sleep(0.05)
    if proc is not None:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(0.5)


class RayBackend:
    """Jobs on a Ray cluster (``ray.job_submission.JobSubmissionClient``).

    The entrypoint is the same argv as a local job; the cluster must see the same files (data
    directory, run directory, this code) at the same paths: a shared filesystem, or a one-node
    cluster on this machine. ``env`` goes into the job's ``runtime_env``.
    """

    name = "ray"

    def __init__(
        self, address: str, *, token: str | None = None, entrypoint_num_cpus: float | None = None
    ) -> None:
        from ray.job_submission import JobSubmissionClient

        self.address = address
        self.entrypoint_num_cpus = entrypoint_num_cpus
        self.agent_wait_s = 60.0  # how long a submit waits for the head's job agent (see start)
        # Ray's token authentication (on by default since Ray 2.5x): the cluster's token as a bearer.
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self.client = JobSubmissionClient(address, headers=headers)

    def start(self, launch: Launch) -> str:
        import shlex

        launch.run_dir.mkdir(parents=True, exist_ok=True)
        submission_id = f"reflex-job-{launch.job_id}-a{launch.attempt}-{os.urandom(3).hex()}"
        env = {k: v for k, v in launch.env.items() if v != ""}
        if "PYTHONPATH" in os.environ and "PYTHONPATH" not in launch.env:
            env["PYTHONPATH"] = os.environ["PYTHONPATH"]
        entrypoint = f"cd {shlex.quote(str(launch.run_dir))} && {shlex.join(launch.argv)}"
        kwargs: dict[str, Any] = {}
        cpus = self.entrypoint_num_cpus if self.entrypoint_num_cpus is not None else launch.num_cpus
        if cpus:
            kwargs["entrypoint_num_cpus"] = cpus
        # A head that has just started (or whose node agent restarts) answers "No available agent to
        # submit job" for a few seconds; that is no reason to fail the job, so retry for a while.
        deadline = time.monotonic() + self.agent_wait_s
        while True:
            try:
                return self.client.submit_job(
                    entrypoint=entrypoint,
                    submission_id=submission_id,
                    runtime_env={"env_vars": env},
                    metadata={"reflex_job_id": str(launch.job_id), "attempt": str(launch.attempt)},
                    **kwargs,
                )
            except RuntimeError as exc:
                if "No available agent" not in str(exc) or time.monotonic() > deadline:
                    raise
                time.sleep(1.0)

    def poll(self, handle: str, launch: Launch | None = None) -> RunState:
        from ray.job_submission import JobStatus

        try:
            info = self.client.get_job_info(handle)
        except Exception as exc:  # the cluster forgot it (restarted) or is unreachable
            return RunState(RunPhase.LOST, message=f"ray job {handle}: {exc}")
        if launch is not None:
            with contextlib.suppress(Exception):
                text = self.client.get_job_logs(handle)
                _write_if_changed(launch.log_path, text)
        status = info.status
        if status == JobStatus.PENDING:
            return RunState(RunPhase.STARTING)
        if status == JobStatus.RUNNING:
            return RunState(RunPhase.RUNNING)
        if status == JobStatus.STOPPED:
            return RunState(RunPhase.STOPPED, message=info.message)
        rc = getattr(info, "driver_exit_code", None)
        if status == JobStatus.SUCCEEDED:
            return RunState(RunPhase.EXITED, 0 if rc is None else rc, info.message)
        return RunState(RunPhase.EXITED, 1 if rc in (None, 0) else rc, info.message)

    def cancel(self, handle: str) -> None:
        with contextlib.suppress(Exception):
            self.client.stop_job(handle)

    def reattach(self, handle: str) -> bool:
        return not self.poll(handle).ended

    def close(self) -> None:
        pass  # Ray jobs belong to the cluster: they go on while this server is down


def _write_if_changed(path: Path, text: str) -> None:
    data = text.encode("utf-8", "replace")
    try:
        if path.stat().st_size == len(data):
            return
    except FileNotFoundError:
        pass
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
