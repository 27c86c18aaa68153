"""Feetech STS3215 bus and SO101 leader against a pty servo emulator speaking the real packets."""

from __future__ import annotations

import math
import time

import pytest

from controller.hardware.fakes.servo_bus import FakeServoBus
from controller.hardware.feetech import FeetechBus, FeetechBusConfig, ServoBusError
from controller.hardware.feetech.protocol import (
    PacketError,
    checksum,
    decode_sign_magnitude,
    encode_sign_magnitude,
    instruction_packet,
    parse_packet,
    status_packet,
)
from controller.hardware.interfaces import DeviceError
from controller.hardware.so101_leader import (
    LeaderCalibration,
    MotorCalibration,
    SO101Leader,
    SO101LeaderConfig,
    calibrate_leader,
)
from controller.hardware.so101_leader.leader import JOINTS


def test_packet_layout_matches_the_sdk():
    # PING id 1: FF FF 01 02 01 FB (~(1+2+1) & 0xFF = 0xFB)
    assert instruction_packet(1, 0x01) == bytes.fromhex("ffff010201fb")
    # READ id 1, Present_Position (56, 2 bytes)
    pkt = instruction_packet(1, 0x02, bytes((56, 2)))
    assert pkt[:5] == bytes.fromhex("ffff010402") and pkt[-1] == checksum(pkt[2:-1])
    assert encode_sign_magnitude(-5, 15) == 0x8005 and decode_sign_magnitude(0x8005, 15) == -5
    assert encode_sign_magnitude(-100, 11) == 0x0864
    with pytest.raises(ValueError):
        encode_sign_magnitude(4096, 11)


def test_parser_resynchronizes_on_junk_and_rejects_bad_checksums():
    good = status_packet(3, 0, b"\x10\x20")
    bad = bytearray(good)
    bad[-1] ^= 1
    buf = bytearray(b"\x00\x13" + bytes(bad) + good)
    with pytest.raises(PacketError, match="checksum"):
        parse_packet(buf)
    parsed = parse_packet(buf)
    assert parsed is not None and parsed.servo_id == 3 and parsed.params == b"\x10\x20"
    assert parse_packet(bytearray(good[:5])) is None  # incomplete: wait for more


@pytest.fixture()
def servos():
    with FakeServoBus() as fake:
        yield fake


def _bus(fake: FakeServoBus, **kw) -> FeetechBus:
    kw.setdefault("timeout_s", 0.1)  # generous on the shared test host; the timeout test sets its own
    bus = FeetechBus(FeetechBusConfig(port=fake.port, **kw))
    bus.connect()
    return bus


def test_ping_read_write_and_sync_read(servos):
    bus = _bus(servos)
    try:
        assert bus.ping(4) == 777
        servos.set_actual({1: 1000, 2: 3000, 6: 2500})
        bus.write(1, "Homing_Offset", -47)  # sign-magnitude on the wire, bit 11
        assert servos.servos[1].registers["Homing_Offset"] == -47
        assert bus.read(1, "Present_Position") == 1047  # Present = Actual − Homing_Offset
        values = bus.sync_read("Present_Position", (1, 2, 3, 4, 5, 6))
        assert values == {1: 1047, 2: 3000, 3: 2047, 4: 2047, 5: 2047, 6: 2500}
        bus.write(2, "Torque_Enable", 0)
        assert servos.servos[2].registers["Torque_Enable"] == 0
    finally:
        bus.close()


def test_corrupt_replies_are_retried_and_timeouts_raise_fast(servos):
    bus = _bus(servos, retries=2, timeout_s=0.05)
    try:
        servos.corrupt = 2  # two corrupt status packets: the sync-read is retried
        assert len(bus.sync_read("Present_Position", (1, 2, 3, 4, 5, 6))) == 6
        assert bus.corrupt_replies >= 1
        servos.corrupt = 100
        with pytest.raises(ServoBusError, match="checksum"):
            bus.sync_read("Present_Position", (1, 2))
        servos.corrupt = 0
        servos.silent_ids = {5}
        t0 = time.monotonic()
        with pytest.raises(ServoBusError, match="no reply from id 5"):
            bus.sync_read("Present_Position", (1, 2, 3, 4, 5, 6))
        assert time.monotonic() - t0 < 1.5  # 3 attempts × (50 ms + drain) plus scheduling; never hangs
        with pytest.raises(ServoBusError, match="servo 5"):
            bus.ping(5)
    finally:
        bus.close()


def test_missing_port_is_a_clear_error():
    bus = FeetechBus(FeetechBusConfig(port="/dev/does-not-exist-ttyACM9"))
    with pytest.raises(ServoBusError, match="cannot open /dev/does-not-exist-ttyACM9"):
        bus.connect()


def test_calibration_saved_per_device_and_leader_reads_radians(servos, tmp_path):
    cfg = SO101LeaderConfig(bus=FeetechBusConfig(port=servos.port, timeout_s=0.1),
                            calibration_dir=str(tmp_path), device_id="lab-leader-1")
    bus = FeetechBus(cfg.bus)
    bus.connect()
    middle = {1: 1900, 2: 2100, 3: 2000, 4: 2200, 5: 1000, 6: 2300}
    servos.set_actual(middle)
    sweep = iter(range(10_000))

    def on_sample(_):  # the operator sweeps every joint ±300 ticks around the middle
        k = next(sweep)
        servos.set_actual({sid: v + (300 if k % 2 else -300) for sid, v in middle.items()})

    cal = calibrate_leader(bus, JOINTS, cfg.motor_ids, wait_middle=lambda: None, sweep_s=0.15,
                           on_sample=on_sample, sleep=lambda _s: None)
    bus.close()
    assert cal.motors["shoulder_pan"].homing_offset == 1900 - 2047
    assert (cal.motors["elbow_flex"].range_min, cal.motors["elbow_flex"].range_max) == (1747, 2347)
    assert (cal.motors["wrist_roll"].range_min, cal.motors["wrist_roll"].range_max) == (0, 4095)
    assert servos.servos[3].registers["Min_Position_Limit"] == 1747
    cal.save(cfg.calibration_path)
    assert cfg.calibration_path == tmp_path / "so101_leader" / "lab-leader-1.json"
    loaded = LeaderCalibration.load(cfg.calibration_path, JOINTS, cfg.motor_ids)
    assert loaded == cal

    servos.set_actual({**middle, 1: 1900 + 512, 6: 2300 + 300})  # pan +45°, gripper fully open
    leader = SO101Leader(cfg)
    leader.connect()
    try:
        assert all(s.registers["Torque_Enable"] == 0 for s in servos.servos.values())
        state = leader.read_state()
        assert state.joints_rad[0] == pytest.approx(512 * 2 * math.pi / 4095, abs=1e-9)
        assert state.joints_rad[2] == pytest.approx(0.0)
        assert state.gripper_pct == pytest.approx(100.0)
        servos.unplugged = True
        with pytest.raises(DeviceError, match="no reply"):
            leader.read_state()
    finally:
        leader.close()


def test_leader_refuses_a_calibration_that_does_not_match_the_servos(servos, tmp_path):
    cfg = SO101LeaderConfig(bus=FeetechBusConfig(port=servos.port, timeout_s=0.1),
                            calibration_dir=str(tmp_path))
    motors = {name: MotorCalibration(sid, 0, 0, 1500, 2500) for sid, name in enumerate(JOINTS, start=1)}
    LeaderCalibration(motors).save(cfg.calibration_path)
    servos.servos[3].registers["Homing_Offset"] = 120  # a re-flashed elbow servo
    with pytest.raises(DeviceError, match=r"servo 3 \(elbow_flex\) has homing offset 120"):
        SO101Leader(cfg).connect()


def test_leader_without_calibration_says_how_to_make_one(servos, tmp_path):
    leader = SO101Leader(SO101LeaderConfig(bus=FeetechBusConfig(port=servos.port),
                                           calibration_dir=str(tmp_path)))
    with pytest.raises(DeviceError, match="reflex-station calibrate leader"):
        leader.connect()
