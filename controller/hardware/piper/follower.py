"""The Piper follower (``FollowerArm``) on ``piper_sdk``'s ``C_PiperInterface_V2``.

The SDK's own reader thread parses every feedback frame into cached messages; ``read_state`` only
reads that cache, so it never waits on the bus (the 25 Hz loop calls it every tick). Feedback older
than ``feedback_timeout_s`` — unplugged adapter, CAN bus-off, arm powered down — raises
``DeviceError`` so the station faults instead of acting on a frozen reading. Units: the SDK takes
and reports joints in 0.001°, the gripper opening in 0.001 mm and its effort in 0.001 N·m.

CAN errors: ``CanHealth`` hooks the SDK's port to see error frames (bus-off, error-passive, bursts
of bus errors), failed sends and python-can's ``bus.state``; any of them latches a device fault that
``read_state`` and every command raise at once, until ``reconnect``.

The SDK caches one interface per CAN name for the whole process (a class-level singleton,
hardware.md §2.1), so ``PiperPorts`` keeps one port per CAN name: it stays open after ``close`` and
is reused by the next connect, and only one follower at a time may hold it (two stations in one
process on the same arm are refused; on different CAN names they are independent). A reconnect
reuses the port while feedback flows, else closes it, waits for the SDK's reader thread to leave and
opens a fresh bus, so nothing accumulates across reconnects.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from controller.hardware.interfaces import (
    DeviceError,
    DeviceStateError,
    FollowerState,
    GripperLimits,
    JointLimits,
    NotConnectedError,
    check_joint_count,
)
from controller.hardware.piper.config import PiperFollowerConfig

if TYPE_CHECKING:  # python-can is imported with the port, not with the station config
    from controller.hardware.piper.can_health import CanHealth

MILLIDEG_PER_RAD = 180_000.0 / math.pi
_CTRL_MODE_CAN = 0x01
_MOVE_J = 0x01
_ESTOP = 0x01
_RESUME = 0x02
_GRIPPER_ENABLE = 0x01
_GRIPPER_DISABLE = 0x00
ARM_STATUS_ESTOP = 0x01


@dataclass
class _Port:
    piper: Any
    health: CanHealth
    holder: object | None = None


class PiperPorts:
    """The process's open Piper ports, one per CAN name, mirroring piper_sdk's per-name singleton."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ports: dict[str, _Port] = {}

    def acquire(self, holder: object, config: PiperFollowerConfig, device: str) -> _Port:
        """The port for ``config.can_name``, opened if needed and held by ``holder``."""
        with self._lock:
            port = self._ports.get(config.can_name)
            if port is not None and port.holder is not None and port.holder is not holder:
                raise DeviceError(device, f"CAN interface {config.can_name!r} is already used by another "
                                  "follower in this process (one station per arm)")
            if port is None:
                from controller.hardware.piper.can_health import CanHealth

                port = _Port(_open_sdk_port(config, device), CanHealth(config.max_error_frames_per_s))
                self._ports[config.can_name] = port
            port.health.attach(port.piper.GetCanBus())
            port.holder = holder
            return port

    def release(self, holder: object, can_name: str) -> None:
        with self._lock:
            port = self._ports.get(can_name)
            if port is not None and port.holder is holder:
                port.holder = None

    def reopen(self, holder: object, config: PiperFollowerConfig, device: str) -> _Port:
        """Close the bus under ``config.can_name`` and open a fresh one (a dead adapter)."""
        with self._lock:
            port = self._ports.pop(config.can_name, None)
        if port is not None:
            _close_sdk_port(port.piper)
        return self.acquire(holder, config, device)

    def park(self, can_name: str) -> None:
        """Disconnect the SDK's port (its reader stops) but keep the entry: the next reconnect finds
        no feedback there and reopens it."""
        port = self._ports.get(can_name)
        if port is not None and port.piper.get_connect_status():
            with contextlib.suppress(Exception):
                port.piper.DisconnectPort()

    def holder(self, can_name: str) -> object | None:
        port = self._ports.get(can_name)
        return None if port is None else port.holder


PORTS = PiperPorts()
"""The process's ports: piper_sdk's own singleton is process-wide, so this is too."""


def _open_sdk_port(config: PiperFollowerConfig, device: str) -> Any:
    from piper_sdk import C_PiperInterface_V2

    try:
        piper = C_PiperInterface_V2(config.can_name, judge_flag=config.judge_flag, can_auto_init=False)
        _join_sdk_reader(piper)  # a reader left from a closed port must not serve the new bus
        piper.CreateCanBus(config.can_name, bustype=config.bustype, judge_flag=config.judge_flag)
        piper.ConnectPort(can_init=False, piper_init=False)
    except Exception as exc:  # the SDK raises ConnectionError / ValueError / OSError
        raise DeviceError(device, f"cannot open CAN interface {config.can_name!r}: {exc}") from exc
    return piper


def _close_sdk_port(piper: Any) -> None:
    with contextlib.suppress(Exception):  # closing a dead bus must not raise
        piper.DisconnectPort()
    _join_sdk_reader(piper)


def _join_sdk_reader(piper: Any, timeout_s: float = 2.0) -> None:
    """Wait for the SDK's ReadCan thread of a disconnected port to leave (≤ its 1 s ``recv``).

    piper_sdk 0.6.2's ``DisconnectPort`` means to join it but tests ``hasattr(self, 'can_deal_th')``,
    the unmangled name, so it never does; and ``ConnectPort`` starts a new reader only if the old one
    is dead. Without this join a reopen races the old reader's exit and can be left with none.
    """
    if piper.get_connect_status():
        return
    reader = getattr(piper, "_C_PiperInterface_V2__can_deal_th", None)
    if isinstance(reader, threading.Thread) and reader.is_alive():
        reader.join(timeout_s)


class PiperFollower:
    def __init__(
        self,
        config: PiperFollowerConfig,
        joint_limits: JointLimits,
        gripper_limits: GripperLimits,
        name: str = "follower",
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        ports: PiperPorts | None = None,
    ) -> None:
        config.validate()
        joint_limits.validate()
        gripper_limits.validate()
        self.config = config
        self.joint_limits = joint_limits
        self.gripper_limits = gripper_limits
        self.name = name
        self._clock = clock
        self._wall = wall  # CAN frame timestamps are wall-clock (SocketCAN, python-can virtual)
        self._ports = ports if ports is not None else PORTS
        self._piper: Any = None
        self._health: CanHealth | None = None
        self._enabled = False
        self._estopped = False

    # --- lifecycle --------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._piper is not None

    def connect(self) -> None:
        """Open (or take over) the CAN port, start the SDK's reader and wait for the first feedback."""
        if self._piper is not None:
            return
        cfg = self.config
        port = self._ports.acquire(self, cfg, self.name)
        self._attach(port)
        if port.health.fault() is not None or not self._wait_for_feedback():
            # A bus that is dead or faulted from before: a fresh bus once, then give up.
            since = self._wall()
            port = self._ports.reopen(self, cfg, self.name)
            self._attach(port)
            port.health.reset()
            if not self._wait_for_feedback(newer_than_wall_s=since):
                self._detach()
                raise DeviceError(
                    self.name,
                    f"no feedback frames on {cfg.can_name} within {cfg.connect_timeout_s:g} s "
                    "(is the arm powered and the CAN cable on the arm's port?)",
                )
        fault = self._health.fault() if self._health is not None else None
        if fault is not None:
            self._detach()
            raise DeviceError(self.name, f"{fault} on {cfg.can_name}")
        piper = self._piper
        self._enabled = all(piper.GetArmEnableStatus())
        self._estopped = piper.GetArmStatus().arm_status.arm_status == ARM_STATUS_ESTOP

    def _attach(self, port: _Port) -> None:
        self._piper = port.piper
        self._health = port.health

    def _detach(self) -> None:
        self._enabled = False
        self._piper = None
        self._health = None
        self._ports.release(self, self.config.can_name)

    def close(self) -> None:
        """Stop using the arm and let another follower take the port. The SDK's CAN port stays open
        for this process (``PiperPorts``)."""
        self._detach()

    def reconnect(self) -> None:
        """After a fault: clear the CAN health latch and keep the SDK's port when feedback flows
        again with no new CAN error (cable back, bus-off recovered by the kernel's ``restart-ms``),
        else reopen it. The arm comes back disabled (``enable()`` re-sends the mode frames)."""
        if self._piper is None:
            self.connect()
            return
        self._health.reset()
        self._enabled = False
        since = self._wall()
        if (self._piper.get_connect_status() and self._wait_for_feedback(newer_than_wall_s=since)
                and self._health.fault() is None):
            return
        self._detach()
        since = self._wall()  # the SDK instance (one per CAN name) still caches the old feedback
        port = self._ports.reopen(self, self.config, self.name)
        self._attach(port)
        port.health.reset()
        if not self._wait_for_feedback(newer_than_wall_s=since):
            self._detach()
            raise DeviceError(self.name, f"no feedback frames on {self.config.can_name} after reopening it "
                              "(is the arm powered and the CAN cable on the arm's port?)")
        fault = self._health.fault()
        if fault is not None:
            self._detach()
            raise DeviceError(self.name, f"{fault} on {self.config.can_name}")

    def _wait_for_feedback(self, newer_than_wall_s: float = 0.0) -> bool:
        """Joint and gripper feedback fresher than ``feedback_timeout_s`` (and, for a reconnect,
        received after ``newer_than_wall_s``: a reading cached before the fault proves nothing)."""
        # Deadlines on wall time, not the station clock: a paused (simulated) clock must not hang.
        deadline = time.monotonic() + self.config.connect_timeout_s
        while time.monotonic() < deadline:
            if (self._feedback_age_s() <= self.config.feedback_timeout_s
                    and self._oldest_feedback_wall_s() > newer_than_wall_s):
                return True
            time.sleep(0.005)
        return False

    def _oldest_feedback_wall_s(self) -> float:
        piper = self._piper
        if piper is None:
            return 0.0
        return min(piper.GetArmJointMsgs().time_stamp, piper.GetArmGripperMsgs().time_stamp)

    def can_fault(self) -> str | None:
        """The latched CAN fault (bus-off, error-passive, error-frame burst, failed send) or None."""
        return None if self._health is None else self._health.fault()

    def _sdk(self, action: str, despite_can_fault: bool = False):
        if self._piper is None:
            raise NotConnectedError(self.name, f"cannot {action}: not connected (call connect() first)")
        fault = self._health.fault() if self._health is not None else None
        if fault is not None and self._health.reader_spinning:
            # Stop the SDK's reader spinning on the bad bus state; reconnect opens a fresh port.
            self._ports.park(self.config.can_name)
        if fault is not None and not despite_can_fault:
            raise DeviceError(self.name, f"cannot {action}: {fault} on {self.config.can_name} (reconnect)")
        return self._piper

    # --- modes ------------------------------------------------------------------------------------

    def enable(self) -> None:
        """Resume from an e-stop, enable all motors (``EnablePiper`` loop), CAN joint mode, gripper."""
        piper = self._sdk("enable")
        if self._estopped:
            piper.EmergencyStop(_RESUME)
        deadline = time.monotonic() + self.config.enable_timeout_s
        while not piper.EnablePiper():
            if time.monotonic() > deadline:
                raise DeviceStateError(
                    self.name, f"motors did not report enabled within {self.config.enable_timeout_s:g} s"
                )
            time.sleep(0.01)
        piper.MotionCtrl_2(_CTRL_MODE_CAN, _MOVE_J, self.config.speed_pct, 0x00)
        state = piper.GetArmGripperMsgs().gripper_state
        piper.GripperCtrl(abs(int(state.grippers_angle)), 0, _GRIPPER_ENABLE, 0)
        self._enabled = True
        self._estopped = False

    def disable(self) -> None:
        piper = self._sdk("disable", despite_can_fault=True)  # always try to stop
        piper.GripperCtrl(0, 0, _GRIPPER_DISABLE, 0)
        deadline = time.monotonic() + self.config.enable_timeout_s
        while piper.DisablePiper():
            if time.monotonic() > deadline:
                break  # reported below through the state; disabling must never hang the caller
            time.sleep(0.01)
        self._enabled = False

    def emergency_stop(self) -> None:
        """``MotionCtrl_1`` quick stop (0x150); latched here until ``enable()``."""
        piper = self._sdk("emergency-stop", despite_can_fault=True)  # always try to stop
        piper.EmergencyStop(_ESTOP)
        self._enabled = False
        self._estopped = True

    # --- commands ---------------------------------------------------------------------------------

    def _commandable(self, action: str):
        piper = self._sdk(action)
        if self._estopped:
            raise DeviceStateError(
                self.name, f"cannot {action}: emergency stop is latched (enable() to resume)"
            )
        if not self._enabled:
            raise DeviceStateError(self.name, f"cannot {action}: the arm is disabled (call enable() first)")
        return piper

    def command_joints(self, joints_rad: Sequence[float]) -> None:
        piper = self._commandable("command joints")
        check_joint_count(joints_rad, 6, self.name)
        targets = self.joint_limits.check(joints_rad, self.name)
        # The mode frame goes with every command (hardware.md §2.6: the arm drops back otherwise).
        piper.MotionCtrl_2(_CTRL_MODE_CAN, _MOVE_J, self.config.speed_pct, 0x00)
        piper.JointCtrl(*(round(v * MILLIDEG_PER_RAD) for v in targets))

    def command_gripper(self, opening_mm: float, effort_nm: float) -> None:
        piper = self._commandable("command the gripper")
        opening, effort = self.gripper_limits.check(opening_mm, effort_nm, self.name)
        piper.GripperCtrl(round(opening * 1000.0), round(effort * 1000.0), _GRIPPER_ENABLE, 0)

    # --- feedback ---------------------------------------------------------------------------------

    def _feedback_age_s(self) -> float:
        piper = self._piper
        if piper is None:
            return math.inf
        joint_t = piper.GetArmJointMsgs().time_stamp
        grip_t = piper.GetArmGripperMsgs().time_stamp
        if not joint_t or not grip_t:
            return math.inf
        return self._wall() - min(joint_t, grip_t)

    def feedback_hz(self) -> tuple[float, float]:
        """(joint, gripper) feedback rates measured by the SDK."""
        piper = self._sdk("read the feedback rate")
        return float(piper.GetArmJointMsgs().Hz), float(piper.GetArmGripperMsgs().Hz)

    def read_state(self) -> FollowerState:
        piper = self._sdk("read the state")
        age = self._feedback_age_s()
        if age > self.config.feedback_timeout_s:
            raise DeviceError(
                self.name,
                f"no feedback from the arm for {age * 1e3:.0f} ms on {self.config.can_name} "
                "(CAN unplugged, bus-off or arm powered down)",
            )
        joints_msg = piper.GetArmJointMsgs()
        js = joints_msg.joint_state
        grip = piper.GetArmGripperMsgs().gripper_state
        status = piper.GetArmStatus().arm_status
        estopped = self._estopped or status.arm_status == ARM_STATUS_ESTOP
        joints = tuple(
            v / MILLIDEG_PER_RAD
            for v in (js.joint_1, js.joint_2, js.joint_3, js.joint_4, js.joint_5, js.joint_6)
        )
        t_s = self._clock() - max(0.0, self._wall() - joints_msg.time_stamp)
        return FollowerState(
            joints_rad=joints,
            gripper_opening_mm=abs(grip.grippers_angle) / 1000.0,
            gripper_effort_nm=abs(grip.grippers_effort) / 1000.0,
            enabled=self._enabled and not estopped,
            estopped=estopped,
            t_s=t_s,
        )
