"""A fake Piper arm firmware on python-can's in-process ``virtual`` bus (hardware.md §2.7).

It decodes the command frames ``piper_sdk`` really sends — 0x150 quick stop / resume, 0x151 mode
and speed, 0x155–0x157 joint targets (big-endian int32 pairs, 0.001°), 0x159 gripper (int32
0.001 mm, uint16 0.001 N·m, code), 0x471 motor enable — moves its joints towards the targets at
the commanded speed share, and answers at ``feedback_hz`` with 0x2A1 status, 0x2A5–0x2A7 joints,
0x2A8 gripper and (every fifth cycle) 0x261–0x266 low-speed info carrying the driver-enable bit.
``silent`` stops all feedback (an unplugged cable or bus-off as the SDK sees it).
"""

from __future__ import annotations

import struct
import threading
import time

import can

JOINT_MAX_SPEED_MDEG_S = 180_000.0
"""Joint speed at ``speed_pct = 100`` (180°/s; the order of the Piper's rated joint speeds)."""
GRIPPER_SPEED_UM_S = 100_000.0


class FakePiperFirmware:
    def __init__(self, channel: str, feedback_hz: float = 200.0,
                 initial_joints_mdeg: tuple[int, ...] = (0, 90_000, -85_000, 0, 0, 0)) -> None:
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
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-piper", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self._bus.shutdown()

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
