"""Serial settings of a Feetech bus."""

from __future__ import annotations

from dataclasses import dataclass

from controller.config_loader import require


@dataclass(frozen=True, slots=True)
class FeetechBusConfig:
    """``port``: a stable path (``/dev/serial/by-id/...``) or ``/dev/ttyACM0``; ``baudrate`` 1 Mbaud
    (the SO101 default, hardware.md §1.3); ``timeout_s`` per reply: the wire time of a 6-servo
    sync-read is 0.6 ms and USB adds 1–16 ms (§1.6), so 20 ms fails fast on an unplugged bus while
    passing a slow FTDI adapter; ``retries`` of a corrupt or missing reply (lerobot uses 2)."""

    port: str = "/dev/ttyACM0"
    baudrate: int = 1_000_000
    timeout_s: float = 0.02
    retries: int = 2

    def validate(self) -> None:
        require(bool(self.port), "port", "must name the serial device")
        require(self.baudrate in (1_000_000, 500_000, 250_000, 128_000, 115_200, 57_600, 38_400, 19_200),
                "baudrate", "must be a Feetech baud rate (1000000 for the SO101)")
        require(0.001 <= self.timeout_s <= 1.0, "timeout_s", "must be 1 ms .. 1 s")
        require(0 <= self.retries <= 10, "retries", "must be 0..10")
