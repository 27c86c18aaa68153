"""Policy rollouts on the live simulated station over REST (``/api/deploy``, ``server.deploy``).

A scripted reflex episode is recorded first; its replay is the policy. The scene is reset to the
demonstration's seed so the replayed arm finds the cup where the demonstration did.
"""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from server.app import ServerSettings, create_app
from server.runtime import RuntimeConfig
from server.testing import add_user, loopback_client

BODY = {"arbiter": True, "schedule": "act", "g_close_mm": 60.0, "g_open_mm": 66.0}


def wait_for(predicate, timeout_s: float = 90.0, interval_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError("condition not reached in time")


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("station")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    with loopback_client(app, headers=add_user(data, "op", "operator", "admin")) as c:
        seed = c.get("/api/status").json()["scene"]["seed"]
        assert c.post("/api/sim/scripted", json={"record": True}).status_code == 200
        wait_for(lambda: c.get("/api/status").json()["episodes_saved"] == 1)
        c.app_seed = seed
        yield c


def _reset(client: TestClient) -> None:
    # A latched e-stop (a previous test's) refuses a scene reset: only an explicit arm clears it.
    assert client.post("/api/session/arm").status_code == 200
    assert client.post("/api/sim/reset", json={"seed": client.app_seed}).status_code == 200
    assert client.post("/api/session/arm").status_code == 200


def test_checkpoints_list_the_recorded_demo(client: TestClient) -> None:
    ids = [c["id"] for c in client.get("/api/deploy/checkpoints").json()["checkpoints"]]
    assert "replay:station#0" in ids


def test_bad_requests_are_4xx_and_leave_nothing_running(client: TestClient) -> None:
    assert client.post("/api/deploy/start", json={**BODY, "checkpoint": "replay:nope#0"}).status_code == 404
    assert client.post("/api/deploy/start", json={**BODY, "checkpoint": "/etc"}).status_code == 404
    res = client.post("/api/deploy/start", json={**BODY, "checkpoint": "x", "schedule": "fast"})
    assert res.status_code == 422
    bad = {**BODY, "checkpoint": "replay:station#0", "g_close_mm": 66.0, "g_open_mm": 60.0}
    res = client.post("/api/deploy/start", json=bad)
    assert res.status_code == 400 and "g_open_mm" in res.json()["detail"]
    assert client.post("/api/deploy/stop").status_code == 409
    assert client.get("/api/deploy/status").json()["active"] is False
    client.post("/api/session/disarm")
    res = client.post("/api/deploy/start", json={**BODY, "checkpoint": "replay:station#0"})
    assert res.status_code == 409 and "arm" in res.json()["detail"]


def test_arbiter_rollout_records_an_episode_and_estop_ends_it(client: TestClient) -> None:
    _reset(client)
    res = client.post("/api/deploy/start", json={**BODY, "checkpoint": "replay:station#0"})
    assert res.status_code == 200, res.text
    st = res.json()
    assert st["active"] and st["mode"] == "policy_arbiter" and st["checkpoint_id"] == "replay:station#0"
    # Another start, a scene reset or the scripted operator conflict while it runs.
    again = client.post("/api/deploy/start", json={**BODY, "checkpoint": "replay:station#0"})
    assert again.status_code == 409
    assert client.post("/api/sim/reset", json={}).status_code == 409
    # The replayed demonstration closes on the cup: the arbiter hands the gripper to the reflex.
    st = wait_for(lambda: (s := client.get("/api/deploy/status").json())["arbiter"]["reflex_active"] and s)
    assert st["phase"] == "running" and st["arbiter"]["authority"] == "reflex"
    assert 5.0 <= st["policy"]["rate_hz"] <= 20.0  # 15 Hz target, loose on a loaded machine
    assert st["policy"]["mean_inference_ms"] is not None
    # Emergency stop wins: the rollout ends and its episode is saved for labeling.
    assert client.post("/api/session/estop").status_code == 200
    st = wait_for(lambda: not (s := client.get("/api/deploy/status").json())["active"] and s, timeout_s=10)
    assert st["last"]["reason"] == "emergency stop"
    episode = st["last"]["episode"]
    assert episode["mode"] == "policy_arbiter" and episode["frames"] > 0
    listed = client.get("/api/episodes").json()
    rows = listed["episodes"] if isinstance(listed, dict) else listed
    assert any(r["mode"] == "policy_arbiter" and r["operator"] == "policy:replay:station#0" for r in rows)
    # The follower is e-stopped: nothing of the policy moves it any more.
    assert client.get("/api/status").json()["estopped"] is True


def test_policy_only_rollout_start_stop(client: TestClient) -> None:
    _reset(client)
    res = client.post("/api/deploy/start", json={**BODY, "arbiter": False, "schedule": "pi05",
                                                 "checkpoint": "replay:station#0"})
    assert res.status_code == 200, res.text
    wait_for(lambda: client.get("/api/deploy/status").json()["policy"]["actions"] >= 10)
    st = client.get("/api/deploy/status").json()
    assert st["mode"] == "policy" and st["arbiter"]["authority"] == "policy"
    assert st["arbiter"]["reflex_active"] is False
    st = client.post("/api/deploy/stop").json()
    assert st["active"] is False and st["last"]["episode"]["mode"] == "policy"
    # Back on the station's own controller: the scene can be reset again.
    assert client.post("/api/sim/reset", json={}).status_code == 200


def test_disarm_during_a_rollout_ends_it_and_the_arm_stays_put(client: TestClient) -> None:
    _reset(client)
    res = client.post("/api/deploy/start", json={**BODY, "schedule": "pi05", "record": False,
                                                 "checkpoint": "replay:station#0"})
    assert res.status_code == 200, res.text
    wait_for(lambda: client.get("/api/deploy/status").json()["policy"]["actions"] >= 15)
    assert client.post("/api/session/disarm").status_code == 200
    st = wait_for(lambda: not (s := client.get("/api/deploy/status").json())["active"] and s, timeout_s=10)
    assert st["last"]["reason"] == "disarmed" and st["last"]["episode"] is None  # record: false
    # Disarmed: neither the policy nor the leader drives the arm any more (once the arm has reached
    # the last target it was sent, it stays there).
    time.sleep(1.5)
    before = client.get("/api/sim/pose").json()["joints_rad"]
    time.sleep(1.0)
    after = client.get("/api/sim/pose").json()["joints_rad"]
    assert max(abs(a - b) for a, b in zip(before, after, strict=True)) < 1e-3
