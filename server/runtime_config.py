"""Configuration and errors of the live station runtime (moved from ``server/runtime.py``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from controller.config_loader import require
from controller.reflex import ReflexConfig
from controller.sim.operators import OperatorConfig
from controller.station_config import StationConfig
from controller.tactile import TactileConfig


class RuntimeConflict(RuntimeError):
    """The request does not fit the station's current state (HTTP 409); the message says why."""


class OnStop(StrEnum):
    SAVE = "save"
    DISCARD = "discard"


@dataclass(frozen=True, slots=True)
class RuntimeConfig:
    """How the server runs the station.

    ``data_dir`` holds the dataset (``datasets/<dataset_name>``), the index (``index.sqlite``) and the
    user file; ``on_stop`` decides what happens to an episode still recording when the server stops;
    ``teleop_hz`` is the operator/teleop/recording rate (the dataset fps); ``sim_rate`` scales
    simulated against wall time (1.0 = real time).
    """

    data_dir: Path = Path("station-data")
    station: StationConfig = field(default_factory=StationConfig)
    reflex: ReflexConfig = field(default_factory=ReflexConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    dataset_name: str = "station"
    on_stop: OnStop = OnStop.SAVE
    teleop_hz: int = 30
    sim_rate: float = 1.0
    settle_after_s: float = 0.6
    """Scripted runs: wait this long after the operator finishes before auto-saving (cup lands)."""
    index_url: str | None = None
    """Episode index URL (default ``sqlite:///<data_dir>/index.sqlite``)."""

    def validate(self) -> None:
        require(1 <= self.teleop_hz <= 120, "teleop_hz", "must be 1..120 Hz")
        require(0.1 <= self.sim_rate <= 4.0, "sim_rate", "must be 0.1..4")
        require(
            bool(self.dataset_name.strip()) and "/" not in self.dataset_name,
            "dataset_name",
            "must be a non-empty name without '/'",
        )
        require(self.settle_after_s >= 0, "settle_after_s", "must be >= 0")


@dataclass(frozen=True, slots=True)
class RecordingInfo:
    episode_index: int
    task: str
    mode: str
    started_wall_s: float
    frames: int
    refused: int
    skipped: int
    """Frames not offered because a camera had no frame yet."""
