"""Feetech STS/SMS protocol 0 packets (hardware.md §1.1, from ``scservo_sdk``).

Instruction ``FF FF ID LEN INSTR PARAMS… CHK`` and status ``FF FF ID LEN ERR DATA… CHK`` with
``LEN = len(params) + 2`` and ``CHK = ~(ID + LEN + INSTR/ERR + Σparams) & 0xFF``. Multi-byte values
are little-endian; signed registers use sign-magnitude (the sign bit depends on the register).
Pure functions only: the bus (``bus.py``) and the test double (``controller.hardware.fakes``) share
them, so a codec bug cannot hide behind a matching bug in the fake.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

HEADER = b"\xff\xff"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
MAX_LEN = 250
STS3215_MODEL = 777
TICKS_PER_REV = 4096


class Instruction(IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83


# Register name → (address, size in bytes), STS/SMS control table (hardware.md §1.2).
ADDR: dict[str, tuple[int, int]] = {
    "Model_Number": (3, 2),
    "ID": (5, 1),
    "Baud_Rate": (6, 1),
    "Return_Delay_Time": (7, 1),
    "Min_Position_Limit": (9, 2),
    "Max_Position_Limit": (11, 2),
    "Homing_Offset": (31, 2),
    "Operating_Mode": (33, 1),
    "Torque_Enable": (40, 1),
    "Goal_Position": (42, 2),
    "Lock": (55, 1),
    "Present_Position": (56, 2),
    "Present_Velocity": (58, 2),
    "Present_Load": (60, 2),
}

SIGN_BIT: dict[str, int] = {
    "Homing_Offset": 11,
    "Goal_Position": 15,
    "Present_Position": 15,
    "Present_Velocity": 15,
    "Present_Load": 10,
}

ERROR_BITS: dict[int, str] = {1: "voltage", 2: "angle", 4: "overheat", 8: "over-current", 32: "overload"}

BAUD_CODES: dict[int, int] = {
    0: 1_000_000, 1: 500_000, 2: 250_000, 3: 128_000, 4: 115_200, 5: 57_600, 6: 38_400, 7: 19_200
}


class PacketError(ValueError):
    """A malformed or corrupt packet (bad header, length, checksum)."""


def checksum(body: bytes) -> int:
    """``~(ID + LEN + INSTR + Σparams) & 0xFF`` over ``body`` = ID..last param (no header)."""
    return (~sum(body)) & 0xFF


def instruction_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    if not 0 <= servo_id <= BROADCAST_ID:
        raise ValueError(f"servo id {servo_id} out of range 0..{BROADCAST_ID}")
    if len(params) + 2 > MAX_LEN:
        raise ValueError("too many parameters for one packet")
    body = bytes((servo_id, len(params) + 2, instruction)) + params
    return HEADER + body + bytes((checksum(body),))


def status_packet(servo_id: int, error: int, data: bytes = b"") -> bytes:
    body = bytes((servo_id, len(data) + 2, error)) + data
    return HEADER + body + bytes((checksum(body),))


@dataclass(frozen=True, slots=True)
class StatusPacket:
    servo_id: int
    error: int
    data: bytes

    def error_names(self) -> tuple[str, ...]:
        return tuple(name for bit, name in ERROR_BITS.items() if self.error & bit)


@dataclass(frozen=True, slots=True)
class ParsedPacket:
    """One packet found in a byte stream: ``servo_id``, ``code`` (instruction or error), params."""

    servo_id: int
    code: int
    params: bytes


def parse_packet(buffer: bytearray) -> ParsedPacket | None:
    """Take one complete packet from the front of ``buffer`` (consumed), or None if incomplete.

    Junk before the next ``FF FF`` is dropped (as ``rxPacket``); a complete packet with a bad
    checksum or an impossible header raises ``PacketError`` after consuming it, so a caller can
    resynchronize on the next packet.
    """
    while True:
        start = buffer.find(HEADER)
        if start < 0:
            # keep a trailing 0xFF: it may be the first header byte of the next packet
            del buffer[: max(0, len(buffer) - 1) if buffer.endswith(b"\xff") else len(buffer)]
            return None
        if start:
            del buffer[:start]
        if len(buffer) < 4:
            return None
        servo_id, length = buffer[2], buffer[3]
        if servo_id == 0xFF:  # FF FF FF: skip one byte and look again
            del buffer[:1]
            continue
        if servo_id > BROADCAST_ID or length < 2 or length > MAX_LEN:
            del buffer[:2]
            raise PacketError(f"impossible packet header (id {servo_id}, length {length})")
        total = length + 4
        if len(buffer) < total:
            return None
        packet = bytes(buffer[:total])
        del buffer[:total]
        body = packet[2:-1]
        if checksum(body) != packet[-1]:
            raise PacketError(f"checksum mismatch from id {servo_id}")
        return ParsedPacket(servo_id, packet[4], packet[5:-1])


def encode_sign_magnitude(value: int, sign_bit: int) -> int:
    magnitude = abs(int(value))
    if magnitude >= 1 << sign_bit:
        raise ValueError(f"{value} does not fit sign-magnitude with sign bit {sign_bit}")
    return magnitude | ((1 << sign_bit) if value < 0 else 0)


def decode_sign_magnitude(raw: int, sign_bit: int) -> int:
    magnitude = raw & ((1 << sign_bit) - 1)
    return -magnitude if raw & (1 << sign_bit) else magnitude


def encode_register(name: str, value: int) -> bytes:
    _, size = ADDR[name]
    raw = encode_sign_magnitude(value, SIGN_BIT[name]) if name in SIGN_BIT else int(value)
    if not 0 <= raw < 1 << (8 * size):
        raise ValueError(f"{name}: {value} does not fit {size} byte(s)")
    return raw.to_bytes(size, "little")


def decode_register(name: str, data: bytes) -> int:
    raw = int.from_bytes(data, "little")
    return decode_sign_magnitude(raw, SIGN_BIT[name]) if name in SIGN_BIT else raw
