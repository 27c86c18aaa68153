"""Delivery timing of the simulated image streams: latency jitter and dropped frames."""

from __future__ import annotations

from dataclasses import dataclass

from controller.config_loader import require


@dataclass(frozen=True, slots=True)
class StreamTiming:
    """Non-ideal delivery of a UVC-style stream on a busy host (docs/simulation.md, "Streams").

    Each frame arrives ``latency_s`` plus an exponential extra delay of mean ``jitter_mean_s`` after
    exposure (never before the previous frame: USB delivers in order); with ``drop_probability`` a
    frame is lost (its sequence number is skipped, as a real camera's frame counter shows a drop).
    """

    jitter_mean_s: float = 0.003
    drop_probability: float = 0.002

    def validate(self) -> None:
        require(0.0 <= self.jitter_mean_s <= 0.1, "jitter_mean_s", "must be in [0, 0.1] s")
        require(0.0 <= self.drop_probability < 0.5, "drop_probability", "must be in [0, 0.5)")


IDEAL_TIMING = StreamTiming(0.0, 0.0)
