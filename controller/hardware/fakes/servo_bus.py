"""Feetech STS3215 servos emulated behind a pseudo-terminal (hardware.md §1.5).

A thread reads instruction packets from the pty master with the same codec rules as the servos
(checksum checked, wrong checksums ignored like a real servo does), keeps a register file per servo
(``Present = Actual − Homing_Offset``) and answers PING, READ, WRITE, SYNC_READ (one status packet
per servo, in order) and SYNC_WRITE (no reply). Fault switches: ``unplugged`` (silence), ``corrupt``
(the next N replies carry a wrong checksum), ``silent_ids`` (servos that never answer).

Baud rate: a Linux pty carries the line speed the client sets (pyserial's ``TCSETS2``) to the master
side, where ``TCGETS2`` reads it back. With ``baudrate`` set, the servos answer only when the port
is opened at that rate, like servos that see garbage at any other rate; ``None`` answers at any.
"""

from __future__ import annotations

import array
import contextlib
import fcntl
import os
import select
import termios
import threading
import tty
from dataclasses import dataclass, field

from controller.hardware.feetech.protocol import (
    ADDR,
    BROADCAST_ID,
    STS3215_MODEL,
    Instruction,
    PacketError,
    decode_sign_magnitude,
    encode_sign_magnitude,
    parse_packet,
    status_packet,
)


@dataclass
class FakeServo:
    servo_id: int
    actual_ticks: int = 2047
    """Where the horn really is (0..4095); the operator's hand moves it."""
    registers: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        defaults = {"Model_Number": STS3215_MODEL, "ID": self.servo_id, "Baud_Rate": 0,
                    "Return_Delay_Time": 0, "Min_Position_Limit": 0, "Max_Position_Limit": 4095,
                    "Homing_Offset": 0, "Operating_Mode": 0, "Torque_Enable": 1, "Goal_Position": 0,
                    "Lock": 1, "Present_Velocity": 0, "Present_Load": 0}
        for key, value in defaults.items():
            self.registers.setdefault(key, value)

    def register_bytes(self) -> bytearray:
        """The control table 0..69 as the servo would return it."""
        table = bytearray(70)
        values = dict(self.registers)
        values["Present_Position"] = self.actual_ticks - values["Homing_Offset"]
        for name, (addr, size) in ADDR.items():
            value = values.get(name, 0)
            sign_bits = {"Homing_Offset": 11, "Goal_Position": 15, "Present_Position": 15,
                         "Present_Velocity": 15, "Present_Load": 10}
            raw = encode_sign_magnitude(value, sign_bits[name]) if name in sign_bits else value
            table[addr : addr + size] = int(raw).to_bytes(size, "little")
        return table

    def write_bytes(self, addr: int, data: bytes) -> None:
        for name, (a, size) in ADDR.items():
            if addr <= a and a + size <= addr + len(data) and name != "Present_Position":
                raw = int.from_bytes(data[a - addr : a - addr + size], "little")
                sign_bits = {"Homing_Offset": 11, "Goal_Position": 15}
                if name in sign_bits:
                    raw = decode_sign_magnitude(raw, sign_bits[name])
                self.registers[name] = raw


_TCGETS2 = 0x802C542A
"""Linux ``_IOR('T', 0x2A, struct termios2)``, the ioctl pyserial's custom-baud path pairs with."""
_TERMIOS_SPEEDS = {getattr(termios, name): int(name[1:]) for name in dir(termios)
                   if name.startswith("B") and name[1:].isdigit()}


def pty_line_baud(fd: int) -> int | None:
    """The baud rate set on a pty (either side), or None when it cannot be read."""
    buf = array.array("i", [0] * 64)
    try:
        fcntl.ioctl(fd, _TCGETS2, buf)
        return int(buf[10])  # termios2.c_ospeed
    except OSError:
        pass
    try:
        return _TERMIOS_SPEEDS.get(termios.tcgetattr(fd)[5])
    except termios.error:
        return None


class FakeServoBus:
    """Six STS3215 servos (ids 1..6 by default) on a pty; ``port`` is the path the driver opens."""

    def __init__(self, ids: tuple[int, ...] = (1, 2, 3, 4, 5, 6), reply_delay_s: float = 0.0,
                 baudrate: int | None = None) -> None:
        self.servos = {sid: FakeServo(sid) for sid in ids}
        self.reply_delay_s = reply_delay_s
        self.baudrate = baudrate
        self.bauds_heard: list[int | None] = []
        """The line rate of every request (what a baud scan tried, in order)."""
        self.unplugged = False
        self.corrupt = 0
        self.silent_ids: set[int] = set()
        self.requests = 0
        self.lock = threading.Lock()
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-servo-bus", daemon=True)
        self._thread.start()

    def set_actual(self, ticks: dict[int, int]) -> None:
        with self.lock:
            for sid, value in ticks.items():
                self.servos[sid].actual_ticks = int(value)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> FakeServoBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the emulated bus ---------------------------------------------------------------------------

    def _run(self) -> None:
        buffer = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.02)
            if not ready:
                continue
            try:
                buffer.extend(os.read(self._master, 4096))
            except OSError:
                return
            while True:
                try:
                    packet = parse_packet(buffer)
                except PacketError:
                    continue  # a real servo ignores a packet with a bad checksum
                if packet is None:
                    break
                self._answer(packet.servo_id, packet.code, packet.params)

    def _reply(self, servo_id: int, data: bytes) -> None:
        if self.unplugged or servo_id in self.silent_ids:
            return
        packet = bytearray(status_packet(servo_id, 0, data))
        if self.corrupt > 0:
            self.corrupt -= 1
            packet[-1] ^= 0x5A
        if self.reply_delay_s:
            self._stop.wait(self.reply_delay_s)
        os.write(self._master, bytes(packet))

    def _answer(self, servo_id: int, instruction: int, params: bytes) -> None:
        with self.lock:
            self.requests += 1
            line_baud = pty_line_baud(self._master)
            if not self.bauds_heard or self.bauds_heard[-1] != line_baud:
                self.bauds_heard.append(line_baud)
            if self.baudrate is not None and line_baud != self.baudrate:
                return  # at another rate the servos see framing errors, not a packet
            if instruction == Instruction.SYNC_READ and servo_id == BROADCAST_ID:
                addr, size, ids = params[0], params[1], params[2:]
                for sid in ids:
                    servo = self.servos.get(sid)
                    if servo is not None:
                        self._reply(sid, bytes(servo.register_bytes()[addr : addr + size]))
                return
            if instruction == Instruction.SYNC_WRITE and servo_id == BROADCAST_ID:
                addr, size = params[0], params[1]
                body = params[2:]
                for i in range(0, len(body), size + 1):
                    servo = self.servos.get(body[i])
                    if servo is not None:
                        servo.write_bytes(addr, body[i + 1 : i + 1 + size])
                return
            servo = self.servos.get(servo_id)
            if servo is None:
                return
            if instruction == Instruction.PING:
                self._reply(servo_id, b"")
            elif instruction == Instruction.READ:
                addr, size = params[0], params[1]
                self._reply(servo_id, bytes(servo.register_bytes()[addr : addr + size]))
            elif instruction == Instruction.WRITE:
                servo.write_bytes(params[0], params[1:])
                self._reply(servo_id, b"")
