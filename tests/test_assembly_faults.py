"""The assembly path: sim/real chosen per device, fault latching, the reflex's fault guards."""

from __future__ import annotations

import math
import time

import pytest

from controller.assembly import GripperGuard, build_devices, guarded_tactile
from controller.config_loader import from_mapping
from controller.hardware.fakes.video import StallingCapture
from controller.hardware.opencv_camera import OpenCVCamera
from controller.sim.episode import EpisodeConfig, EpisodeError, EpisodeRunner
from controller.sim.station import RealtimeDriver
from controller.station_config import StationConfig
from controller.types import GripperCommand, SideMetrics, TactileMetrics
from server.app import ServerSettings, create_app
from server.runtime import RuntimeConfig
from server.testing import add_user, loopback_client


def _good_metrics(t_s: float) -> TactileMetrics:
    side = SideMetrics(0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False, 1, t_s, None)
    return TactileMetrics(side, side)


def test_mixed_station_a_stalled_real_camera_faults_the_tactile_reading_and_holds_the_gripper():
    config = from_mapping(StationConfig, {
        "devices": {"front_camera": "uvc"},
        "hardware": {"front_camera": {"path": "stall", "stale_after_s": 0.2}},
    })
    captures = [StallingCapture(frames_before_stall=3), StallingCapture(frames_before_stall=10_000)]
    devices = build_devices(config, capture_factories={"front_camera": lambda cfg: captures.pop(0)})
    assert isinstance(devices.front_camera, OpenCVCamera) and devices.sim is not None
    assert devices.simulated("follower") and not devices.simulated("front_camera") and devices.realtime
    assert devices.clock == devices.sim.clock  # real drivers share the (wall-paced) station clock
    driver = RealtimeDriver(devices.sim)
    devices.connect_all()
    driver.start()
    try:
        devices.follower.enable()
        initial = devices.follower.read_state()
        guard = GripperGuard(devices, initial)
        guard.send(GripperCommand(60.0, 0.5))
        provide = guarded_tactile(lambda: _good_metrics(devices.clock()), devices)
        assert provide().error is None
        deadline = time.monotonic() + 5.0
        while provide().error is None:
            assert time.monotonic() < deadline, "the stalled camera was never reported"
            time.sleep(0.02)
        metrics = provide()
        assert "device fault: front_camera" in metrics.error and not metrics.valid
        assert devices.status()["front_camera"]["fault"] is not None
        guard.send(GripperCommand(20.0, 0.5))  # a tighter command while faulted is held
        assert guard.last_sent_mm == 60.0 and guard.held == 1
        guard.send(GripperCommand(65.0, 0.5))  # opening is always allowed
        assert guard.last_sent_mm == 65.0
        devices.reconnect("front_camera")  # "replugged": a camera that streams again
        assert devices.faults.active() == {} and provide().error is None
    finally:
        driver.stop()
        devices.close_all()


def test_gripper_guard_keeps_the_last_reading_when_the_follower_fails():
    devices = build_devices(StationConfig())
    devices.connect_all()
    initial = devices.follower.read_state()
    guard = GripperGuard(devices, initial)
    devices.follower.close()  # reading now raises NotConnectedError
    state = guard.read()
    assert state.opening_mm == initial.gripper_opening_mm
    assert "follower" in devices.faults.active()
    guard.send(GripperCommand(10.0, 0.5))  # not sent to a faulted follower
    assert guard.last_sent_mm is None and guard.held == 1
    devices.close_all()


def test_headless_runner_refuses_real_devices():
    station = from_mapping(StationConfig, {"devices": {"follower": "piper"}})
    with pytest.raises(EpisodeError, match="simulated station only"):
        EpisodeRunner(EpisodeConfig(station=station))


def test_config_refuses_mixed_tactile_backends_and_missing_paths():
    with pytest.raises(ValueError, match="same backend"):
        from_mapping(StationConfig, {"devices": {"tactile_left": "uvc"},
                                     "hardware": {"tactile_left": {"path": "/x"}}})
    with pytest.raises(ValueError, match=r"hardware\.wrist_camera\.path"):
        from_mapping(StationConfig, {"devices": {"wrist_camera": "uvc"}})
    with pytest.raises(ValueError, match=r"hardware\.wrist_realsense\.serial"):
        from_mapping(StationConfig, {"devices": {"wrist_camera": "realsense"}})


def test_reconnect_endpoint_and_device_status(tmp_path):
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path)))
    with loopback_client(app, headers=add_user(tmp_path, "op", "operator", "admin")) as client:
        status = client.get("/api/status").json()
        follower = status["devices"]["follower"]
        assert follower["backend"] == "sim" and follower["fault"] is None and follower["connected"]
        res = client.post("/api/session/reconnect")
        assert res.status_code == 200 and res.json()["faults"] == {}
        res = client.post("/api/session/reconnect", json={"device": "toaster"})
        assert res.status_code == 400 and "unknown device" in res.json()["detail"]
        res = client.post("/api/session/reconnect", json={"device": "front_camera"})
        assert res.status_code == 200
        assert math.isfinite(client.get("/api/sim/pose").json()["opening_mm"])
