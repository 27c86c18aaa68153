"""Configuration of the Piper follower."""

from __future__ import annotations

from dataclasses import dataclass

from controller.config_loader import require

COMMON_CAN_INTERFACES = ("socketcan", "slcan", "virtual", "pcan", "kvaser", "gs_usb")
"""python-can interface names accepted without importing python-can to check."""


@dataclass(frozen=True, slots=True)
class PiperFollowerConfig:
    """``can_name`` the SocketCAN interface (fixed 1 Mbit/s, ``can_activate.sh can0 1000000``);
    ``bustype`` python-can interface (``socketcan``; ``slcan`` for serial-CAN modules; ``virtual``
    in tests); ``judge_flag`` lets the SDK check that the port exists, is up and at 1 Mbit/s;
    ``speed_pct`` the firmware's joint speed limit (``MotionCtrl_2`` ``move_spd_rate_ctrl``,
    0–100 % of the joints' maximum speed), the gentle default suits teleoperation next to a fragile
    object; ``feedback_timeout_s``: joint or gripper feedback older than this is a device fault (the
    arm sends it at 200 Hz, hardware.md §2.6, so 100 ms is twenty frames missed: margin for the
    SDK's Python reader thread on a busy host); ``min_feedback_hz``
    the rate below which ``doctor`` and ``connect`` complain (the reflex needs ≥ 100 Hz);
    ``max_error_frames_per_s`` CAN error frames within one second beyond which the bus is faulted
    even without a bus-off or error-passive report (a healthy Piper bus carries none).
    ``bustype`` may be any interface python-can knows (``can.VALID_INTERFACES``, which plugins
    extend through the ``can.interface`` entry point), e.g. ``pcan`` or ``kvaser`` adapters."""

    can_name: str = "can0"
    bustype: str = "socketcan"
    judge_flag: bool = True
    speed_pct: int = 30
    enable_timeout_s: float = 2.0
    feedback_timeout_s: float = 0.1
    connect_timeout_s: float = 1.0
    min_feedback_hz: float = 100.0
    max_error_frames_per_s: int = 20

    def validate(self) -> None:
        require(bool(self.can_name), "can_name", "must name the CAN interface (can0)")
        if self.bustype not in COMMON_CAN_INTERFACES:  # importing python-can costs ~0.2 s: only then
            from can.interfaces import VALID_INTERFACES

            require(self.bustype in VALID_INTERFACES, "bustype",
                    f"must be a python-can interface ({', '.join(sorted(VALID_INTERFACES))})")
        require(1 <= self.speed_pct <= 100, "speed_pct", "must be 1..100")
        require(0.1 <= self.enable_timeout_s <= 30.0, "enable_timeout_s", "must be 0.1..30 s")
        require(0.005 <= self.feedback_timeout_s <= 1.0, "feedback_timeout_s", "must be 5 ms..1 s")
        require(0.05 <= self.connect_timeout_s <= 30.0, "connect_timeout_s", "must be 0.05..30 s")
        require(1.0 <= self.min_feedback_hz <= 1000.0, "min_feedback_hz", "must be 1..1000 Hz")
        require(1 <= self.max_error_frames_per_s <= 10_000, "max_error_frames_per_s", "must be 1..10000")
