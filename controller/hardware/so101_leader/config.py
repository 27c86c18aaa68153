"""Configuration of the SO101 leader (hardware.md §1.3)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from controller.config_loader import require
from controller.hardware.feetech.config import FeetechBusConfig

SO101_MOTOR_IDS: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
"""shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll, gripper (lerobot so_leader)."""


@dataclass(frozen=True, slots=True)
class SO101LeaderConfig:
    """``device_id`` names this leader's calibration file
    (``<calibration_dir>/so101_leader/<device_id>.json``, lerobot's per-device layout)."""

    bus: FeetechBusConfig = field(default_factory=FeetechBusConfig)
    motor_ids: tuple[int, ...] = SO101_MOTOR_IDS
    device_id: str = "leader"
    calibration_dir: str = "~/.cache/reflex-station/calibration"

    def validate(self) -> None:
        require(len(self.motor_ids) == 6, "motor_ids", "needs 6 ids (5 arm joints and the gripper)")
        require(len(set(self.motor_ids)) == 6, "motor_ids", "ids must be distinct")
        require(all(0 <= i <= 252 for i in self.motor_ids), "motor_ids", "ids must be 0..252")
        require(bool(self.device_id.strip()) and "/" not in self.device_id, "device_id",
                "must be a non-empty name without '/'")

    @property
    def calibration_path(self) -> Path:
        return Path(self.calibration_dir).expanduser() / "so101_leader" / f"{self.device_id}.json"
