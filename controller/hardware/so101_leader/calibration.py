"""SO101 leader calibration: half-turn homing and recorded ranges, saved per device (hardware.md §1.4).

Steps (lerobot's ``set_half_turn_homings`` + ``record_ranges_of_motion``): with the torque off and
the arm held in the middle of its range, reset each servo's ``Homing_Offset`` to 0, read the raw
position and write ``Homing_Offset = raw − 2047`` so the middle pose reads 2047; then the operator
sweeps every joint while sync-reads keep each joint's min and max (``wrist_roll`` gets a full turn).
The result is written into the servos (offset, position limits) and saved as JSON. Normalization:
arm joints in radians about the middle of the recorded range (lerobot's DEGREES mode, in rad),
the gripper 0–100 % over its range (RANGE_0_100).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from controller.hardware.feetech.bus import FeetechBus
from controller.hardware.feetech.protocol import TICKS_PER_REV

HALF_TURN_TICKS = 2047
_RAD_PER_TICK = 2.0 * math.pi / (TICKS_PER_REV - 1)  # lerobot divides by 4095 (``360 / 4095``)


class CalibrationFileError(ValueError):
    """A calibration file is missing, unreadable or does not match the configured servos."""


@dataclass(frozen=True, slots=True)
class MotorCalibration:
    id: int
    drive_mode: int
    homing_offset: int
    range_min: int
    range_max: int


@dataclass(frozen=True, slots=True)
class LeaderCalibration:
    """Per joint name (``shoulder_pan`` … ``gripper``) one ``MotorCalibration``."""

    motors: dict[str, MotorCalibration]

    def joint_rad(self, joint: str, ticks: int) -> float:
        m = self.motors[joint]
        value = (ticks - 0.5 * (m.range_min + m.range_max)) * _RAD_PER_TICK
        return -value if m.drive_mode else value

    def gripper_pct(self, ticks: int) -> float:
        m = self.motors["gripper"]
        clamped = min(max(ticks, m.range_min), m.range_max)
        pct = (clamped - m.range_min) / (m.range_max - m.range_min) * 100.0
        return 100.0 - pct if m.drive_mode else pct

    def save(self, path: Path) -> None:
        """Atomic write (temp file + rename): a crash never leaves half a calibration."""
        path.parent.mkdir(parents=True, exist_ok=True)
        data = {name: asdict(m) for name, m in self.motors.items()}
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=2)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path, joints: tuple[str, ...], ids: tuple[int, ...]) -> LeaderCalibration:
        if not path.exists():
            raise CalibrationFileError(
                f"no leader calibration at {path}; run `reflex-station calibrate leader`"
            )
        try:
            raw = json.loads(path.read_text())
            motors = {name: MotorCalibration(**raw[name]) for name in joints}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CalibrationFileError(f"calibration {path} is unreadable: {exc}") from exc
        for name, sid in zip(joints, ids, strict=True):
            m = motors[name]
            if m.id != sid:
                raise CalibrationFileError(f"calibration {path}: {name} has id {m.id}, configured {sid}")
            if not 0 <= m.range_min < m.range_max <= TICKS_PER_REV - 1:
                raise CalibrationFileError(f"calibration {path}: {name} range {m.range_min}..{m.range_max}")
        return cls(motors)


def calibrate_leader(
    bus: FeetechBus,
    joints: tuple[str, ...],
    ids: tuple[int, ...],
    *,
    wait_middle: Callable[[], None],
    sweep_s: float,
    on_sample: Callable[[dict[str, int]], None] | None = None,
    full_turn: tuple[str, ...] = ("wrist_roll",),
    sleep: Callable[[float], None] = time.sleep,
) -> LeaderCalibration:
    """Run the two steps on a connected bus. ``wait_middle()`` returns once the operator holds the
    arm mid-range; then joints are swept for ``sweep_s`` (``on_sample`` sees each reading)."""
    for sid in ids:
        bus.write(sid, "Torque_Enable", 0)
        bus.write(sid, "Lock", 0)  # EEPROM writes need torque off and Lock = 0
        bus.write(sid, "Operating_Mode", 0)
    wait_middle()
    offsets: dict[int, int] = {}
    for sid in ids:
        bus.write(sid, "Homing_Offset", 0)
        bus.write(sid, "Min_Position_Limit", 0)
        bus.write(sid, "Max_Position_Limit", TICKS_PER_REV - 1)
    raw = bus.sync_read("Present_Position", ids)
    for sid in ids:
        offsets[sid] = raw[sid] - HALF_TURN_TICKS
        bus.write(sid, "Homing_Offset", offsets[sid])
    lo = {sid: HALF_TURN_TICKS for sid in ids}
    hi = dict(lo)
    end = time.monotonic() + sweep_s
    while time.monotonic() < end:
        now = bus.sync_read("Present_Position", ids)
        for sid, value in now.items():
            lo[sid], hi[sid] = min(lo[sid], value), max(hi[sid], value)
        if on_sample is not None:
            on_sample({name: now[sid] for name, sid in zip(joints, ids, strict=True)})
        sleep(0.01)
    motors: dict[str, MotorCalibration] = {}
    for name, sid in zip(joints, ids, strict=True):
        rmin, rmax = (0, TICKS_PER_REV - 1) if name in full_turn else (lo[sid], hi[sid])
        if rmax <= rmin:
            raise CalibrationFileError(f"{name} (id {sid}) did not move during the sweep; sweep every joint")
        motors[name] = MotorCalibration(sid, 0, offsets[sid], rmin, rmax)
        bus.write(sid, "Min_Position_Limit", rmin)
        bus.write(sid, "Max_Position_Limit", rmax)
    return LeaderCalibration(motors)
