"""The 3D view: a viser server on 127.0.0.1 whose scene follows the station's pose."""

from __future__ import annotations

import math
import socket
import time
import urllib.request
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("viser")
import viser.transforms as vtf

from controller.config_loader import ConfigError
from controller.sim.kinematics import tcp_pose
from server.app import ServerSettings, create_app
from server.runtime import RuntimeConfig
from server.testing import add_user, loopback_client
from server.viewer import (
    SceneState,
    Viewer3D,
    ViewerConfig,
    cup_mesh,
    frame_with_z,
    wxyz,
)

POSE = SceneState(
    joints_rad=(0.0, 1.2, -1.1, 0.0, 0.9, 0.0),
    opening_mm=70.0,
    cup_bottom_m=(0.30, -0.07, 0.0),
    cup_axis=(0.0, 0.0, 1.0),
    cup_mode="on_table",
    cup_height_m=0.08,
    cup_top_diameter_m=0.066,
    cup_bottom_diameter_m=0.046,
    place_target_m=(0.3, 0.1),
)


class FakeSource:
    def __init__(self, state: SceneState | None) -> None:
        self.state = state
        self.fail = False

    def __call__(self) -> SceneState | None:
        if self.fail:
            raise OSError("sensor gone")
        return self.state


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s: float = 30.0, interval_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError("condition not reached in time")


def listeners(port: int) -> list[tuple[str, str]]:
    """(file, local address hex) of every LISTEN socket on ``port`` (Linux /proc/net)."""
    found = []
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            addr, port_hex = fields[1].rsplit(":", 1)
            if int(port_hex, 16) == port and fields[3] == "0A":
                found.append((name, addr))
    return found


def can_listen(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT leftovers are not "in use"
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
        return True


@pytest.fixture
def viewer():
    source = FakeSource(POSE)
    v = Viewer3D(source, ViewerConfig(port=free_port()))
    v.source = source  # type: ignore[attr-defined]  # the test drives the fake through the viewer
    v.start()
    yield v
    v.stop()


def pos(v: Viewer3D, name: str) -> np.ndarray:
    return np.asarray(v.node(name).position, dtype=float)


def rot(v: Viewer3D, name: str) -> np.ndarray:
    return vtf.SO3(np.asarray(v.node(name).wxyz, dtype=float)).as_matrix()


def test_page_is_served_on_loopback_only(viewer: Viewer3D) -> None:
    assert viewer.url == f"http://127.0.0.1:{viewer.port}/"
    with urllib.request.urlopen(viewer.url, timeout=10) as res:
        body = res.read().decode("utf-8", "replace")
    assert res.status == 200 and "<title>Viser</title>" in body
    found = listeners(viewer.port)
    if Path("/proc/net/tcp").exists():
        assert found == [("tcp", "0100007F")], found  # 127.0.0.1, and nothing on IPv6 or 0.0.0.0


def test_websocket_client_receives_the_scene(viewer: Viewer3D) -> None:
    import asyncio

    import viser
    import websockets

    async def first_message() -> bytes:
        async with websockets.connect(
            f"ws://127.0.0.1:{viewer.port}", subprotocols=[f"viser-v{viser.__version__}"]
        ) as ws:
            return await asyncio.wait_for(ws.recv(), timeout=10)

    assert len(asyncio.run(first_message())) > 100  # the scene is pushed to a new client


def test_scene_nodes_follow_the_pose(viewer: Viewer3D) -> None:
    source: FakeSource = viewer.source  # type: ignore[attr-defined]
    assert viewer.update_once() or viewer.updates >= 1  # the thread may have applied it already
    for name in ("/table", "/arm/link0", "/arm/joint6", "/gripper/finger_left", "/cup/body", "/target"):
        viewer.node(name)
    assert not viewer.update_once()  # unchanged state: nothing sent

    tcp = tcp_pose(POSE.joints_rad)
    assert np.allclose(pos(viewer, "/gripper"), tcp.position_m, atol=1e-6)
    assert np.allclose(rot(viewer, "/gripper"), tcp.rotation, atol=1e-6)
    link2_before = pos(viewer, "/arm/link2").copy()
    assert not viewer.node("/arm/link1").visible  # o1 == o2 on the Piper: no zero-length box
    gap = pos(viewer, "/gripper/finger_left")[1] - pos(viewer, "/gripper/finger_right")[1]
    assert gap == pytest.approx(0.070 + 0.008)

    moved = replace(POSE, joints_rad=(0.5, 1.0, -0.9, 0.0, 0.9, 0.0), opening_mm=20.0)
    source.state = moved
    assert viewer.update_once()
    tcp2 = tcp_pose(moved.joints_rad)
    assert np.allclose(pos(viewer, "/gripper"), tcp2.position_m, atol=1e-6)
    assert np.linalg.norm(pos(viewer, "/arm/link2") - link2_before) > 0.01
    gap = pos(viewer, "/gripper/finger_left")[1] - pos(viewer, "/gripper/finger_right")[1]
    assert gap == pytest.approx(0.020 + 0.008)


def test_cup_tips_and_dents(viewer: Viewer3D) -> None:
    source: FakeSource = viewer.source  # type: ignore[attr-defined]
    viewer.update_once()
    assert np.allclose(rot(viewer, "/cup")[:, 2], (0, 0, 1), atol=1e-6)
    assert viewer.node("/cup/body").visible and not viewer.node("/cup/dented").visible

    axis = (math.cos(0.3), math.sin(0.3), 0.0)
    source.state = replace(POSE, cup_axis=axis, cup_mode="tipped", cup_bottom_m=(0.3, -0.07, 0.023))
    viewer.update_once()
    assert np.allclose(rot(viewer, "/cup")[:, 2], axis, atol=1e-6)
    assert np.allclose(pos(viewer, "/cup"), (0.3, -0.07, 0.023))
    assert viewer.node("/cup/label").text == "tipped"

    source.state = replace(POSE, cup_mode="grasped", dent_visible=True)
    viewer.update_once()
    assert viewer.node("/cup/dented").visible and not viewer.node("/cup/body").visible
    assert viewer.node("/cup/label").text == "grasped · dented"

    bigger = replace(POSE, cup_height_m=0.12)
    source.state = bigger
    viewer.update_once()
    verts = np.asarray(viewer.node("/cup/body").vertices)
    assert verts[:, 2].max() == pytest.approx(0.12, abs=1e-6)  # a new object rebuilds the mesh


def test_read_errors_are_counted_and_survived(viewer: Viewer3D) -> None:
    source: FakeSource = viewer.source  # type: ignore[attr-defined]
    source.fail = True
    assert not viewer.update_once()
    assert viewer.read_errors >= 1 and "sensor gone" in (viewer.last_error or "")
    source.fail = False
    source.state = replace(POSE, opening_mm=33.0)
    # The background thread keeps polling after the failure and applies the new state by itself.
    wait_for(lambda: viewer.info()["updates"] >= 1 and viewer._last == source.state)
    source.state = None  # station not running: nothing to draw, nothing breaks
    assert not viewer.update_once()


def test_stop_frees_the_port_and_a_new_viewer_gets_it() -> None:
    port = free_port()
    v = Viewer3D(FakeSource(POSE), ViewerConfig(port=port))
    assert v.start() == port
    assert not can_listen(port)
    v.stop()
    assert not v.running and v.port is None
    wait_for(lambda: can_listen(port), timeout_s=10)
    again = Viewer3D(FakeSource(POSE), ViewerConfig(port=port))
    try:
        assert again.start() == port
    finally:
        again.stop()


def test_disabled_and_invalid_configs() -> None:
    off = Viewer3D(FakeSource(POSE), ViewerConfig(port=0))
    with pytest.raises(RuntimeError, match="disabled"):
        off.start()
    assert off.info()["enabled"] is False and off.info()["url"] is None
    for bad in (ViewerConfig(port=70000), ViewerConfig(port=-1), ViewerConfig(port=8001, rate_hz=0.0)):
        with pytest.raises(ConfigError):
            bad.validate()


def test_geometry_helpers() -> None:
    for z in ((0, 0, 1), (0, 1, 0), (0.3, -0.2, 0.9), (0, 0, -1)):
        r = frame_with_z(np.asarray(z, dtype=float), np.array([0.0, 1.0, 0.0]))
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-9) and np.linalg.det(r) > 0
        assert np.allclose(r[:, 2], np.asarray(z) / np.linalg.norm(z))
        assert np.allclose(vtf.SO3(np.asarray(wxyz(r))).as_matrix(), r, atol=1e-9)
    plain, faces = cup_mesh(0.08, 0.066, 0.046)
    dented, _ = cup_mesh(0.08, 0.066, 0.046, dent=0.3)
    assert faces.max() < len(plain) and plain[:, 2].max() == pytest.approx(0.08)
    mid = np.abs(plain[:, 2] - 0.04) < 1e-6
    assert np.abs(dented[mid, 1]).max() < 0.8 * np.abs(plain[mid, 1]).max()  # pinched along y
    assert np.abs(dented[mid, 0]).max() == pytest.approx(np.abs(plain[mid, 0]).max())  # not along x


def test_app_serves_the_view_of_the_running_station(tmp_path: Path) -> None:
    port = free_port()
    settings = ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path), viewer=ViewerConfig(port=port))
    with loopback_client(create_app(settings), add_user(tmp_path, "op", "operator")) as client:
        info = client.get("/api/viewer").json()
        assert info["running"] and info["port"] == port and info["host"] == "127.0.0.1"
        viewer = client.app.state.viewer  # type: ignore[attr-defined]
        pose = client.get("/api/sim/pose").json()
        expected = tcp_pose(pose["joints_rad"]).position_m
        wait_for(lambda: viewer.updates >= 1)
        assert np.allclose(pos(viewer, "/gripper"), expected, atol=0.01)
        assert np.allclose(pos(viewer, "/cup"), pose["cup_bottom_m"], atol=0.01)
    wait_for(lambda: can_listen(port), timeout_s=10)  # lifespan end stopped it


def test_app_without_viewer_says_so(tmp_path: Path) -> None:
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path)))
    with loopback_client(app, add_user(tmp_path, "op", "operator")) as client:
        info = client.get("/api/viewer").json()
        assert info["enabled"] is False and info["running"] is False and info["port"] is None
