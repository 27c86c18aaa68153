"""The Piper follower on the real piper_sdk against a fake firmware on python-can's virtual bus."""

from __future__ import annotations

import itertools
import math
import time

import pytest

from controller.hardware.fakes.piper_firmware import FakePiperFirmware
from controller.hardware.interfaces import (
    CommandRangeError,
    DeviceError,
    DeviceStateError,
    FollowerArm,
    GripperLimits,
    JointLimits,
)
from controller.hardware.piper import PiperFollower, PiperFollowerConfig

_channels = itertools.count()


def _wait(predicate, timeout_s=2.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture()
def arm():
    # piper_sdk keeps one interface per CAN name: a fresh name per test.
    channel = f"piper-test-{next(_channels)}-{time.monotonic_ns()}"
    firmware = FakePiperFirmware(channel)
    follower = PiperFollower(
        PiperFollowerConfig(can_name=channel, bustype="virtual", judge_flag=False, speed_pct=50),
        JointLimits(), GripperLimits(),
    )
    follower.connect()
    yield firmware, follower
    follower.close()
    firmware.close()


def test_enable_joint_and_gripper_commands_in_sdk_units(arm):
    firmware, follower = arm
    assert isinstance(follower, FollowerArm)
    state = follower.read_state()
    assert not state.enabled and state.joints_rad[1] == pytest.approx(math.radians(90.0))
    with pytest.raises(DeviceStateError, match="disabled"):
        follower.command_joints((0.0, 1.5, -1.4, 0.0, 0.0, 0.0))
    follower.enable()
    assert _wait(lambda: firmware.enabled and firmware.speed_pct == 50)  # 0x471 and 0x151 decoded
    target = (0.2, 1.5, -1.4, 0.1, -0.3, 0.5)
    follower.command_joints(target)
    assert _wait(lambda: firmware.joint_targets[5] == round(0.5 * 180_000 / math.pi))
    follower.command_gripper(31.5, 0.8)
    assert _wait(lambda: firmware.gripper_commands and firmware.gripper_commands[-1] == (31_500, 800, 1))
    def reached() -> bool:
        joints = follower.read_state().joints_rad
        return max(abs(a - b) for a, b in zip(joints, target, strict=True)) < 1e-4

    assert _wait(reached)
    assert _wait(lambda: abs(follower.read_state().gripper_opening_mm - 31.5) < 1e-3)
    with pytest.raises(CommandRangeError, match="j3"):
        follower.command_joints((0.0, 1.5, 0.4, 0.0, 0.0, 0.0))
    with pytest.raises(CommandRangeError, match="effort"):
        follower.command_gripper(30.0, 3.0)


def test_speed_limit_bounds_joint_motion(arm):
    _, follower = arm
    follower.enable()
    start = follower.read_state().joints_rad[0]
    follower.command_joints((1.0, 1.5708, -1.4835, 0.0, 0.0, 0.0))
    time.sleep(0.2)
    moved = follower.read_state().joints_rad[0] - start
    # 50 % of 180°/s for ~0.2 s ≈ 0.31 rad: far from the 1 rad target, never beyond the speed limit
    assert 0.05 < moved < math.radians(90.0) * 0.45


def test_feedback_rate_and_emergency_stop(arm):
    firmware, follower = arm
    follower.enable()
    sent0, t0 = firmware.cycles_sent, time.monotonic()
    time.sleep(1.0)
    sent_hz = (firmware.cycles_sent - sent0) / (time.monotonic() - t0)
    joint_hz, gripper_hz = follower.feedback_hz()
    # The SDK measures what the firmware really sent (200 Hz on an idle host; a shared 2-core test
    # host may slow the fake firmware thread, never the measurement).
    assert joint_hz == pytest.approx(sent_hz, rel=0.35) and gripper_hz == pytest.approx(sent_hz, rel=0.35)
    assert sent_hz > 20.0
    follower.emergency_stop()
    assert _wait(lambda: follower.read_state().estopped)
    assert _wait(lambda: firmware.estop)
    with pytest.raises(DeviceStateError, match="emergency stop"):
        follower.command_gripper(10.0, 0.5)
    follower.enable()  # explicit re-arm resumes (0x150 resume)
    assert _wait(lambda: not firmware.estop and not follower.read_state().estopped)


def test_lost_feedback_is_a_device_fault_and_reconnect_recovers(arm):
    firmware, follower = arm
    firmware.silent = True  # unplugged cable / bus-off as the SDK sees it
    time.sleep(0.1)
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match="no feedback"):
        follower.read_state()
    assert time.monotonic() - t0 < 0.05  # read_state never waits on the bus
    firmware.silent = False
    follower.reconnect()
    assert follower.read_state().joints_rad[1] == pytest.approx(math.radians(90.0))


def test_no_arm_on_the_bus_fails_connect_with_the_reason():
    follower = PiperFollower(
        PiperFollowerConfig(can_name=f"empty-{time.monotonic_ns()}", bustype="virtual", judge_flag=False,
                            connect_timeout_s=0.2),
        JointLimits(), GripperLimits(),
    )
    with pytest.raises(DeviceError, match=r"no feedback frames .*is the arm powered"):
        follower.connect()
