"""A one-machine Ray head on loopback only (``LocalRayHead``), for tests, benchmarks and a laptop.

``ray start --head --block`` in its own session, with every port chosen free on 127.0.0.1, a small
object store, few CPUs, token authentication (a fresh token in its temp dir) and
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``: Ray's single-machine mode, in which its node address is
127.0.0.1 and its gRPC servers listen on loopback only (otherwise Ray replaces 127.0.0.1 by the
machine's address and listens on every interface). Stopping it sends SIGTERM to the ``ray start``
process (which shuts its node down) and then ends whatever is left of that session by process id.
A lab cluster is started by its own admins; the station only needs its address (``--ray-address``).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

PORT_FLAGS = (
    "port",
    "object-manager-port",
    "node-manager-port",
    "ray-client-server-port",
    "dashboard-port",
    "dashboard-agent-listen-port",
    "dashboard-agent-grpc-port",
    "runtime-env-agent-port",
    "metrics-export-port",
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session_pids(sid: int) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError, IndexError):
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                if int(fields[3]) == sid:  # field 6 of /proc/PID/stat: the session id
                    pids.append(int(entry.name))
    return pids


@dataclass
class LocalRayHead:
    num_cpus: int = 1
    object_store_bytes: int = 80_000_000
    start_timeout_s: float = 120.0
    attempts: int = 3
    address: str = ""
    token: str = ""
    temp_dir: Path | None = None
    _proc: subprocess.Popen[bytes] | None = field(default=None, repr=False)

    def env(self) -> dict[str, str]:
        """What a client (and the jobs it submits) needs: the token file and single-machine mode."""
        assert self.temp_dir is not None
        return {
            "RAY_AUTH_TOKEN_PATH": str(self.temp_dir / "token"),
            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
            "RAY_USAGE_STATS_ENABLED": "0",
        }

    def start(self) -> LocalRayHead:
        problem = ""
        for _ in range(self.attempts):  # ray gives its node 30 s to register: a loaded machine may miss it
            try:
                self._start_once()
                return self
            except RuntimeError as exc:
                problem = str(exc)
                self.stop()
        raise RuntimeError(f"the local Ray head did not start in {self.attempts} attempts: {problem}")

    def _start_once(self) -> None:
        # Short path: Ray's unix sockets live under the temp dir (108-byte socket path limit).
        self.temp_dir = Path(tempfile.mkdtemp(prefix="rh", dir="/tmp"))
        self.token = secrets.token_hex(32)
        (self.temp_dir / "token").write_text(self.token)
        os.chmod(self.temp_dir / "token", 0o600)
        ports = {flag: free_port() for flag in PORT_FLAGS}
        worker = free_port()
        argv = [
            "ray",
            "start",
            "--head",
            "--block",
            "--node-ip-address=127.0.0.1",
            "--dashboard-host=127.0.0.1",
            f"--num-cpus={self.num_cpus}",
            f"--object-store-memory={self.object_store_bytes}",
            "--include-dashboard=true",
            "--disable-usage-stats",
            f"--temp-dir={self.temp_dir}",
            f"--min-worker-port={worker}",
            f"--max-worker-port={worker + 50}",
            *(f"--{flag}={port}" for flag, port in ports.items()),
        ]
        exe = shutil.which("ray")
        if exe is None:
            raise RuntimeError("the 'ray' command is not installed (pip install 'ray[default]')")
        argv[0] = exe
        log = (self.temp_dir / "head.log").open("wb")
        self._proc = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=dict(os.environ, **self.env()),
        )
        self.address = f"http://127.0.0.1:{ports['dashboard-port']}"
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise RuntimeError(f"ray start exited {self._proc.returncode}: {self.log_tail()}")
            if self._ready():
                return
            time.sleep(1.0)
        raise RuntimeError(f"no Ray dashboard at {self.address} after {self.start_timeout_s} s")

    def _ready(self) -> bool:
        import urllib.request

        request = urllib.request.Request(
            f"{self.address}/api/version", headers={"Authorization": f"Bearer {self.token}"}
        )
        try:
            with urllib.request.urlopen(request, timeout=3) as r:
                if r.status != 200:
                    return False
        except OSError:
            return False
        # The dashboard answers before the job manager can take jobs: wait until it lists them.
        try:
            with urllib.request.urlopen(
                urllib.request.Request(
                    f"{self.address}/api/jobs/", headers={"Authorization": f"Bearer {self.token}"}
                ),
                timeout=3,
            ) as r:
                return r.status == 200
        except OSError:
            return False

    def log_tail(self, n: int = 2000) -> str:
        if self.temp_dir is None:
            return ""
        with contextlib.suppress(OSError):
            return (self.temp_dir / "head.log").read_text(errors="replace")[-n:]
        return ""

    def stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            sid = proc.pid
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(30)
            deadline = time.monotonic() + 10
            while (left := _session_pids(sid)) and time.monotonic() < deadline:
                for pid in left:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL if time.monotonic() > deadline - 5 else signal.SIGTERM)
                time.sleep(0.5)
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
        if self.temp_dir is not None:
            shutil.rmtree(self.temp_dir, ignore_errors=True)
            self.temp_dir = None

    def __enter__(self) -> LocalRayHead:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()
