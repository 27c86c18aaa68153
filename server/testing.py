"""Helpers for tests and benchmarks that talk to a station app: users with tokens and a loopback
``TestClient`` (the Host guard refuses TestClient's default ``testserver``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from server.auth import USERS_FILE, UserStore

LOOPBACK_BASE_URL = "http://127.0.0.1"


def add_user(data_dir: Path, name: str, *roles: str) -> dict[str, str]:
    """Create user ``name`` in ``data_dir/users.json``; returns its ``Authorization`` header."""
    token = UserStore(Path(data_dir) / USERS_FILE).add(name, list(roles) or ["operator"])
    return {"Authorization": f"Bearer {token}"}


def loopback_client(app: Any, headers: dict[str, str] | None = None, **kwargs: Any) -> Any:
    """A ``TestClient`` whose requests and WebSockets go to ``127.0.0.1`` (not ``testserver``)."""
    from fastapi.testclient import TestClient

    class LoopbackClient(TestClient):
        def websocket_connect(self, url: str, *args: Any, **kw: Any) -> Any:
            if url.startswith("/"):
                url = "ws://127.0.0.1" + url
            return super().websocket_connect(url, *args, **kw)

    return LoopbackClient(app, base_url=LOOPBACK_BASE_URL, headers=headers, **kwargs)
