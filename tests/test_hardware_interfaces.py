"""Device interfaces: limits refuse (never clamp), error paths, sim devices conform to the protocols."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import pytest

from controller.config_loader import ConfigError, from_mapping, load_toml
from controller.hardware import (
    Camera,
    CommandRangeError,
    DeviceError,
    DeviceStateError,
    FollowerArm,
    GripperLimits,
    JointLimits,
    LeaderArm,
    NotConnectedError,
    TactileSensor,
)
from controller.sim.station import SimStation
from controller.sim.timing import IDEAL_TIMING
from controller.station_config import Backend, StationConfig, load_station_config

SAFE = (0.0, 1.2, -1.1, 0.0, 0.9, 0.0)


def test_joint_limits_refuse_with_reason_naming_joint_and_limit():
    limits = JointLimits()
    assert limits.check(SAFE) == SAFE
    with pytest.raises(CommandRangeError) as info:
        limits.check((0.0, 1.2, 0.5, 0.0, 0.9, 0.0))  # j3 must be <= 0
    err = info.value
    assert err.target == "j3" and err.value == 0.5 and err.upper == 0.0
    assert "j3" in str(err) and "[-2.967, 0]" in str(err) and "never clamped" in str(err)
    with pytest.raises(CommandRangeError, match="j5"):
        limits.check((0.0, 1.2, -1.1, 0.0, 1.3, 0.0))  # ±1.22 rad
    with pytest.raises(CommandRangeError, match="j1"):
        limits.check((math.nan, 1.2, -1.1, 0.0, 0.9, 0.0))
    with pytest.raises(DeviceError, match="expected 6 joint targets, got 5"):
        limits.check((0.0, 1.2, -1.1, 0.0, 0.9))


def test_joint_limits_are_configurable_and_validated():
    wide = from_mapping(
        JointLimits,
        {
            "lower_rad": [-2.687, 0, -3.054, -1.745, -1.309, -1.745],
            "upper_rad": [2.687, 3.403, 0, 1.954, 1.309, 1.745],
        },
    )
    assert wide.check((0.0, 3.3, -3.0, 0.0, 1.3, 0.0))
    with pytest.raises(ConfigError, match="upper_rad"):
        from_mapping(JointLimits, {"lower_rad": [0, 0, 0, 0, 0, 0], "upper_rad": [0, 1, 1, 1, 1, 1]})


def test_gripper_limits_stroke_and_effort():
    limits = GripperLimits()
    assert limits.check(70.0, 2.0) == (70.0, 2.0)
    with pytest.raises(CommandRangeError, match="gripper opening target 71 mm"):
        limits.check(71.0, 1.0)
    with pytest.raises(CommandRangeError, match="gripper opening"):
        limits.check(-0.5, 1.0)
    with pytest.raises(CommandRangeError, match=r"gripper effort target 2\.5 N·m"):
        limits.check(30.0, 2.5)


@pytest.fixture()
def station() -> SimStation:
    return SimStation(seed=3)


def test_sim_devices_implement_the_protocols(station):
    assert isinstance(station.follower, FollowerArm)
    assert isinstance(station.leader, LeaderArm)
    for camera in (station.front_camera, station.wrist_camera):
        assert isinstance(camera, Camera)
    for sensor in (station.tactile_left, station.tactile_right):
        assert isinstance(sensor, TactileSensor)


def test_commands_and_reads_before_connect_are_refused(station):
    follower = station.follower
    with pytest.raises(NotConnectedError, match="follower: cannot command joints: not connected"):
        follower.command_joints(SAFE)
    with pytest.raises(NotConnectedError):
        follower.command_gripper(30.0, 1.0)
    with pytest.raises(NotConnectedError):
        follower.read_state()
    with pytest.raises(NotConnectedError):
        follower.enable()
    with pytest.raises(NotConnectedError):
        station.leader.read_state()
    with pytest.raises(NotConnectedError, match="front_camera"):
        station.front_camera.latest_frame()
    station.connect_all()
    station.close_all()
    with pytest.raises(NotConnectedError):
        follower.read_state()


def test_follower_needs_enable_and_estop_latches(station):
    follower = station.follower
    follower.connect()
    with pytest.raises(DeviceStateError, match="disabled"):
        follower.command_joints(SAFE)
    follower.enable()
    follower.command_joints(SAFE)
    follower.command_gripper(40.0, 1.0)
    follower.emergency_stop()
    state = follower.read_state()
    assert state.estopped and not state.enabled
    with pytest.raises(DeviceStateError, match="emergency stop"):
        follower.command_gripper(30.0, 1.0)
    follower.enable()
    follower.command_gripper(30.0, 1.0)
    assert not follower.read_state().estopped


def test_out_of_range_targets_are_refused_not_clamped(station):
    station.connect_all()
    station.follower.enable()
    world = station.world
    station.follower.command_joints(SAFE)
    station.follower.command_gripper(50.0, 1.0)
    with pytest.raises(CommandRangeError):
        station.follower.command_joints((0.0, 1.2, -1.1, 0.0, 1.5, 0.0))
    with pytest.raises(CommandRangeError):
        station.follower.command_gripper(80.0, 1.0)
    # The refused commands left the previous targets in place.
    assert tuple(world.arm.target) == SAFE
    assert world.gripper.target_mm == 50.0
    station.advance_to(1.0)
    state = station.follower.read_state()
    assert max(abs(a - b) for a, b in zip(state.joints_rad, SAFE, strict=True)) < 1e-3
    assert abs(state.gripper_opening_mm - 50.0) < 0.2


def test_frames_arrive_at_rate_with_latency_and_sequence():
    # Ideal delivery here (fixed latency, no drops); jitter and drops: tests/test_sim_fidelity.py.
    sim = StationConfig().sim
    sim = replace(sim, front_camera=replace(sim.front_camera, timing=IDEAL_TIMING))
    station = SimStation(replace(StationConfig(), sim=sim), seed=3)
    station.connect_all()
    cam = station.front_camera
    assert cam.latest_frame() is None  # nothing has arrived yet
    seqs, stamps = [], []
    t = 0.0
    while t < 1.0:
        t += 0.005
        station.advance_to(t)
        frame = cam.latest_frame()
        if frame is not None and (not seqs or frame.seq != seqs[-1]):
            seqs.append(frame.seq)
            stamps.append(frame.t_host_s)
            assert frame.t_host_s <= station.now_s + 1e-9
    assert seqs == list(range(len(seqs)))
    assert 28 <= len(seqs) <= 31  # 30 fps
    cfg = station.config.sim.front_camera
    assert stamps[0] == pytest.approx(cfg.phase_s + cfg.latency_s)
    assert all(b - a == pytest.approx(1.0 / cfg.fps) for a, b in itertools.pairwise(stamps))
    image = cam.latest_frame().image
    assert image.shape == (480, 640, 3) and image.dtype.name == "uint8"
    assert not image.flags.writeable
    tactile = station.tactile_left.latest_frame()
    assert tactile.image.shape == (240, 320, 3)


def test_station_config_backends_and_toml(tmp_path):
    config = StationConfig()
    assert config.devices.all_sim
    path = tmp_path / "station.toml"
    path.write_text(
        '[devices]\nfollower = "piper"\n\n[sim]\nseed = 5\nobject = "paper_cup"\n'
        "[sim.front_camera]\nwidth = 320\nheight = 240\n"
    )
    loaded = load_station_config(path)
    assert loaded.devices.follower is Backend.PIPER and loaded.sim.seed == 5
    assert loaded.sim.front_camera.width == 320
    with pytest.raises(DeviceError, match=r"follower: backend 'piper' is a real device"):
        SimStation(loaded)
    with pytest.raises(ConfigError, match=r"devices\.leader: backend 'uvc' cannot drive the leader"):
        from_mapping(StationConfig, {"devices": {"leader": "uvc"}})
    with pytest.raises(ConfigError, match=r"devices\.follower"):
        from_mapping(StationConfig, {"devices": {"follower": "ethercat"}})
    with pytest.raises(ConfigError, match=r"sim\.object"):
        from_mapping(StationConfig, {"sim": {"object": "mug"}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim]\nseed = -1\n")
    with pytest.raises(ConfigError, match=r"sim\.seed"):
        load_toml(StationConfig, bad)
