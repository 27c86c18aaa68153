"""An emergency stop is cleared only by an explicit re-arm: every motion path refuses while e-stopped.

Also the header's safety state (ARMED / DISARMED / E-STOP / FAULT) that the console shows, the
simulator's real-time factor and the two clocks of a recording's duration.
"""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from server.app import ServerSettings, create_app
from server.runtime import RuntimeConfig
from server.testing import add_user, loopback_client


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("safety")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    with loopback_client(app, headers=add_user(data, "op", "operator", "admin")) as c:
        yield c


def _status(client: TestClient) -> dict:
    return client.get("/api/status").json()


def _joints(client: TestClient) -> list[float]:
    return client.get("/api/sim/pose").json()["joints_rad"]


def _settled_opening_mm(client: TestClient, timeout_s: float = 5.0) -> float:
    """The gripper's opening once it has stopped moving: a command sent while armed (an earlier
    test's arm/disarm) is still completed by the gripper's own position loop after a disarm."""
    deadline = time.monotonic() + timeout_s
    last = client.get("/api/sim/pose").json()["opening_mm"]
    while True:
        time.sleep(0.25)
        now = client.get("/api/sim/pose").json()["opening_mm"]
        if abs(now - last) < 0.05 or time.monotonic() > deadline:
            return now
        last = now


def _record_then_stop_in_background(client: TestClient, task: str):  # type: ignore[no-untyped-def]
    """Record a few frames, then POST stop on a thread; (episode index, the stop's JSON, the thread)."""
    import threading

    assert client.post("/api/recording/start", json={"task": task}).status_code == 200
    deadline = time.monotonic() + 10
    while _status(client)["recording"]["frames"] < 3:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    index = _status(client)["recording"]["episode_index"]
    result: dict = {}
    stopper = threading.Thread(target=lambda: result.update(client.post("/api/recording/stop").json()))
    stopper.start()
    return index, result, stopper


@pytest.fixture
def estopped(client: TestClient):
    assert client.post("/api/session/arm").status_code == 200
    res = client.post("/api/session/estop").json()["session"]
    assert res["estopped"] is True and res["armed"] is False
    assert res["safety"]["state"] == "estop"
    yield client
    client.post("/api/session/arm")
    client.post("/api/session/disarm")


def _refused_while_estopped(res) -> None:
    assert res.status_code == 409, res.text
    assert "emergency stop" in res.json()["detail"] and "re-arm" in res.json()["detail"]


def test_scripted_operator_refuses_and_keeps_the_estop(estopped: TestClient) -> None:
    before = _joints(estopped)
    _refused_while_estopped(estopped.post("/api/sim/scripted", json={"record": True}))
    time.sleep(0.5)
    status = _status(estopped)
    assert status["estopped"] is True and status["armed"] is False
    assert status["scripted"] is None and status["recording"] is None
    assert _joints(estopped) == before


def test_sim_reset_refuses_while_estopped(estopped: TestClient) -> None:
    seed = _status(estopped)["scene"]["seed"]
    _refused_while_estopped(estopped.post("/api/sim/reset", json={"seed": 77}))
    status = _status(estopped)
    assert status["scene"]["seed"] == seed and status["estopped"] is True


def test_recording_start_refuses_while_estopped(estopped: TestClient) -> None:
    _refused_while_estopped(estopped.post("/api/recording/start", json={"task": "t"}))
    assert _status(estopped)["recording"] is None


def test_leader_and_gripper_buttons_refuse_while_estopped(estopped: TestClient) -> None:
    pose = estopped.get("/api/sim/leader").json()
    moved = [v + 0.2 for v in pose["joints_rad"]]
    _refused_while_estopped(estopped.put("/api/sim/leader", json={"joints_rad": moved, "gripper_pct": 10.0}))
    assert estopped.get("/api/sim/leader").json()["joints_rad"] == pose["joints_rad"]
    assert estopped.post("/api/session/mode", json={"mode": "manual"}).status_code == 200
    try:
        _refused_while_estopped(estopped.post("/api/gripper/close", json={"steps": 3}))
    finally:
        estopped.post("/api/session/mode", json={"mode": "reflex"})


def test_teleop_and_reflex_do_not_move_the_arm_while_estopped(estopped: TestClient) -> None:
    # Move the virtual leader behind the API's back: the teleop thread must still not follow it, and
    # the reflex loop's gripper commands are held (the station is not armed) or refused by the
    # latched follower.
    rt = estopped.app.state.runtime
    rig = rt._rig
    opening = _settled_opening_mm(estopped)
    before = _joints(estopped)
    refused = rig.actuation_refused + rig.gripper.frozen_held
    leader = rig.station.leader.read_state()
    try:
        rig.station.leader.set_pose([v + 0.3 for v in leader.joints_rad], 0.0)  # far away, gripper shut
        time.sleep(1.0)
        pose = estopped.get("/api/sim/pose").json()
        assert pose["joints_rad"] == before
        assert abs(pose["opening_mm"] - opening) < 0.5
        assert rig.actuation_refused + rig.gripper.frozen_held > refused
    finally:  # later tests arm again: leave the leader where it was, not shut
        rig.station.leader.set_pose(list(leader.joints_rad), leader.gripper_pct)


def test_nothing_moves_while_disarmed_not_even_the_gripper(client: TestClient) -> None:
    # Disarmed (not e-stopped): a leader closed behind the API's back moves neither the arm nor the
    # gripper; the reflex loop keeps running and its commands are held until an operator arms.
    assert client.post("/api/session/disarm").status_code == 200
    rt = client.app.state.runtime
    rig = rt._rig
    assert rig.gripper.frozen
    opening = _settled_opening_mm(client)
    before = _joints(client)
    held = rig.gripper.frozen_held
    leader = rig.station.leader.read_state()
    try:
        rig.station.leader.set_pose([v + 0.3 for v in leader.joints_rad], 0.0)  # far away, gripper shut
        time.sleep(1.0)
        pose = client.get("/api/sim/pose").json()
        # The arm may still settle onto its last target (< 1 mrad); it never follows the 0.3 rad move.
        assert all(abs(a - b) < 0.01 for a, b in zip(pose["joints_rad"], before, strict=True))
        assert abs(pose["opening_mm"] - opening) < 0.5
        assert rig.gripper.frozen_held > held  # the loop ran and its commands were held
    finally:
        rig.station.leader.set_pose(list(leader.joints_rad), leader.gripper_pct)
    assert client.post("/api/session/arm").status_code == 200
    assert not rt._rig.gripper.frozen
    assert client.post("/api/session/disarm").status_code == 200


def test_only_arm_clears_the_estop_and_then_scripted_runs(estopped: TestClient) -> None:
    res = estopped.post("/api/session/arm").json()["session"]
    assert res["estopped"] is False and res["armed"] is True and res["safety"]["state"] == "armed"
    res = estopped.post("/api/sim/scripted", json={"record": False})
    assert res.status_code == 200 and res.json()["session"]["scripted"] is not None
    # An e-stop during the run stops it and latches again.
    stopped = estopped.post("/api/session/estop").json()["session"]
    assert stopped["scripted"] is None and stopped["estopped"] is True
    assert stopped["last_scripted"]["reason"] == "emergency stop"


def test_scripted_arms_a_disarmed_station_but_reset_never_clears_a_latch(client: TestClient) -> None:
    client.post("/api/session/arm")
    assert client.post("/api/session/disarm").json()["session"]["safety"]["state"] == "disarmed"
    res = client.post("/api/sim/scripted", json={"record": False})
    assert res.status_code == 200 and res.json()["session"]["armed"] is True
    client.post("/api/session/disarm")  # stops the run
    assert _status(client)["scripted"] is None
    # A scene rebuilt while latched (only internal paths can do it) comes up latched.
    rt = client.app.state.runtime
    client.post("/api/session/estop")
    with rt._lock:
        rt._reset_locked(rt._rig.seed + 1, rt._rig.object_name, rt._rig.disturbance)
    status = _status(client)
    assert status["estopped"] is True
    assert rt._rig.station.follower.read_state().estopped is True
    client.post("/api/session/arm")
    client.post("/api/session/disarm")


def test_fault_state_names_its_reason(client: TestClient) -> None:
    rt = client.app.state.runtime
    rig = rt._rig
    rig.loop.stop()
    try:
        safety = _status(client)["safety"]
        assert safety["state"] == "fault" and "control loop" in safety["reason"]
    finally:
        client.post("/api/sim/reset")  # a fresh scene has a fresh loop
    assert _status(client)["safety"]["state"] == "disarmed"


def test_real_time_factor_and_recording_clocks(client: TestClient) -> None:
    deadline = time.monotonic() + 10
    while (rtf := _status(client)["sim"]["real_time_factor"]) is None:
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert 0.05 < rtf <= 1.2  # the simulated world never runs ahead of the wall clock at rate 1
    assert client.post("/api/recording/start", json={"task": "clocks"}).status_code == 200
    time.sleep(1.5)
    rec = _status(client)["recording"]
    assert rec["wall_elapsed_s"] >= rec["sim_elapsed_s"] - 0.05 > 0
    assert rec["recorded_s"] == pytest.approx(rec["frames"] / 30)
    episode = client.post("/api/recording/stop").json()["episode"]
    assert episode["duration_s"] == pytest.approx(episode["frames"] / 30)
    assert episode["wall_duration_s"] >= 1.5 and "simulated clock" in episode["duration_clock"]


def test_status_and_telemetry_show_saving_while_an_episode_is_written(client: TestClient) -> None:

    rt = client.app.state.runtime
    writer = rt._writer
    original = writer.save_episode

    def slow_save(**kwargs):  # the real save, made slow enough to watch
        time.sleep(2.0)
        return original(**kwargs)

    writer.save_episode = slow_save
    try:
        index, result, stopper = _record_then_stop_in_background(client, "slow save")
        time.sleep(0.5)
        t0 = time.monotonic()
        status = _status(client)
        assert time.monotonic() - t0 < 1.0  # not blocked behind the save
        assert status["saving"]["episode_index"] == index and status["recording"] is None
        with client.websocket_connect("/ws/telemetry") as ws:
            assert ws.receive_json()["session"]["saving"]["episode_index"] == index
        stopper.join(20)
        assert result["episode"]["episode_index"] == index
        assert _status(client)["saving"] is None
    finally:
        writer.save_episode = original


def test_teleoperation_and_requests_go_on_while_an_episode_is_saved(client: TestClient) -> None:
    """The save runs on its own thread: the teleop thread keeps ticking and arm/disarm answer at
    once; a new recording waits for the save and gets the next episode."""
    import threading

    rt = client.app.state.runtime
    writer = rt._writer
    original = writer.save_episode
    entered, release = threading.Event(), threading.Event()

    def held_save(**kwargs):
        entered.set()
        release.wait(20.0)
        return original(**kwargs)

    writer.save_episode = held_save
    try:
        index, result, stopper = _record_then_stop_in_background(client, "held save")
        assert entered.wait(10.0)
        ticks_at = rt._clock_samples[-1][0]
        assert client.post("/api/session/arm").status_code == 200
        assert client.post("/api/session/disarm").status_code == 200
        time.sleep(0.5)
        assert rt._clock_samples[-1][0] > ticks_at + 0.2, "the teleop thread stopped during the save"
        assert not release.is_set() and _status(client)["saving"]["episode_index"] == index
        starter: dict = {}
        start = threading.Thread(target=lambda: starter.update(
            res=client.post("/api/recording/start", json={"task": "after the save"})))
        start.start()
        time.sleep(0.3)
        assert start.is_alive()  # waits for the writer's one episode to be saved
        release.set()
        stopper.join(20)
        start.join(20)
        assert result["episode"]["episode_index"] == index
        assert starter["res"].status_code == 200, starter["res"].text
        assert _status(client)["recording"]["episode_index"] == index + 1
        client.post("/api/recording/discard")
    finally:
        release.set()
        writer.save_episode = original
