"""The Piper follower (``FollowerArm``) on ``piper_sdk``'s ``C_PiperInterface_V2``.

The SDK's own reader thread parses every feedback frame into cached messages; ``read_state`` only
reads that cache, so it never waits on the bus (the 25 Hz loop calls it every tick). Feedback older
than ``feedback_timeout_s`` — unplugged adapter, CAN bus-off, arm powered down — raises
``DeviceError`` so the station faults instead of acting on a frozen reading. Units: the SDK takes
and reports joints in 0.001°, the gripper opening in 0.001 mm and its effort in 0.001 N·m.

The SDK caches one interface per CAN name (singleton, hardware.md §2.1); its port stays open for the
process and every connect or reconnect reuses it while feedback flows.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Sequence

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

MILLIDEG_PER_RAD = 180_000.0 / math.pi
_CTRL_MODE_CAN = 0x01
_MOVE_J = 0x01
_ESTOP = 0x01
_RESUME = 0x02
_GRIPPER_ENABLE = 0x01
_GRIPPER_DISABLE = 0x00
ARM_STATUS_ESTOP = 0x01

_OPEN_PORTS: dict[str, object] = {}
"""CAN name → the SDK interface whose port is open in this process. piper_sdk keeps one interface
per CAN name, and its reader thread blocks in ``recv()`` without a timeout, so a port closed and
reopened can be left without a reader: the port is opened once and shared by every connect."""


class PiperFollower:
    def __init__(
        self,
        config: PiperFollowerConfig,
        joint_limits: JointLimits,
        gripper_limits: GripperLimits,
        name: str = "follower",
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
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
        self._piper = None
        self._enabled = False
        self._estopped = False

    # --- lifecycle --------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._piper is not None

    def connect(self) -> None:
        """Open the CAN port, start the SDK's reader thread and wait for the first feedback."""
        from piper_sdk import C_PiperInterface_V2

        if self._piper is not None:
            return
        cfg = self.config
        piper = _OPEN_PORTS.get(cfg.can_name)
        if piper is None:
            try:
                piper = C_PiperInterface_V2(cfg.can_name, judge_flag=cfg.judge_flag, can_auto_init=False)
                piper.CreateCanBus(cfg.can_name, bustype=cfg.bustype, judge_flag=cfg.judge_flag)
                piper.ConnectPort(can_init=False, piper_init=False)
            except Exception as exc:  # the SDK raises ConnectionError / ValueError / OSError
                raise DeviceError(self.name, f"cannot open CAN interface {cfg.can_name!r}: {exc}") from exc
            _OPEN_PORTS[cfg.can_name] = piper
        self._piper = piper
        if not self._wait_for_feedback():
            self._piper = None
            self._reopen_port_next_time()
            raise DeviceError(
                self.name,
                f"no feedback frames on {cfg.can_name} within {cfg.connect_timeout_s:g} s "
                "(is the arm powered and the CAN cable on the arm's port?)",
            )
        self._enabled = all(piper.GetArmEnableStatus())
        self._estopped = piper.GetArmStatus().arm_status.arm_status == ARM_STATUS_ESTOP

    def close(self) -> None:
        """Stop using the arm. The SDK's CAN port stays open for this process (see ``_OPEN_PORTS``)."""
        self._enabled = False
        self._piper = None

    def reconnect(self) -> None:
        """After a fault: keep the SDK's port when feedback flows again (cable back, bus-off
        recovered by the kernel's ``restart-ms``), else reopen it. The arm comes back disabled."""
        if self._piper is None:
            self.connect()
            return
        if self._wait_for_feedback():
            self._enabled = False  # enable() again (arming) re-sends the mode frames
            return
        self._piper = None
        self._reopen_port_next_time()
        self.connect()

    def _wait_for_feedback(self) -> bool:
        deadline = self._clock() + self.config.connect_timeout_s
        while self._clock() < deadline:
            if self._feedback_age_s() <= self.config.feedback_timeout_s:
                return True
            time.sleep(0.005)
        return False

    def _reopen_port_next_time(self) -> None:
        """Drop the process's port for this CAN name (a dead adapter): the next connect opens a new bus."""
        piper = _OPEN_PORTS.pop(self.config.can_name, None)
        if piper is not None:
            with contextlib.suppress(Exception):  # closing a dead bus must not raise
                piper.DisconnectPort()

    def _sdk(self, action: str):
        if self._piper is None:
            raise NotConnectedError(self.name, f"cannot {action}: not connected (call connect() first)")
        return self._piper

    # --- modes ------------------------------------------------------------------------------------

    def enable(self) -> None:
        """Resume from an e-stop, enable all motors (``EnablePiper`` loop), CAN joint mode, gripper."""
        piper = self._sdk("enable")
        if self._estopped:
            piper.EmergencyStop(_RESUME)
        deadline = self._clock() + self.config.enable_timeout_s
        while not piper.EnablePiper():
            if self._clock() > deadline:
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
        piper = self._sdk("disable")
        piper.GripperCtrl(0, 0, _GRIPPER_DISABLE, 0)
        deadline = self._clock() + self.config.enable_timeout_s
        while piper.DisablePiper():
            if self._clock() > deadline:
                break  # reported below through the state; disabling must never hang the caller
            time.sleep(0.01)
        self._enabled = False

    def emergency_stop(self) -> None:
        """``MotionCtrl_1`` quick stop (0x150); latched here until ``enable()``."""
        piper = self._sdk("emergency-stop")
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
