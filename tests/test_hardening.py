"""Regression tests of issue #16's defects (each named by its number) and of the sign-in flow."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest
from starlette.websockets import WebSocketDisconnect

from server.app import ServerSettings, create_app
from server.auth import OWNER_NAME, SESSION_COOKIE, UserStore
from server.runtime import RuntimeConfig
from server.testing import add_user, loopback_client


@pytest.fixture(scope="module")
def station(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("hardening")
    users = {"op": add_user(data, "op", "operator"), "ann": add_user(data, "ann", "annotator"),
             "adm": add_user(data, "adm", "admin")}
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    with loopback_client(app) as client:
        yield data, client, users


# 1 -------------------------------------------------------------------------------------------------

def test_1_no_token_sees_no_episode_details(station) -> None:
    _, c, users = station
    for path in ("/api/episodes", "/api/episodes/1", "/api/status", "/api/streams"):
        assert c.get(path).status_code == 401, path
        assert c.get(path, headers=users["ann"]).status_code == 403, path


# 2 -------------------------------------------------------------------------------------------------

def test_2_bad_metadata_leaves_no_staging_and_recording_still_starts(station) -> None:
    data, c, users = station
    op = users["op"]
    body = '{"task":"t","metadata":{"\\ud800":"x"}}'
    r = c.post("/api/recording/start", content=body, headers={**op, "Content-Type": "application/json"})
    assert r.status_code == 422 and "lone surrogate" in r.text
    staging = data / "datasets" / "station" / ".staging"
    assert not staging.exists() or not any(staging.iterdir())
    r = c.post("/api/recording/start", json={"task": "t", "metadata": {"a": "b"}}, headers=op)
    assert r.status_code == 200, r.text
    assert c.post("/api/recording/discard", headers=op).status_code == 200


def test_2_writer_refuses_unstorable_metadata_before_staging(tmp_path: Path) -> None:
    from storage.errors import DatasetError
    from storage.features import FeatureSpec
    from storage.metadata import EpisodeMetadata
    from storage.writer import DatasetWriter

    features = {"observation.state": FeatureSpec("float32", (2,), ("a", "b")),
                "action": FeatureSpec("float32", (2,), ("a", "b"))}
    with DatasetWriter(tmp_path / "ds", features, fps=10) as writer:
        with pytest.raises(DatasetError, match="cannot be stored"):
            writer.start_episode("t", EpisodeMetadata(extra={"\ud800": "x"}))
        assert not list((tmp_path / "ds").glob(".staging/episode-*"))
        assert writer.start_episode("t") == 0  # not wedged
        writer.discard_episode()


# 3 -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("path", ["/api/session/arm", "/api/session/estop", "/api/sim/reset"])
def test_3_cross_origin_requests_are_refused(station, path: str) -> None:
    _, c, users = station
    before = c.get("/api/status", headers=users["op"]).json()
    r = c.post(path, headers={**users["op"], "Origin": "http://evil.example"})
    assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
    r = c.post(path, headers={**users["op"], "Sec-Fetch-Site": "cross-site"})
    assert r.status_code == 403
    after = c.get("/api/status", headers=users["op"]).json()
    assert (after["armed"], after["estopped"], after["scene"]) == (before["armed"], before["estopped"],
                                                                   before["scene"])


def test_3_same_origin_and_foreign_host(station) -> None:
    _, c, users = station
    r = c.post("/api/session/disarm", headers={**users["op"], "Origin": "http://127.0.0.1"})
    assert r.status_code == 200
    r = c.get("/api/health", headers={"Host": "rebind.evil.example"})
    assert r.status_code == 421
    r = c.get("/api/health", headers={"Host": "localhost:8000"})
    assert r.status_code == 200


def test_3_foreign_origin_websocket_is_closed_4403(station) -> None:
    _, c, users = station
    with pytest.raises(WebSocketDisconnect) as info, c.websocket_connect(
            "/ws/telemetry", headers={**users["op"], "Origin": "http://evil.example"}) as ws:
        ws.receive_text()
    assert info.value.code == 4403
    with c.websocket_connect("/ws/telemetry", headers={**users["op"], "Origin": "http://127.0.0.1"}) as ws:
        assert json.loads(ws.receive_text())["type"] == "telemetry"


def test_3_configured_origin_and_host(tmp_path: Path) -> None:
    from server.security import GuardConfig

    op = add_user(tmp_path, "op", "operator")
    guard = GuardConfig(allowed_hosts=("station.lab",), allowed_origins=("https://console.lab:8443",))
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path), guard=guard))
    from fastapi.testclient import TestClient

    c = TestClient(app, base_url="http://station.lab")  # lifespan not run: auth checks only
    assert c.get("/api/auth/me", headers=op).status_code == 200
    r = c.post("/api/auth/logout", headers={"Origin": "https://console.lab:8443"})
    assert r.status_code == 200
    assert c.post("/api/auth/logout", headers={"Origin": "https://other.lab"}).status_code == 403


# 4 -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("path", ["/api/streams/wrist.mjpg", "/api/streams", "/api/sim/pose",
                                  "/api/sim/leader"])
def test_4_annotators_cannot_watch_the_live_station(station, path: str) -> None:
    _, c, users = station
    assert c.get(path, headers=users["ann"]).status_code == 403


# 5 -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["contact", "visual"])
def test_5_huge_episode_index_is_422_not_500(station, kind: str) -> None:
    _, c, users = station
    body = {"dataset_id": 1, "episode_indices": [2**63], "export": False}
    r = c.post(f"/api/admin/screening/{kind}", json=body, headers=users["adm"])
    assert r.status_code == 422


# 6 -------------------------------------------------------------------------------------------------

def test_6_csv_export_neutralizes_formulas() -> None:
    import csv
    import io

    from storage.labels_export import csv_cell

    for text in ("=cmd|' /C calc'!A0", "+1+1", "-2+3", "@SUM(A1)", "\t=1", "\r=1"):
        assert csv_cell(text) == "'" + text
    assert csv_cell("fine note") == "fine note" and csv_cell(-0.5) == -0.5 and csv_cell(True) == "true"
    from storage.labels_export import FIELDS, LabelRow, to_csv

    values = {f: None for f in FIELDS}
    values["note"] = "=cmd|' /C calc'!A0"
    row = LabelRow(**values)
    cells = next(iter(csv.DictReader(io.StringIO(to_csv([row])))))
    assert cells["note"] == "'=cmd|' /C calc'!A0"


# 7 -------------------------------------------------------------------------------------------------

def test_7_tokens_in_urls_are_not_accepted(station) -> None:
    _, c, users = station
    token = users["op"]["Authorization"].split()[1]
    r = c.get("/api/status", params={"token": token})
    assert r.status_code == 401 and "not accepted" in r.json()["detail"]
    with pytest.raises(WebSocketDisconnect) as info, \
            c.websocket_connect(f"/ws/telemetry?token={token}") as ws:
        ws.send_json({})
        ws.receive_text()
    assert info.value.code == 4401


# 8 -------------------------------------------------------------------------------------------------

def test_8_index_and_secrets_are_private(station) -> None:
    data, c, users = station
    c.get("/api/episodes", headers=users["op"])
    for name in ("index.sqlite", "index.sqlite-wal", "users.json"):
        path = data / name
        assert path.exists(), name
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, name


def test_8_existing_world_readable_index_is_made_private(tmp_path: Path) -> None:
    from storage.index import open_index

    path = tmp_path / "index.sqlite"
    path.touch()
    os.chmod(path, 0o644)
    open_index(f"sqlite:///{path}").close()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


# minor ---------------------------------------------------------------------------------------------

def test_request_size_limit_is_413(station) -> None:
    _, c, users = station
    big = b'{"task":"' + b"x" * (10 << 20) + b'"}'
    r = c.post("/api/recording/start", content=big,
               headers={**users["op"], "Content-Type": "application/json"})
    assert r.status_code == 413 and "over" in r.json()["detail"]


def test_strict_types_no_bool_to_int(station) -> None:
    _, c, users = station
    c.post("/api/session/mode", json={"mode": "manual"}, headers=users["op"])
    r = c.post("/api/gripper/close", json={"steps": True}, headers=users["op"])
    assert r.status_code == 422 and "integer" in r.text
    c.post("/api/session/mode", json={"mode": "reflex"}, headers=users["op"])


def test_lone_surrogate_gets_a_clear_422(station) -> None:
    _, c, users = station
    r = c.post("/api/recording/start", content='{"task":"\\udfff"}',
               headers={**users["op"], "Content-Type": "application/json"})
    assert r.status_code == 422 and "unicode" in r.text.lower() and "codec" not in r.text


# sign-in -------------------------------------------------------------------------------------------

def test_one_time_login_code_gives_an_httponly_strict_cookie(tmp_path: Path) -> None:
    store = UserStore(tmp_path / "users.json")
    owner_token = store.ensure_owner()
    assert owner_token and store.ensure_owner() is None  # only on the first start
    code = store.issue_login_code(OWNER_NAME)
    assert code not in (tmp_path / "users.json").read_text()
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path)))
    c = loopback_client(app)
    r = c.post("/api/auth/login", json={"code": code})
    assert r.status_code == 200 and r.json()["user"]["roles"] == ["admin", "operator"]
    set_cookie = r.headers["set-cookie"].lower()
    assert "httponly" in set_cookie and "samesite=strict" in set_cookie and SESSION_COOKIE in set_cookie
    assert c.get("/api/auth/me").json()["user"]["name"] == OWNER_NAME
    c.cookies.clear()
    assert c.post("/api/auth/login", json={"code": code}).status_code == 401  # spent
    assert c.post("/api/auth/login", json={"token": "nope"}).status_code == 401
    assert c.post("/api/auth/login", json={"token": owner_token}).status_code == 200
    store.remove(OWNER_NAME)
    assert c.get("/api/auth/me").status_code == 401  # a removed user's session ends


def test_expired_login_code_is_refused(tmp_path: Path) -> None:
    store = UserStore(tmp_path / "users.json")
    store.add("op", "operator")
    code = store.issue_login_code("op", ttl_s=10, now_s=1000.0)
    assert store.redeem_login_code(code, now_s=1011.0) is None
    code = store.issue_login_code("op", ttl_s=10, now_s=1000.0)
    assert store.redeem_login_code(code, now_s=1005.0).name == "op"


def test_forged_session_cookie_is_refused(station) -> None:
    _data, c, users = station
    token = users["op"]["Authorization"].split()[1]
    c.post("/api/auth/login", json={"token": token})
    value = c.cookies.get(SESSION_COOKIE)
    c.cookies.clear()
    _name, expires, nonce, mac = value.split(".")
    forged = f"adm.{expires}.{nonce}.{mac}"
    assert c.get("/api/auth/me", headers={"Cookie": f"{SESSION_COOKIE}={forged}"}).status_code == 401
    assert c.get("/api/auth/me", headers={"Cookie": f"{SESSION_COOKIE}={value}"}).status_code == 200


def test_first_serve_creates_owner_and_prints_a_one_time_link(tmp_path: Path) -> None:
    import re
    import socket
    import subprocess
    import sys
    import time
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--data-dir", str(tmp_path),
                             "--port", str(port), "--viewer-port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)
    try:
        lines = []
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "/login#code=" in line or not line:
                break
        text = "".join(lines)
        assert "created user 'owner'" in text, text
        code = re.search(r"/login#code=(\S+)", text).group(1)
        assert stat.S_IMODE((tmp_path / "users.json").stat().st_mode) == 0o600
        while time.monotonic() < deadline:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/api/health", timeout=2)
                break
            except OSError:
                time.sleep(0.3)
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/auth/login", method="POST",
                                     data=json.dumps({"code": code}).encode(),
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=30) as res:
            assert res.status == 200 and "samesite=strict" in res.headers["set-cookie"].lower()
            assert json.loads(res.read())["user"]["name"] == OWNER_NAME
    finally:
        proc.kill()
        proc.wait(30)
