"""A fake Piper arm firmware on python-can's in-process ``virtual`` bus (hardware.md §2.7).

It decodes the command frames ``piper_sdk`` really sends — 0x150 quick stop / resume, 0x151 mode
and speed, 0x155–0x157 joint targets (big-endian int32 pairs, 0.001°), 0x159 gripper (int32
0.001 mm, uint16 0.001 N·m, code), 0x471 motor enable — moves its joints towards the targets at
the commanded speed share, and answers at ``feedback_hz`` with 0x2A1 status, 0x2A5–0x2A7 joints,
0x2A8 gripper and (every fifth cycle) 0x261–0x266 low-speed info carrying the driver-enable bit.
``silent`` stops all feedback (an unplugged cable as the SDK sees it).

CAN faults (``adapter_faults=True``: the host's buses on this channel get a faulty adapter,
``fakes.can_bus``): ``bus_off``
sends the SocketCAN bus-off error frame, goes silent, fails the host's sends and sets ``bus.state``
ERROR; ``error_passive`` sends the controller error frame with the tx-passive bit and sets PASSIVE;
``refuse_sends`` fails the host's sends alone; ``error_frames`` sends bus-error frames;
``recover`` is the kernel's restart (the "restarted" error frame) with feedback back.
"""

from __future__ import annotations

import contextlib
import struct
import threading
import time

import can

from controller.hardware.fakes.can_bus import ChannelFaults, adapter_faults

JOINT_MAX_SPEED_MDEG_S = 180_000.0
"""Joint speed at ``speed_pct = 100`` (180°/s; the order of the Piper's rated joint speeds)."""
GRIPPER_SPEED_UM_S = 100_000.0


_adapter_faults = adapter_faults


class FakePiperFirmware:
    def __init__(self, channel: str, feedback_hz: float = 200.0,
                 initial_joints_mdeg: tuple[int, ...] = (0, 90_000, -85_000, 0, 0, 0),
                 adapter_faults: bool = False) -> None:
        self.channel = channel
        self.period_s = 1.0 / feedback_hz
        self.lock = threading.Lock()
        self.joints = [float(v) for v in initial_joints_mdeg]
        self.joint_targets = list(self.joints)
        self.gripper_um = 70_000.0
        self.gripper_target_um = 70_000.0
        self.gripper_effort_mnm = 0
        self.gripper_enabled = False
        self.enabled = False
        self.estop = False
        self.speed_pct = 0
        self.ctrl_mode = 0
        self.silent = False
        self.received: dict[int, int] = {}
        self.gripper_commands: list[tuple[int, int, int]] = []
        self.cycles_sent = 0
        """Feedback cycles actually sent (a loaded host may not keep ``feedback_hz``)."""
        self.object_width_um: float | None = None
        """A rigid object between the fingers: the gripper stops at this width and reports effort."""
        self._bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._fault_context = contextlib.ExitStack()
        self._faults: ChannelFaults | None = None
        if adapter_faults:
            self._faults = self._fault_context.enter_context(_adapter_faults(channel, self._bus))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-piper", daemon=True)
        self._thread.start()

    # --- CAN faults (linux/can/error.h classes; data[1] controller detail, data[6..7] counters) -----

    def send_error_frame(self, error_class: int, controller: int = 0, tx_errors: int = 0,
                         rx_errors: int = 0) -> None:
        data = bytes((0, controller, 0, 0, 0, 0, min(tx_errors, 255), min(rx_errors, 255)))
        self._bus.send(can.Message(arbitration_id=error_class, data=data, is_error_frame=True,
                                   is_extended_id=False))

    @property
    def adapter(self) -> ChannelFaults:
        if self._faults is None:
            raise RuntimeError("construct the firmware with adapter_faults=True to inject adapter faults")
        return self._faults

    def bus_off(self) -> None:
        with self.lock:
            self.silent = True
        self.adapter.tx_fails, self.adapter.state = True, can.BusState.ERROR
        self.send_error_frame(0x040, tx_errors=255)

    def error_passive(self) -> None:
        self.adapter.state = can.BusState.PASSIVE
        self.send_error_frame(0x004, controller=0x20, tx_errors=128)

    def refuse_sends(self, refuse: bool = True) -> None:
        self.adapter.tx_fails = refuse

    def error_frames(self, count: int) -> None:
        for _ in range(count):
            self.send_error_frame(0x080 | 0x008)  # bus error, protocol violation

    def recover(self) -> None:
        self.adapter.tx_fails, self.adapter.state = False, can.BusState.ACTIVE
        self.send_error_frame(0x100)
        with self.lock:
            self.silent = False

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self._bus.shutdown()
        self._fault_context.close()

    def __enter__(self) -> FakePiperFirmware:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- commands -----------------------------------------------------------------------------------

    def _handle(self, msg: can.Message) -> None:
        data = bytes(msg.data)
        cid = msg.arbitration_id
        self.received[cid] = self.received.get(cid, 0) + 1
        if cid == 0x150:
            if data[0] == 0x01:
                self.estop = True
                self.joint_targets = list(self.joints)
            elif data[0] == 0x02:
                self.estop = False
        elif cid == 0x151:
            self.ctrl_mode, self.speed_pct = data[0], data[2]
        elif cid in (0x155, 0x156, 0x157):
            a, b = struct.unpack(">ii", data[:8])
            i = (cid - 0x155) * 2
            if self.enabled and not self.estop:
                self.joint_targets[i], self.joint_targets[i + 1] = float(a), float(b)
        elif cid == 0x159:
            angle, effort, code = struct.unpack(">iHB", data[:7])
            self.gripper_commands.append((angle, effort, code))
            self.gripper_enabled = code in (0x01, 0x03)
            if self.gripper_enabled and not self.estop:
                self.gripper_target_um = float(angle)
                self.gripper_effort_mnm = effort
        elif cid == 0x471:
            motor, flag = data[0], data[1]
            if motor in (7, 0xFF):
                self.enabled = flag == 0x02

    # --- the arm ------------------------------------------------------------------------------------

    def _move(self, dt_s: float) -> None:
        if self.enabled and not self.estop:
            step = JOINT_MAX_SPEED_MDEG_S * self.speed_pct / 100.0 * dt_s
            for i, target in enumerate(self.joint_targets):
                delta = target - self.joints[i]
                self.joints[i] += max(-step, min(step, delta))
        if self.gripper_enabled and not self.estop:
            delta = self.gripper_target_um - self.gripper_um
            g_step = GRIPPER_SPEED_UM_S * dt_s
            self.gripper_um += max(-g_step, min(g_step, delta))
            if self.object_width_um is not None and self.gripper_um < self.object_width_um:
                self.gripper_um = self.object_width_um

    def _feedback(self, cycle: int) -> list[can.Message]:
        j = [round(v) for v in self.joints]
        status = bytes((self.ctrl_mode, 0x01 if self.estop else 0x00, 0x01, 0, 0, 0, 0, 0))
        squeezing = self.object_width_um is not None and self.gripper_target_um < self.gripper_um + 1
        effort = self.gripper_effort_mnm if squeezing else 0
        frames = [
            (0x2A1, status),
            (0x2A5, struct.pack(">ii", j[0], j[1])),
            (0x2A6, struct.pack(">ii", j[2], j[3])),
            (0x2A7, struct.pack(">ii", j[4], j[5])),
            (0x2A8, struct.pack(">ihB", round(self.gripper_um), effort, 0x40 if self.gripper_enabled else 0)
             + b"\x00"),
        ]
        if cycle % 5 == 0:
            foc = 0x40 if self.enabled else 0x00
            for motor in range(6):
                frames.append((0x261 + motor, struct.pack(">HhbBH", 240, 30, 30, foc, 0)))
        return [can.Message(arbitration_id=cid, data=d, is_extended_id=False) for cid, d in frames]

    def _run(self) -> None:
        next_t = time.monotonic()
        cycle = 0
        while not self._stop.is_set():
            while True:
                msg = self._bus.recv(timeout=0)
                if msg is None:
                    break
                with self.lock:
                    self._handle(msg)
            with self.lock:
                self._move(self.period_s)
                frames = [] if self.silent else self._feedback(cycle)
            for frame in frames:
                self._bus.send(frame)
            if frames:
                self.cycles_sent += 1
            cycle += 1
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay < -0.1:
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))
