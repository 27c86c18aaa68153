"""``reflex-station serve``: bad ports are one-line errors, and the console URL is printed only once
the server listens (never when binding fails)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _serve(*args: str, data_dir: Path, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--data-dir", str(data_dir), *args],
        cwd=REPO, capture_output=True, text=True, timeout=timeout_s, env=os.environ.copy(),
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--port", "99999"), "--port 99999: must be 1..65535"),
        (("--port", "99999", "--viewer-port", "0"), "--port 99999: must be 1..65535"),
        (("--port", "0"), "--port 0: must be 1..65535"),
        (("--port", "8000", "--viewer-port", "70000"), "--viewer-port 70000: must be 0 (disabled)"),
        (("--port", "8000", "--viewer-port", "8000"), "--viewer-port 8000 is the HTTP --port"),
        (("--port", "65535"), "leaves no default --viewer-port"),
    ],
)
def test_bad_ports_are_one_line_errors(tmp_path: Path, args: tuple[str, ...], message: str) -> None:
    res = _serve(*args, data_dir=tmp_path)
    assert res.returncode == 2
    assert message in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "console:" not in res.stdout


def test_taken_port_is_refused_before_the_url_is_printed(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        res = _serve("--port", str(port), "--viewer-port", "0", data_dir=tmp_path)
    assert res.returncode == 2
    assert f"cannot listen on 127.0.0.1:{port}" in res.stderr and "Traceback" not in res.stderr
    assert "console:" not in res.stdout


def test_url_is_printed_once_the_server_answers(tmp_path: Path) -> None:
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--data-dir", str(tmp_path), "--port", str(port),
         "--viewer-port", "0"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy(),
    )
    try:
        line = proc.stdout.readline()  # blocks until the banner (or exit)
        assert f"http://127.0.0.1:{port}/console" in line, (line, proc.stderr.read() if proc.poll() else "")
        # Printed after startup: the very first request is answered, the station already runs.
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/health", timeout=10) as res:
            assert json.load(res)["ok"] is True
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/favicon.ico", timeout=10) as res:
            assert res.status == 200 and res.headers["Content-Type"] == "image/x-icon"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    # uvicorn re-raises the captured SIGINT after a clean shutdown (exit 130, as Ctrl+C in a shell).
    assert proc.returncode in (0, 130)
    assert "Traceback" not in proc.stderr.read()



def test_the_old_auth_flag_is_gone() -> None:
    """Authentication is always on; ``--auth`` did nothing, so it is refused rather than accepted."""
    from server.cli import build_parser

    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["serve", "--auth"])
    assert exc.value.code == 2
