"""The SO101 leader (``LeaderArm``): torque off, one 6-servo sync-read per ``read_state``."""

from __future__ import annotations

import time
from collections.abc import Callable

from controller.hardware.feetech.bus import FeetechBus
from controller.hardware.interfaces import SO101_ARM_JOINT_NAMES, DeviceError, LeaderState, NotConnectedError
from controller.hardware.so101_leader.calibration import CalibrationFileError, LeaderCalibration
from controller.hardware.so101_leader.config import SO101LeaderConfig

JOINTS: tuple[str, ...] = (*SO101_ARM_JOINT_NAMES, "gripper")


class SO101Leader:
    def __init__(
        self,
        config: SO101LeaderConfig,
        name: str = "leader",
        clock: Callable[[], float] = time.monotonic,
        calibration: LeaderCalibration | None = None,
    ) -> None:
        config.validate()
        self.config = config
        self.name = name
        self.bus = FeetechBus(config.bus, name)
        self._clock = clock
        self.calibration = calibration
        self._connected = False

    @property
    def connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Open the port, ping every servo (model check), load the calibration, torque off."""
        if self.calibration is None:
            try:
                self.calibration = LeaderCalibration.load(
                    self.config.calibration_path, JOINTS, self.config.motor_ids
                )
            except CalibrationFileError as exc:
                raise DeviceError(self.name, str(exc)) from exc
        self.bus.connect()
        try:
            for sid in self.config.motor_ids:
                model = self.bus.ping(sid)
                if model != 777:
                    raise DeviceError(self.name, f"servo {sid} is model {model}, expected STS3215 (777)")
            for name, sid in zip(JOINTS, self.config.motor_ids, strict=True):
                # lerobot's is_calibrated: the file must match what the servos hold (a swapped or
                # re-flashed servo reads differently and would map to the wrong angles).
                offset = self.bus.read(sid, "Homing_Offset")
                expected = self.calibration.motors[name].homing_offset
                if offset != expected:
                    raise DeviceError(
                        self.name,
                        f"servo {sid} ({name}) has homing offset {offset}, the calibration file "
                        f"{self.config.calibration_path} says {expected}; "
                        "run `reflex-station calibrate leader`",
                    )
            for sid in self.config.motor_ids:
                self.bus.write(sid, "Torque_Enable", 0)  # the operator back-drives the leader
                self.bus.write(sid, "Lock", 0)
        except DeviceError:
            self.bus.close()
            raise
        self._connected = True

    def close(self) -> None:
        self._connected = False
        self.bus.close()

    def read_state(self) -> LeaderState:
        if not self._connected or self.calibration is None:
            raise NotConnectedError(self.name, "cannot read the state: not connected (call connect() first)")
        ticks = self.bus.sync_read("Present_Position", self.config.motor_ids)  # ServoBusError on faults
        t = self._clock()
        cal = self.calibration
        ids = self.config.motor_ids
        joints = tuple(cal.joint_rad(name, ticks[sid]) for name, sid in zip(JOINTS[:5], ids[:5], strict=True))
        return LeaderState(joints, cal.gripper_pct(ticks[ids[5]]), t)
