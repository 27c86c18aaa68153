"""The Piper follower on the real piper_sdk against a fake firmware on python-can's virtual bus."""

from __future__ import annotations

import dataclasses
import itertools
import math
import threading
import time

import can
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
from controller.hardware.piper.follower import PORTS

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


# --- CAN errors, bus-off, send failures (python-can virtual bus with adapter faults) -----------------


@pytest.fixture()
def faulty_arm():
    """python-can's virtual bus whose sends fail and whose ``state`` changes when the fake firmware
    says so (fakes.can_bus); the SDK opens its buses exactly as on SocketCAN."""
    channel = f"piper-fault-{next(_channels)}-{time.monotonic_ns()}"
    firmware = FakePiperFirmware(channel, adapter_faults=True)
    follower = PiperFollower(
        # a generous feedback timeout: these tests are about CAN errors, not a loaded host's delays
        PiperFollowerConfig(can_name=channel, bustype="virtual", judge_flag=False, feedback_timeout_s=0.3),
        JointLimits(), GripperLimits(),
    )
    follower.connect()
    yield firmware, follower
    follower.close()
    firmware.close()


def _fault_latency_s(follower, timeout_s=2.0) -> float:
    """Seconds until ``read_state`` raises (the loop calls it every 40 ms tick)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        try:
            follower.read_state()
        except DeviceError:
            return time.monotonic() - t0
        time.sleep(0.002)
    return math.inf


def test_bus_off_error_frame_faults_at_once_and_blocks_commands_but_not_the_estop(faulty_arm):
    firmware, follower = faulty_arm
    follower.enable()
    follower.command_gripper(40.0, 0.5)
    assert follower.can_fault() is None
    firmware.bus_off()
    # well inside two 25 Hz ticks, long before the 100 ms feedback timeout could notice
    assert _fault_latency_s(follower) < 0.08
    with pytest.raises(DeviceError, match="bus-off"):
        follower.read_state()
    with pytest.raises(DeviceError, match="cannot command the gripper: CAN bus-off"):
        follower.command_gripper(10.0, 0.5)
    follower.emergency_stop()  # still tried: an e-stop is never refused by the driver
    firmware.recover()  # the kernel's restart-ms brought the controller back
    follower.reconnect()
    assert follower.can_fault() is None and follower.read_state().joints_rad[1] == pytest.approx(
        math.radians(90.0))


def test_error_passive_and_interface_bus_state_fault(faulty_arm):
    firmware, follower = faulty_arm
    firmware.error_passive()
    assert _fault_latency_s(follower) < 0.08
    assert "error-passive" in follower.can_fault()
    firmware.recover()
    follower.reconnect()
    assert follower.can_fault() is None
    # an interface that reports its state (PCAN, Kvaser) without any error frame
    firmware.adapter.state = can.BusState.ERROR
    with pytest.raises(DeviceError, match=r"bus state ERROR"):
        follower.read_state()
    # piper_sdk's reader loops without reading (and without sleeping) while the state is not ACTIVE:
    # the driver closes the port, so that thread leaves instead of spinning a core
    reader = follower._piper._C_PiperInterface_V2__can_deal_th
    assert _wait(lambda: not reader.is_alive(), 2.0)
    firmware.adapter.state = can.BusState.ACTIVE
    follower.reconnect()  # finds no reader on the parked port: opens a fresh one
    follower.read_state()


def test_failed_sends_fault_the_follower(faulty_arm):
    firmware, follower = faulty_arm
    follower.enable()
    firmware.refuse_sends()
    follower.command_gripper(30.0, 0.5)  # the SDK swallows the CanError; the health sees its status
    with pytest.raises(DeviceError, match=r"could not be sent \(SEND_MESSAGE_FAILED\)"):
        follower.read_state()
    firmware.refuse_sends(False)
    follower.reconnect()
    follower.enable()
    follower.command_gripper(30.0, 0.5)
    assert _wait(lambda: firmware.gripper_commands and firmware.gripper_commands[-1][0] == 30_000)


def test_a_burst_of_bus_errors_faults_a_few_do_not(faulty_arm):
    firmware, follower = faulty_arm
    firmware.error_frames(3)
    assert _wait(lambda: follower._health.error_frames == 3)  # seen, and tolerated
    assert follower.can_fault() is None
    firmware.error_frames(30)
    assert _wait(lambda: follower.can_fault() is not None, 0.5)
    assert "CAN error frames within 1 s (last: protocol violation, bus error)" in follower.can_fault()
    with pytest.raises(DeviceError, match="CAN error frames"):
        follower.read_state()


# --- one port per CAN name: reconnects and two stations in one process -------------------------------


def test_reopening_a_dead_port_leaks_no_threads_or_buses(arm):
    from can.interfaces import virtual

    firmware, follower = arm
    follower.config = dataclasses.replace(follower.config, connect_timeout_s=0.3)
    channel = firmware.channel
    buses_before = len(virtual.channels[channel])
    threads_before = threading.active_count()
    for _ in range(3):
        firmware.silent = True
        time.sleep(0.15)
        with pytest.raises(DeviceError):
            follower.read_state()
        firmware.silent = False
        follower.reconnect()  # feedback flows again: the port is kept
        follower.read_state()
        # the arm stays away past the reconnect's wait: the port is closed and reopened, then given up
        firmware.silent = True
        time.sleep(0.15)
        with pytest.raises(DeviceError, match=r"no feedback frames .* after reopening"):
            follower.reconnect()
        assert not follower.connected and PORTS.holder(channel) is None
        firmware.silent = False
        follower.connect()  # one click later: the fresh bus serves
        follower.read_state()
    assert len(virtual.channels[channel]) == buses_before  # the old SDK buses were shut down
    assert threading.active_count() <= threads_before + 1


def test_two_stations_share_no_port_state():
    from controller.hardware.piper.follower import PiperPorts

    ports = PiperPorts()
    names = [f"piper-two-{k}-{time.monotonic_ns()}" for k in range(2)]
    firmwares = [FakePiperFirmware(n) for n in names]
    try:
        def follower(name):
            return PiperFollower(PiperFollowerConfig(can_name=name, bustype="virtual", judge_flag=False),
                                 JointLimits(), GripperLimits(), ports=ports)

        a, b = follower(names[0]), follower(names[1])
        a.connect()
        b.connect()
        a.enable()
        a.command_gripper(20.0, 0.5)
        assert _wait(lambda: firmwares[0].gripper_commands and firmwares[0].gripper_commands[-1][0] == 20_000)
        assert not firmwares[1].gripper_commands  # b's arm heard nothing
        firmwares[1].silent = True
        time.sleep(0.15)
        with pytest.raises(DeviceError):
            b.read_state()
        a.read_state()  # a's port is untouched by b's fault
        # a second follower on the same arm is refused while the first holds it
        a2 = follower(names[0])
        with pytest.raises(DeviceError, match="already used by another follower"):
            a2.connect()
        a.close()
        a2.connect()  # released by close: the next station takes the same open port
        assert a2.read_state().joints_rad[1] == pytest.approx(math.radians(90.0))
        a2.close()
        b.close()
    finally:
        for fw in firmwares:
            fw.close()
