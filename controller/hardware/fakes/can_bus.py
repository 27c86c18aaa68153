"""python-can's ``virtual`` bus with the faults a real CAN adapter shows, for the fake Piper firmware.

piper_sdk opens its buses itself (``can.interface.Bus(bustype=...)``) and python-can accepts only
interface names known when it was imported (``can.util`` keeps a frozen ``VALID_INTERFACES``), so
a new interface name cannot be registered at test time. Instead ``adapter_faults()`` switches
python-can's ``VirtualBus`` itself, per channel and while the context is held, to behave like the
hardware does; buses on other channels, and the firmware's own bus (``exempt``), are untouched:

- ``tx_fails``: ``send`` raises ``can.CanOperationError("Transmit buffer full")``, python-can
  SocketCAN's error when the kernel queue is full (no node ACKs, adapter gone);
- ``state``: what ``bus.state`` reports, as interfaces with a state query do (PCAN, Kvaser);
  SocketCAN itself always says ACTIVE and reports bus-off through error frames instead.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import can
from can.interfaces.virtual import VirtualBus


@dataclass
class ChannelFaults:
    tx_fails: bool = False
    state: can.BusState = can.BusState.ACTIVE


_lock = threading.Lock()
_faults: dict[str, ChannelFaults] = {}
_exempt: set[int] = set()
_installed = 0
_original_send = VirtualBus.send


def channel_faults(channel: str) -> ChannelFaults:
    """The fault switches of ``channel`` (shared by every bus opened on it, like one cable)."""
    with _lock:
        return _faults.setdefault(str(channel), ChannelFaults())


def exempt(bus: VirtualBus) -> None:
    """``bus`` (the fake arm's own) keeps working whatever its channel's faults."""
    with _lock:
        _exempt.add(id(bus))


def _faults_of(bus: VirtualBus) -> ChannelFaults | None:
    if id(bus) in _exempt:
        return None
    return _faults.get(str(bus.channel_id))


def _send(self: VirtualBus, msg: can.Message, timeout: float | None = None) -> None:
    faults = _faults_of(self)
    if faults is not None and faults.tx_fails:
        self._check_if_open()
        raise can.CanOperationError("Transmit buffer full")
    _original_send(self, msg, timeout)


def _state(self: VirtualBus) -> can.BusState:
    faults = _faults_of(self)
    return can.BusState.ACTIVE if faults is None else faults.state


@contextlib.contextmanager
def adapter_faults(channel: str, *own_buses: VirtualBus) -> Iterator[ChannelFaults]:
    """Enable the fault switches of ``channel`` (``own_buses`` exempt) while held."""
    global _installed
    with _lock:
        if _installed == 0:
            VirtualBus.send = _send  # type: ignore[method-assign]
            VirtualBus.state = property(_state)  # type: ignore[assignment, method-assign]
        _installed += 1
        faults = _faults.setdefault(str(channel), ChannelFaults())
        _exempt.update(id(b) for b in own_buses)
    try:
        yield faults
    finally:
        with _lock:
            _faults.pop(str(channel), None)
            _exempt.difference_update(id(b) for b in own_buses)
            _installed -= 1
            if _installed == 0:
                VirtualBus.send = _original_send  # type: ignore[method-assign]
                del VirtualBus.state  # back to BusABC's (always ACTIVE)
