"""A Feetech STS3215 bus on pyserial: ping, read, write, sync-read, sync-write (hardware.md §1.1).

The bus is half-duplex request/response; every reply is awaited with a deadline (``timeout_s``),
so an unplugged adapter or a silent servo raises ``ServoBusError`` instead of hanging. A corrupt
status packet (bad checksum, wrong id) is retried ``retries`` times (Feetech buses occasionally
return one, hardware.md §1.3); the input buffer is flushed before each request so a late reply to
an earlier request can never be taken for the answer to this one.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Sequence

from controller.hardware.feetech.config import FeetechBusConfig
from controller.hardware.feetech.protocol import (
    ADDR,
    BROADCAST_ID,
    Instruction,
    PacketError,
    StatusPacket,
    decode_register,
    encode_register,
    instruction_packet,
    parse_packet,
)
from controller.hardware.interfaces import DeviceError, NotConnectedError


class ServoBusError(DeviceError):
    """The serial bus failed: port missing, no reply in time, corrupt replies, servo error bits."""


class FeetechBus:
    def __init__(self, config: FeetechBusConfig, name: str = "feetech_bus") -> None:
        config.validate()
        self.config = config
        self.name = name
        self._serial = None
        self._lock = threading.Lock()
        self._rx = bytearray()
        self.corrupt_replies = 0
        """Replies dropped for a bad checksum or header (counted across retries)."""

    # --- lifecycle --------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._serial is not None

    def connect(self) -> None:
        import serial  # pyserial

        if self._serial is not None:
            return
        try:
            self._serial = serial.Serial(
                self.config.port,
                self.config.baudrate,
                timeout=0,
                write_timeout=max(0.1, 5 * self.config.timeout_s),  # a busy host can delay a pty write
            )
        except (serial.SerialException, OSError) as exc:
            raise ServoBusError(self.name, f"cannot open {self.config.port}: {exc}") from exc

    def close(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            with contextlib.suppress(OSError):
                port.close()

    # --- transactions -----------------------------------------------------------------------------

    def ping(self, servo_id: int) -> int:
        """Ping ``servo_id``; returns its model number (STS3215 = 777)."""
        self._transact(servo_id, Instruction.PING, b"", 0)
        return self.read(servo_id, "Model_Number")

    def read(self, servo_id: int, register: str) -> int:
        addr, size = ADDR[register]
        reply = self._transact(servo_id, Instruction.READ, bytes((addr, size)), size)
        return decode_register(register, reply.data)

    def write(self, servo_id: int, register: str, value: int) -> None:
        addr, _ = ADDR[register]
        self._transact(servo_id, Instruction.WRITE, bytes((addr,)) + encode_register(register, value), 0)

    def sync_write(self, register: str, values: dict[int, int]) -> None:
        """One SYNC_WRITE to every servo in ``values``; no reply comes back."""
        addr, size = ADDR[register]
        params = bytes((addr, size)) + b"".join(
            bytes((sid,)) + encode_register(register, v) for sid, v in values.items()
        )
        with self._lock:
            self._send(instruction_packet(BROADCAST_ID, Instruction.SYNC_WRITE, params))

    def sync_read(self, register: str, servo_ids: Sequence[int]) -> dict[int, int]:
        """One SYNC_READ of ``register`` from ``servo_ids``; each servo answers with its own status
        packet. Retried as a whole when a reply is missing or corrupt."""
        addr, size = ADDR[register]
        params = bytes((addr, size, *servo_ids))
        packet = instruction_packet(BROADCAST_ID, Instruction.SYNC_READ, params)
        last_error = ""
        for _ in range(self.config.retries + 1):
            with self._lock:
                self._send(packet)
                values: dict[int, int] = {}
                deadline = time.monotonic() + self.config.timeout_s
                try:
                    while len(values) < len(servo_ids):
                        reply = self._receive(deadline)
                        if reply.servo_id not in servo_ids or len(reply.data) != size:
                            self.corrupt_replies += 1
                            raise PacketError(f"unexpected reply from id {reply.servo_id}")
                        self._check_error(reply)
                        values[reply.servo_id] = decode_register(register, reply.data)
                    return {sid: values[sid] for sid in servo_ids}
                except PacketError as exc:
                    last_error = str(exc)
                    self._drain()
                except TimeoutError as exc:
                    missing = [sid for sid in servo_ids if sid not in values]
                    last_error = f"{exc} (no reply from id {', '.join(map(str, missing))})"
        raise ServoBusError(self.name, f"sync-read {register} failed: {last_error}")

    # --- internals --------------------------------------------------------------------------------

    def _transact(self, servo_id: int, instruction: int, params: bytes, size: int) -> StatusPacket:
        packet = instruction_packet(servo_id, instruction, params)
        last_error = ""
        for _ in range(self.config.retries + 1):
            with self._lock:
                self._send(packet)
                try:
                    reply = self._receive(time.monotonic() + self.config.timeout_s)
                except (PacketError, TimeoutError) as exc:
                    last_error = str(exc)
                    self._drain()
                    continue
            if reply.servo_id != servo_id or len(reply.data) != size:
                self.corrupt_replies += 1
                last_error = f"unexpected reply (id {reply.servo_id}, {len(reply.data)} data bytes)"
                continue
            self._check_error(reply)
            return reply
        what = Instruction(instruction).name
        raise ServoBusError(self.name, f"servo {servo_id}: {what} failed: {last_error}")

    def _check_error(self, reply: StatusPacket) -> None:
        if reply.error:
            raise ServoBusError(self.name, f"servo {reply.servo_id} reports {', '.join(reply.error_names())}")

    def _port(self):
        if self._serial is None:
            raise NotConnectedError(self.name, "serial port not open (call connect() first)")
        return self._serial

    def _send(self, packet: bytes) -> None:
        port = self._port()
        try:
            port.reset_input_buffer()
            self._rx.clear()
            port.write(packet)
        except OSError as exc:  # SerialException is an OSError: unplugged adapter
            raise ServoBusError(self.name, f"write to {self.config.port} failed: {exc}") from exc

    def _drain(self, quiet_s: float = 0.002) -> None:
        """Let the rest of a failed exchange arrive and drop it, so a retry starts on a quiet line."""
        port = self._port()
        end = time.monotonic() + self.config.timeout_s
        try:
            port.timeout = quiet_s
            while time.monotonic() < end and port.read(4096):
                pass
        except OSError as exc:
            raise ServoBusError(self.name, f"read from {self.config.port} failed: {exc}") from exc
        self._rx.clear()

    def _receive(self, deadline: float) -> StatusPacket:
        port = self._port()
        while True:
            try:
                parsed = parse_packet(self._rx)
            except PacketError:
                self.corrupt_replies += 1
                raise
            if parsed is not None:
                return StatusPacket(parsed.servo_id, parsed.code, parsed.params)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no reply within {self.config.timeout_s * 1e3:.0f} ms")
            try:
                port.timeout = min(remaining, 0.005)
                chunk = port.read(max(1, port.in_waiting))
            except OSError as exc:
                raise ServoBusError(self.name, f"read from {self.config.port} failed: {exc}") from exc
            self._rx.extend(chunk)
