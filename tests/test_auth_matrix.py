"""Every route and WebSocket of the app × every kind of caller, against the table in docs/server.md.

The cases come from the app's own route table, so a route someone adds is covered at once: if the
docs table does not name it, ``test_docs_table_covers_every_route`` fails and says which one.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from starlette.websockets import WebSocketDisconnect

from server.app import ServerSettings, create_app
from server.runtime import RuntimeConfig
from server.testing import add_user, loopback_client

DOCS = Path(__file__).resolve().parent.parent / "docs" / "server.md"
CALLERS = ("none", "bad", "annotator", "operator", "admin", "owner")
ALLOWED: dict[str, set[str]] = {
    "public": set(CALLERS),
    "any": {"annotator", "operator", "admin", "owner"},
    "staff": {"operator", "admin", "owner"},
    "operator": {"operator", "owner"},
    "admin": {"admin", "owner"},
    "annotator": {"annotator"},
}
# Path parameter values that pass validation but name nothing (a 404 still proves auth passed, and
# an infinite MJPEG stream is never opened).
PARAMS = {"direction": "open", "episode_id": "999999", "handle": "0" * 16, "camera": "front",
          "name": "nosuch", "job_id": "999999", "path": "nosuch.json"}


def docs_table() -> dict[tuple[str, str], str]:
    text = DOCS.read_text(encoding="utf-8")
    block = text.split("<!-- route-table -->", 1)[1].split("<!-- /route-table -->", 1)[0]
    table: dict[tuple[str, str], str] = {}
    for line in block.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0] in ("GET", "POST", "PUT", "PATCH", "DELETE", "WS"):
            assert cells[2] in ALLOWED, f"unknown 'who' {cells[2]!r} in docs/server.md"
            table[(cells[0], cells[1])] = cells[2]
    return table


def app_routes(app: Any) -> list[tuple[str, str]]:
    """(method, path) of every route, WebSockets as ``WS``; mounts (static files) are skipped."""
    try:
        from fastapi.routing import iter_route_contexts

        routes = [(getattr(c, "methods", None), c.path, type(c.route).__name__)
                  for c in iter_route_contexts(app.routes)]
    except ImportError:  # older FastAPI: the routes are flat already
        routes = [(getattr(r, "methods", None), r.path, type(r).__name__) for r in app.routes]
    out = []
    for methods, path, kind in routes:
        if kind == "Mount":
            continue
        if "WebSocket" in kind:
            out.append(("WS", path))
        else:
            out += [(m, path) for m in sorted(methods or ()) if m != "HEAD"]
    return sorted(set(out))


@pytest.fixture(scope="module")
def station(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("matrix")
    headers = {
        "none": {},
        "bad": {"Authorization": "Bearer not-a-real-token"},
        "annotator": add_user(data, "ann", "annotator"),
        "operator": add_user(data, "op", "operator"),
        "admin": add_user(data, "adm", "admin"),
        "owner": add_user(data, "own", "operator", "admin"),
    }
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    with loopback_client(app) as client:
        yield app, client, headers


def _url(path: str) -> str:
    return re.sub(r"\{(\w+)(?::\w+)?\}", lambda m: PARAMS.get(m.group(1), "x"), path)  # {p:path} too


def test_docs_table_covers_every_route(station) -> None:
    app, _, _ = station
    table = docs_table()
    routes = app_routes(app)
    missing = [r for r in routes if r not in table]
    assert not missing, f"routes not in the docs/server.md route table: {missing}"
    stale = [r for r in table if r not in routes]
    assert not stale, f"docs/server.md names routes the app does not have: {stale}"


def test_every_route_for_every_caller(station) -> None:
    app, client, headers = station
    table = docs_table()
    wrong: list[str] = []
    for method, path in app_routes(app):
        if method == "WS":
            continue
        who = table.get((method, path))
        if who is None:
            continue  # reported by test_docs_table_covers_every_route
        for caller in CALLERS:
            body = {} if method in ("POST", "PUT", "PATCH") else None
            r = client.request(method, _url(path), headers=headers[caller], json=body)
            allowed = caller in ALLOWED[who]
            if allowed and r.status_code in (401, 403):
                wrong.append(f"{method} {path} as {caller}: {r.status_code} {r.text[:100]}")
            if not allowed:
                expected = 401 if caller in ("none", "bad") else 403
                if r.status_code != expected:
                    wrong.append(f"{method} {path} as {caller}: {r.status_code}, expected {expected}")
            if r.status_code >= 500:
                wrong.append(f"{method} {path} as {caller}: server error {r.status_code}")
    client.post("/api/recording/discard", headers=headers["operator"])
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("path", ["/ws/telemetry", "/ws/video?streams=front"])
def test_websockets_for_every_caller(station, path: str) -> None:
    _app, client, headers = station
    who = docs_table()[("WS", path.split("?")[0])]
    for caller in CALLERS:
        allowed = caller in ALLOWED[who]
        code = None
        try:
            with client.websocket_connect(path, headers=headers[caller]) as ws:
                if caller == "none":
                    ws.send_json({"hello": "no token"})  # a first message without a token
                message = ws.receive()
                code = message.get("code") if message["type"] == "websocket.close" else None
        except WebSocketDisconnect as exc:
            code = exc.code
        if allowed:
            assert code is None, f"{path} as {caller}: closed {code}"
        else:
            assert code == (4401 if caller in ("none", "bad") else 4403), f"{path} as {caller}: {code}"


def test_websocket_first_message_token(station) -> None:
    _, client, headers = station
    token = headers["operator"]["Authorization"].split()[1]
    with client.websocket_connect("/ws/telemetry") as ws:
        ws.send_json({"token": token})
        assert ws.receive_json()["type"] == "telemetry"


def test_websocket_by_session_cookie(station) -> None:
    _, client, headers = station
    token = headers["admin"]["Authorization"].split()[1]
    assert client.post("/api/auth/login", json={"token": token}).status_code == 200
    try:
        cookie = client.cookies.get("reflex_session")
        with client.websocket_connect("/ws/telemetry", headers={"Cookie": f"reflex_session={cookie}"}) as ws:
            assert ws.receive_json()["type"] == "telemetry"
    finally:
        client.cookies.clear()
