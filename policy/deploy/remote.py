"""A policy in a separate process (e.g. a lerobot policy in the lerobot environment) behind the same
interface as an in-process one: ``spec`` and ``predict_chunk``.

``RemotePolicy.spawn`` starts ``policy_server.py`` with the given interpreter on a private Unix socket
and connects; ``predict_chunk`` sends the observation and waits for the chunk. It is called from the
policy thread (live station) or the evaluation loop, never from the 25 Hz loop, so a slow or dead
server shows up as a stale or raising policy (a never-tighter hold), not as a late tick.
"""

from __future__ import annotations

import os
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from policy.deploy.remote_protocol import ProtocolError, recv_message, send_message

SERVER_SCRIPT = Path(__file__).resolve().parent / "policy_server.py"


class RemotePolicyError(RuntimeError):
    """The policy server could not be started, or it answered with an error."""


@dataclass(frozen=True, slots=True)
class RemoteSpec:
    camera_keys: tuple[str, ...]
    state_dim: int
    action_dim: int
    chunk_size: int
    uses_tactile: bool
    checkpoint_id: str
    action_period_s: float | None = None
    """Seconds between chunk entries when the server says (``controller.policy_runtime``)."""


class RemotePolicy:
    def __init__(self, sock: socket.socket, process: subprocess.Popen | None, workdir: Path | None) -> None:
        self._sock = sock
        self._process = process
        self._workdir = workdir
        send_message(sock, {"op": "spec"})
        header, _ = recv_message(sock)
        if not header.get("ok"):
            raise RemotePolicyError(f"policy server: {header.get('error')}")
        s = header["spec"]
        self.spec = RemoteSpec(
            tuple(s["camera_keys"]),
            int(s["state_dim"]),
            int(s["action_dim"]),
            int(s["chunk_size"]),
            bool(s["uses_tactile"]),
            str(s["checkpoint_id"]),
            float(s["action_period_s"]) if s.get("action_period_s") else None,
        )

    @classmethod
    def spawn(cls, python: str, server_args: list[str], start_timeout_s: float = 120.0) -> RemotePolicy:
        workdir = Path(tempfile.mkdtemp(prefix="policy-server-"))
        path = workdir / "policy.sock"
        log = (workdir / "server.log").open("wb")
        try:
            process = subprocess.Popen(
                [python, str(SERVER_SCRIPT), "--socket", str(path), *server_args],
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**os.environ},
            )
        except OSError as exc:
            raise RemotePolicyError(f"cannot start the policy server with {python}: {exc}") from None
        finally:
            log.close()
        deadline = time.monotonic() + start_timeout_s
        while True:
            if process.poll() is not None:
                tail = (workdir / "server.log").read_text(errors="replace")[-800:]
                raise RemotePolicyError(f"policy server exited ({process.returncode}): {tail.strip()}")
            if path.exists():
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                try:
                    sock.connect(str(path))
                    return cls(sock, process, workdir)
                except OSError:
                    sock.close()
            if time.monotonic() > deadline:
                process.kill()
                raise RemotePolicyError(f"policy server did not listen within {start_timeout_s:g} s")
            time.sleep(0.05)

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        arrays = {
            k: np.asarray(v)
            for k, v in obs.items()
            if k in ("observation.state", "timestamp") or k in self.spec.camera_keys
        }
        try:
            send_message(self._sock, {"op": "predict"}, arrays)
            header, out = recv_message(self._sock)
        except (OSError, ProtocolError) as exc:
            raise RemotePolicyError(f"policy server connection failed: {exc}") from None
        if not header.get("ok"):
            raise RemotePolicyError(f"policy server: {header.get('error')}")
        return out["chunk"]

    def close(self) -> None:
        try:
            send_message(self._sock, {"op": "close"})
            recv_message(self._sock)
        except (OSError, ProtocolError):
            pass
        self._sock.close()
        if self._process is not None:
            try:
                self._process.wait(5.0)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait(5.0)

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def default_lerobot_python() -> str | None:
    """``REFLEX_LEROBOT_PYTHON``, else the venv ``tests/lerobot_compat/build_venv.sh`` caches."""
    env = os.environ.get("REFLEX_LEROBOT_PYTHON")
    if env:
        return env
    for candidate in sorted((Path.home() / ".cache" / "reflex-station").glob("lerobot-*/bin/python")):
        return str(candidate)
    return None
