"""SO101 leader arm on a Feetech STS3215 bus (torque off, one sync-read per reading)."""

from controller.hardware.so101_leader.calibration import (
    LeaderCalibration,
    MotorCalibration,
    calibrate_leader,
)
from controller.hardware.so101_leader.config import SO101LeaderConfig
from controller.hardware.so101_leader.leader import SO101Leader

__all__ = ["LeaderCalibration", "MotorCalibration", "SO101Leader", "SO101LeaderConfig", "calibrate_leader"]
