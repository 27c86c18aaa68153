"""Feetech STS3215 servo bus (protocol 0) over pyserial: packet codec and bus (hardware.md §1)."""

from controller.hardware.feetech.bus import FeetechBus, ServoBusError
from controller.hardware.feetech.config import FeetechBusConfig
from controller.hardware.feetech.protocol import (
    ADDR,
    BROADCAST_ID,
    Instruction,
    StatusPacket,
    decode_sign_magnitude,
    encode_sign_magnitude,
)

__all__ = [
    "ADDR",
    "BROADCAST_ID",
    "FeetechBus",
    "FeetechBusConfig",
    "Instruction",
    "ServoBusError",
    "StatusPacket",
    "decode_sign_magnitude",
    "encode_sign_magnitude",
]
