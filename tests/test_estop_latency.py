"""The emergency stop never queues behind a blocked tick or an arm in progress.

The teleop tick holds the runtime lock across the devices' reads; during a serial unplug a read
times out on every tick, and a save holds the lock for about a second. A stop must act at once, so
these tests block a device call on an event and require the stop to return while it is blocked.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from server.app import ServerSettings, create_app
from server.runtime import RuntimeConfig, StationRuntime
from server.testing import add_user, loopback_client

BLOCK_S = 20.0  # the blocked call gives up after this; the stop must return long before


@pytest.fixture
def station(tmp_path) -> Iterator[tuple[Any, StationRuntime]]:  # type: ignore[no-untyped-def]
    runtimes: list[StationRuntime] = []

    def factory(config: RuntimeConfig) -> StationRuntime:
        runtimes.append(StationRuntime(config))
        return runtimes[-1]

    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path)), runtime_factory=factory)
    with loopback_client(app, headers=add_user(tmp_path, "op", "operator", "admin")) as client:
        yield client, runtimes[0]


def _blocking(original, entered: threading.Event, release: threading.Event):  # type: ignore[no-untyped-def]
    def call(*args, **kwargs):  # type: ignore[no-untyped-def]
        entered.set()
        release.wait(BLOCK_S)
        return original(*args, **kwargs)

    return call


def _in_thread(fn) -> tuple[threading.Thread, list]:  # type: ignore[no-untyped-def]
    out: list = []
    thread = threading.Thread(target=lambda: out.append(fn()), daemon=True)
    thread.start()
    return thread, out


def test_the_stop_acts_while_a_tick_is_blocked_in_a_device_read(station) -> None:  # type: ignore[no-untyped-def]
    client, runtime = station
    assert client.post("/api/session/arm").status_code == 200
    assert client.post("/api/sim/scripted", json={"record": False}).status_code == 200
    leader = runtime._rig.station.leader
    entered, release = threading.Event(), threading.Event()
    leader.read_state = _blocking(leader.read_state, entered, release)  # type: ignore[method-assign]
    try:
        assert entered.wait(10.0), "the tick never read the leader"
        started = time.monotonic()
        thread, out = _in_thread(lambda: client.post("/api/session/estop"))
        thread.join(BLOCK_S / 2)
        assert not thread.is_alive(), "the stop waited for the blocked tick"
        elapsed_s = time.monotonic() - started
        assert out[0].status_code == 200, out[0].text
        assert not release.is_set()
        follower = runtime._rig.station.follower.read_state()
        assert follower.estopped and not follower.enabled
        assert elapsed_s < BLOCK_S / 2
    finally:
        release.set()
    # The scripted run, which the stop could not reach under the lock, ends at the next tick.
    deadline = time.monotonic() + 10.0
    while client.get("/api/status").json()["scripted"] is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    status = client.get("/api/status").json()
    assert status["scripted"] is None and status["estopped"] is True and status["armed"] is False


def test_a_stop_during_arming_wins(station) -> None:  # type: ignore[no-untyped-def]
    client, runtime = station
    follower = runtime._rig.station.follower
    entered, release = threading.Event(), threading.Event()
    follower.enable = _blocking(follower.enable, entered, release)  # type: ignore[method-assign]
    arm_thread, arm_out = _in_thread(lambda: client.post("/api/session/arm"))
    try:
        assert entered.wait(10.0), "arm never enabled the follower"
        stop_thread, stop_out = _in_thread(lambda: client.post("/api/session/estop"))
        stop_thread.join(BLOCK_S / 2)
        assert not stop_thread.is_alive(), "the stop waited for arming"
        assert stop_out[0].status_code == 200, stop_out[0].text
    finally:
        release.set()
    arm_thread.join(BLOCK_S)
    assert arm_out[0].status_code == 409, arm_out[0].text
    assert "emergency stop" in arm_out[0].json()["detail"]
    state = follower.read_state()
    assert state.estopped and not state.enabled  # the enable that finished after the stop is undone
    status = client.get("/api/status").json()
    assert status["estopped"] is True and status["armed"] is False
    assert client.post("/api/session/arm").status_code == 200  # an explicit re-arm still clears it
    assert client.get("/api/status").json()["estopped"] is False


def test_status_answers_at_once_while_a_state_change_holds_the_lock(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # No status was ever asked for and no telemetry has sampled: the snapshot cached at start answers.
    runtime = StationRuntime(RuntimeConfig(data_dir=tmp_path))
    runtime.start()
    try:
        held, release = threading.Event(), threading.Event()

        def hold() -> None:
            with runtime._lock:
                held.set()
                release.wait(BLOCK_S)

        holder = threading.Thread(target=hold, daemon=True)
        holder.start()
        assert held.wait(10.0)
        thread, out = _in_thread(runtime.session_state)
        thread.join(BLOCK_S / 2)
        assert not thread.is_alive(), "session_state waited for the lock"
        assert out[0]["busy"] is True and out[0]["running"] is True
        release.set()
        holder.join(BLOCK_S)
    finally:
        release.set()
        runtime.stop()
