"""REST and WebSocket tests of the station server against the simulated station."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.app import ServerSettings, create_app
from server.auth import Role, UserStore
from server.runtime import RuntimeConfig
from server.streams import unpack_ws_frame
from server.testing import add_user, loopback_client


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("station")
    headers = add_user(data, "op", "operator")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    with loopback_client(app, headers) as c:
        yield c


def wait_for(predicate, timeout_s: float = 60.0, interval_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError("condition not reached in time")


def test_health_status_and_openapi(client: TestClient) -> None:
    assert client.get("/api/health").json() == {"ok": True, "running": True, "loop_running": True}
    status = client.get("/api/status").json()
    assert status["user"] == {"name": "op", "role": "operator", "roles": ["operator"]}
    assert status["mode"] == "reflex" and status["thresholds"]["onset_fn"] == 1.5
    assert "plastic_cup" in status["objects"]
    paths = client.get("/openapi.json").json()["paths"]
    for p in (
        "/api/session/mode",
        "/api/recording/start",
        "/api/episodes",
        "/api/sim/scripted",
        "/api/sim/reset",
    ):
        assert p in paths


@pytest.mark.parametrize(
    "method,path,body",
    [
        ("post", "/api/session/mode", {"mode": "turbo"}),
        ("post", "/api/session/mode", {}),
        ("post", "/api/session/mode", {"mode": "manual", "extra": 1}),
        ("post", "/api/gripper/close", {"steps": 0}),
        ("post", "/api/gripper/close", {"steps": "many"}),
        ("post", "/api/gripper/sideways", {"steps": 1}),
        ("post", "/api/recording/start", {"task": "   "}),
        ("post", "/api/recording/start", {}),
        ("post", "/api/recording/start", {"task": "t", "metadata": {"nested": {"a": 1}}}),
        ("post", "/api/sim/reset", {"object": "anvil"}),
        ("post", "/api/sim/reset", {"seed": -1}),
        ("put", "/api/sim/leader", {"joints_rad": [0, 0, 0], "gripper_pct": 50}),
        ("put", "/api/sim/leader", {"joints_rad": [0, 0, 0, 0, 9], "gripper_pct": 50}),
        ("put", "/api/sim/leader", {"joints_rad": [0, 0, 0, 0, 0], "gripper_pct": 101}),
        ("get", "/api/episodes/0", None),
        ("get", "/api/episodes/abc", None),
    ],
)
def test_malformed_requests_get_4xx_with_reason(client: TestClient, method: str, path: str, body) -> None:
    kwargs = {} if body is None else {"json": body}
    res = getattr(client, method)(path, **kwargs)
    assert 400 <= res.status_code < 500, res.text
    assert res.json()["detail"]


def test_non_json_body_is_422(client: TestClient) -> None:
    res = client.post("/api/session/mode", content=b"not json", headers={"content-type": "application/json"})
    assert res.status_code == 422


def test_state_conflicts_are_409(client: TestClient) -> None:
    client.post("/api/session/mode", json={"mode": "reflex"})
    res = client.post("/api/gripper/close", json={"steps": 1})
    assert res.status_code == 409 and "manual mode" in res.json()["detail"]
    assert client.post("/api/recording/stop").status_code == 409
    assert client.post("/api/recording/discard").status_code == 409
    assert client.get("/api/episodes/999999").status_code == 404


def test_telemetry_websocket_streams_loop_samples(client: TestClient) -> None:
    with client.websocket_connect("/ws/telemetry") as ws:
        samples = [ws.receive_json() for _ in range(10)]
    steps = [s["step"] for s in samples]
    assert steps == sorted(steps) and len(set(steps)) == 10
    s = samples[-1]
    for key in (
        "state",
        "fn",
        "thresholds",
        "shear",
        "cop",
        "slip",
        "gripper",
        "loop",
        "recording",
        "dropped",
    ):
        assert key in s
    assert s["thresholds"]["band_low"] < s["thresholds"]["band_high"]
    assert 15.0 < s["loop"]["hz"] < 35.0
    assert s["gripper"]["opening_mm"] > 60.0  # open at start
    assert s["tick_wall_s"] is not None and s["sent_wall_s"] >= s["tick_wall_s"]


def test_parallel_telemetry_clients(client: TestClient) -> None:
    with client.websocket_connect("/ws/telemetry") as a, client.websocket_connect("/ws/telemetry") as b:
        steps_a = [a.receive_json()["step"] for _ in range(10)]
        steps_b = [b.receive_json()["step"] for _ in range(10)]
    assert steps_a == sorted(steps_a) and steps_b == sorted(steps_b)
    assert len(set(steps_a)) == 10 and len(set(steps_b)) == 10


def test_latest_value_gives_a_slow_reader_the_newest_sample_only() -> None:
    import asyncio
    import threading

    from server.streams import LatestValue

    latest: LatestValue[int] = LatestValue()

    async def scenario() -> list[tuple[int, int | None]]:
        got = [await latest.next(0, timeout_s=2.0)]
        # The reader is busy while the producer thread publishes 100 more samples.
        producer = threading.Thread(target=lambda: [latest.publish(i) for i in range(1, 101)])
        producer.start()
        await asyncio.sleep(0.2)
        producer.join()
        got.append(await latest.next(got[0][0], timeout_s=2.0))
        got.append(await latest.next(got[1][0], timeout_s=0.05))  # nothing new: times out
        return got

    latest.publish(0)
    got = asyncio.run(scenario())
    assert got[0] == (1, 0)
    assert got[1] == (101, 100)  # skipped straight to the newest; no backlog of 100 samples
    assert got[2] == (101, 100)


def test_video_websocket_and_mjpeg(client: TestClient) -> None:
    with client.websocket_connect("/ws/video?streams=front,tactile_diff") as ws:
        seen: dict[str, list[int]] = {}
        for _ in range(12):
            header, jpeg = unpack_ws_frame(ws.receive_bytes())
            assert jpeg[:2] == b"\xff\xd8" and (header["width"], header["height"]) == (640, 480)
            seen.setdefault(header["stream"], []).append(header["seq"])
    assert set(seen) == {"front", "tactile_diff"}
    for seqs in seen.values():
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    with client.stream("GET", "/api/streams/wrist.mjpg") as res:
        assert res.status_code == 200 and res.headers["content-type"].startswith("multipart/x-mixed-replace")
        chunk = b""
        for part in res.iter_bytes():
            chunk += part
            if chunk.count(b"--reflexframe") >= 2:
                break
    assert b"image/jpeg" in chunk and b"\xff\xd8" in chunk
    assert client.get("/api/streams/nope.mjpg").status_code == 404


def test_manual_session_buttons_move_gripper(client: TestClient) -> None:
    assert client.post("/api/session/mode", json={"mode": "manual"}).status_code == 200
    assert client.post("/api/session/arm").json()["session"]["armed"] is True
    before = client.get("/api/status").json()
    for _ in range(3):
        assert client.post("/api/gripper/close", json={"steps": 2}).status_code == 200
    with client.websocket_connect("/ws/telemetry") as ws:
        cmd = wait_for(lambda: (s := ws.receive_json())["gripper"]["command_mm"] < 65.0 and s, 10.0, 0.0)
    assert cmd["state"] == "manual"
    assert before["armed"] is True
    assert client.post("/api/session/estop").json()["session"]["estopped"] is True
    assert client.post("/api/session/arm").json()["session"]["estopped"] is False
    assert client.post("/api/session/disarm").json()["session"]["armed"] is False
    client.post("/api/session/mode", json={"mode": "reflex"})


def test_recording_start_conflict_discard(client: TestClient) -> None:
    res = client.post("/api/recording/start", json={"task": "hold still", "metadata": {"note": "x"}})
    assert res.status_code == 200
    assert client.post("/api/recording/start", json={"task": "again"}).status_code == 409
    assert client.post("/api/session/mode", json={"mode": "manual"}).status_code == 409
    assert client.post("/api/sim/reset").status_code == 409
    wait_for(lambda: client.get("/api/status").json()["recording"]["frames"] > 3, 10.0)
    assert client.post("/api/recording/discard").status_code == 200
    assert client.get("/api/status").json()["recording"] is None


def test_scripted_reflex_episode_is_saved_and_listed(client: TestClient) -> None:
    before = client.get("/api/episodes").json()["count"]
    res = client.post("/api/sim/scripted", json={"record": True, "task": "pick and place"})
    assert res.status_code == 200 and res.json()["session"]["scripted"] is not None
    assert client.post("/api/sim/scripted", json={"record": True}).status_code == 409
    # The save runs on its own thread after the run ends: done when nothing is being saved either.
    status = wait_for(lambda: (s := client.get("/api/status").json())["scripted"] is None
                      and s["saving"] is None and s, 90.0, 0.5)
    assert status["last_scripted"]["finished"] is True
    episodes = client.get("/api/episodes").json()
    assert episodes["count"] == before + 1
    newest = episodes["episodes"][0]
    assert newest["mode"] == "reflex" and newest["task"] == "pick and place" and newest["length_frames"] > 100
    assert newest["suggested_outcome"] in ("stable", "loose", "drop")
    detail = client.get(f"/api/episodes/{newest['id']}").json()
    assert detail["episode_index"] == newest["episode_index"] and "extra" in detail


def test_reset_scene_changes_object(client: TestClient) -> None:
    res = client.post("/api/sim/reset", json={"object": "paper_cup", "seed": 5, "disturbance": True})
    assert res.status_code == 200
    scene = res.json()["session"]["scene"]
    assert scene == {
        "seed": 5,
        "object": "paper_cup",
        "disturbance": True,
        "used": False,
        "cup_mode": "on_table",
    }
    with client.websocket_connect("/ws/telemetry") as ws:  # telemetry follows the rebuilt loop
        seeds = [ws.receive_json()["session"]["scene"]["seed"] for _ in range(5)]
    assert seeds[-1] == 5


# --- auth -----------------------------------------------------------------------------------------


def test_user_store_hashes_tokens(tmp_path: Path) -> None:
    store = UserStore(tmp_path / "users.json")
    token = store.add("ana", "annotator")
    text = (tmp_path / "users.json").read_text()
    assert token not in text and "ana" in text
    assert store.authenticate(token).role is Role.ANNOTATOR
    assert store.authenticate(token + "x") is None
    with pytest.raises(ValueError, match="exists"):
        store.add("ana", "operator")
    with pytest.raises(ValueError, match="unknown role"):
        store.add("bob", "pilot")
    with pytest.raises(ValueError, match="invalid user name"):
        store.add("../x", "admin")
    store.remove("ana")
    assert store.authenticate(token) is None


def test_roles_enforced(tmp_path: Path) -> None:
    store = UserStore(tmp_path / "users.json")
    op, ann, adm = store.add("op", "operator"), store.add("ann", "annotator"), store.add("adm", "admin")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path)))
    with loopback_client(app) as c:
        assert c.get("/api/status").status_code == 401
        assert c.get("/api/status", headers={"Authorization": "Bearer wrong"}).status_code == 401
        # Annotators label blind: no session details for them; admins see them.
        assert c.get("/api/status", headers={"Authorization": f"Bearer {ann}"}).status_code == 403
        assert c.get("/api/status", headers={"Authorization": f"Bearer {adm}"}).status_code == 200
        for tok in (ann, adm):
            h = {"Authorization": f"Bearer {tok}"}
            res = c.post("/api/session/arm", headers=h)
            assert res.status_code == 403 and "only an operator" in res.json()["detail"]
            assert c.post("/api/recording/start", json={"task": "x"}, headers=h).status_code == 403
        h = {"Authorization": f"Bearer {op}"}
        assert c.post("/api/session/arm", headers=h).status_code == 200
        assert c.get("/api/status", headers=h).json()["user"]["name"] == "op"
        with c.websocket_connect("/ws/telemetry", headers={"Authorization": f"Bearer {adm}"}) as ws:
            assert json.loads(ws.receive_text())["type"] == "telemetry"
