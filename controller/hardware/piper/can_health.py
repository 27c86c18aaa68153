"""CAN bus health under ``piper_sdk``: error frames, bus-off, error-passive and failed sends.

piper_sdk 0.6.2 hides all of these. Its reader hands every received frame, error frames included,
to ``ParseCANFrame``, which drops ids it does not know; ``SendCanMessage`` catches ``can.CanError``
and returns ``SEND_MESSAGE_FAILED`` (or ``SEND_CAN_BUS_NOT_OK`` when ``bus.state`` is not ACTIVE),
which the V2 interface only logs; and with ``bus.state`` PASSIVE or ERROR its reader stops reading.
``CanHealth`` hooks the SDK's ``C_STD_CAN`` (``GetCanBus()``) at those two public seams: the
receive callback and ``SendCanMessage``, and reads python-can's ``bus.state`` where the interface
reports it (PCAN, Kvaser…; SocketCAN always says ACTIVE and reports through error frames).

SocketCAN error frames (``linux/can/error.h``; python-can enables them, ``CAN_RAW_ERR_FILTER``):
``is_error_frame`` with the error class in the id, the controller detail in ``data[1]``. A fault
latches until ``reset`` (the driver's reconnect), so a bus that flaps is still seen.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

# Error classes (can_id bits of an error frame) and controller bits (data[1]), linux/can/error.h.
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20

_CLASS_NAMES = {CAN_ERR_TX_TIMEOUT: "tx timeout", CAN_ERR_LOSTARB: "lost arbitration",
                CAN_ERR_CRTL: "controller", CAN_ERR_PROT: "protocol violation",
                CAN_ERR_TRX: "transceiver", CAN_ERR_ACK: "no ACK", CAN_ERR_BUSOFF: "bus-off",
                CAN_ERR_BUSERROR: "bus error", CAN_ERR_RESTARTED: "controller restarted"}


def describe_error_frame(msg: can.Message) -> str:
    classes = [name for bit, name in _CLASS_NAMES.items() if msg.arbitration_id & bit]
    return ", ".join(classes) or f"error class 0x{msg.arbitration_id:x}"


class CanHealth:
    """Watches one SDK port. ``fault()`` is the latched reason or None; thread-safe.

    ``error_frames_per_s``: more error frames than this within one second (bus errors, missing
    ACKs) is a fault even without a state change: a healthy Piper bus carries none, and at 3000
    frames/s a broken termination produces hundreds.
    """

    def __init__(self, error_frames_per_s: int = 20, clock: Callable[[], float] = time.monotonic) -> None:
        self.error_frames_per_s = error_frames_per_s
        self._clock = clock
        self._lock = threading.Lock()
        self._fault: str | None = None
        self._recent: deque[float] = deque()
        self.error_frames = 0
        self.failed_sends = 0
        self.reader_spinning = False
        """True once ``bus.state`` left ACTIVE: the SDK's reader then returns at once without
        reading, in a loop without a sleep (one core at 100 % holding the GIL) until the port closes."""
        self._std_can: Any = None

    # --- hooks on the SDK's C_STD_CAN ---------------------------------------------------------------

    def attach(self, std_can: Any) -> None:
        """Wrap the receive callback and ``SendCanMessage`` of ``piper.GetCanBus()``."""
        if std_can is None or getattr(std_can, "_reflex_health", None) is self:
            return
        parse = std_can.callback_function
        send = std_can.SendCanMessage
        failed = {std_can.CAN_STATUS.SEND_MESSAGE_FAILED, std_can.CAN_STATUS.SEND_CAN_BUS_NOT_OK}

        def on_frame(msg: can.Message) -> None:
            if msg.is_error_frame:
                self.on_error_frame(msg)
                return  # no Piper id: the SDK would drop it
            parse(msg)

        def send_checked(*args: Any, **kwargs: Any) -> Any:
            status = send(*args, **kwargs)
            if status in failed:
                self.on_send_failed(str(getattr(status, "name", status)), self.bus_state(std_can))
            return status

        std_can.callback_function = on_frame
        std_can.SendCanMessage = send_checked
        std_can._reflex_health = self
        self._std_can = std_can

    # --- events -----------------------------------------------------------------------------------

    def on_error_frame(self, msg: can.Message) -> None:
        now = self._clock()
        data = bytes(msg.data) + bytes(8)
        with self._lock:
            self.error_frames += 1
            self._recent.append(now)
            while self._recent and now - self._recent[0] > 1.0:
                self._recent.popleft()
            if self._fault is not None:
                return
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self._fault = "CAN bus-off (error frame): the controller stopped sending"
            elif msg.arbitration_id & CAN_ERR_CRTL and data[1] & (CAN_ERR_CRTL_RX_PASSIVE
                                                                  | CAN_ERR_CRTL_TX_PASSIVE):
                side = "tx" if data[1] & CAN_ERR_CRTL_TX_PASSIVE else "rx"
                self._fault = f"CAN error-passive ({side}, error frame): frames are failing on the bus"
            elif len(self._recent) > self.error_frames_per_s:
                self._fault = (f"{len(self._recent)} CAN error frames within 1 s "
                               f"(last: {describe_error_frame(msg)})")

    def on_send_failed(self, status: str, state: can.BusState | None) -> None:
        with self._lock:
            self.failed_sends += 1
            if self._fault is None:
                where = f", bus state {state.name}" if state not in (None, can.BusState.ACTIVE) else ""
                self._fault = f"a CAN frame could not be sent ({status}{where})"

    # --- queries ------------------------------------------------------------------------------------

    @staticmethod
    def bus_state(std_can: Any) -> can.BusState | None:
        """The worse of the SDK's receive and send buses' python-can ``state``."""
        worst = None
        for bus in (getattr(std_can, "recv_bus", None), getattr(std_can, "send_bus", None)):
            if not isinstance(bus, can.BusABC):
                continue
            try:
                state = bus.state
            except Exception:  # an interface whose state query fails says nothing
                continue
            if state is can.BusState.ERROR or (state is can.BusState.PASSIVE and worst is None):
                worst = state
        return worst

    def fault(self) -> str | None:
        """The latched fault, after checking the buses' reported state."""
        state = self.bus_state(self._std_can) if self._std_can is not None else None
        with self._lock:
            if state is not None:
                self.reader_spinning = True
            if self._fault is None and state is can.BusState.ERROR:
                self._fault = "CAN bus-off (bus state ERROR reported by the interface)"
            elif self._fault is None and state is can.BusState.PASSIVE:
                self._fault = "CAN error-passive (bus state PASSIVE reported by the interface)"
            return self._fault

    def reset(self) -> None:
        with self._lock:
            self._fault = None
            self.reader_spinning = False
            self._recent.clear()
