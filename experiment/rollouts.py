"""Tactile-regime figures and the teacher band read from recorded LeRobot datasets.

Reads ``tactile.fn_min``, ``timestamp``, ``reflex.state`` and the follower gripper opening
(``observation.state``'s ``gripper_mm``) of each episode through ``storage.reader``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from experiment.metrics import (
    PAPER_BAND,
    STABLE_HOLD_STATES,
    EpisodeRegime,
    TeacherBand,
    band_mean_sd,
    band_p10_p90,
    episode_regime,
    stable_hold_values,
)
from storage.features import JOINT_NAMES, REFLEX_STATE_KEY
from storage.reader import DatasetReader

FN_MIN_KEY = "tactile.fn_min"
GRIPPER_INDEX = JOINT_NAMES.index("gripper_mm")


class RolloutDataError(ValueError):
    """A dataset lacks what the metrics need."""


def _require(frames: dict[str, np.ndarray], key: str, where: str) -> np.ndarray:
    if key not in frames:
        raise RolloutDataError(f"{where} has no {key!r} feature")
    return frames[key]


def regime_of_episode(reader: DatasetReader, episode: int, band: TeacherBand = PAPER_BAND,
                      **kwargs: float) -> EpisodeRegime:
    frames = reader.frames(episode)
    where = f"episode {episode} of {reader.root}"
    fn = _require(frames, FN_MIN_KEY, where)
    state = _require(frames, "observation.state", where)
    return episode_regime(fn, _require(frames, "timestamp", where), band,
                          gripper_mm=state[:, GRIPPER_INDEX], **kwargs)


def stable_hold_fn_min(reader: DatasetReader, episodes: Iterable[int]) -> np.ndarray:
    """F_n,min over the stable-hold frames of the given (stable-labelled reflex) episodes."""
    chunks = []
    for episode in episodes:
        frames = reader.frames(episode)
        where = f"episode {episode} of {reader.root}"
        states = reader.decode_enum(REFLEX_STATE_KEY, _require(frames, REFLEX_STATE_KEY, where))
        chunks.append(stable_hold_values(_require(frames, FN_MIN_KEY, where), states))
    return np.concatenate(chunks) if chunks else np.empty(0)


def measured_band(reader: DatasetReader, stable_episodes: Iterable[int],
                  variant: str = "mean_sd") -> TeacherBand:
    """The teacher band from a reflex dataset's stable episodes; the paper's default without data."""
    if variant not in ("mean_sd", "p10_p90"):
        raise ValueError(f"band variant must be 'mean_sd' or 'p10_p90', got {variant!r}")
    values = stable_hold_fn_min(reader, list(stable_episodes))
    if np.isfinite(values).sum() < 2:
        return PAPER_BAND
    source = f"measured on {Path(reader.root).name}"
    return band_mean_sd(values, source) if variant == "mean_sd" else band_p10_p90(values, source)


def hold_opening_mm(reader: DatasetReader, episodes: Iterable[int]) -> float | None:
    """Median follower gripper opening over the stable-hold frames of the given episodes (the opening
    a reflex-data policy learns to predict while holding; the arbiter's thresholds sit above it)."""
    values: list[float] = []
    for episode in episodes:
        frames = reader.frames(episode)
        where = f"episode {episode} of {reader.root}"
        states = reader.decode_enum(REFLEX_STATE_KEY, _require(frames, REFLEX_STATE_KEY, where))
        grip = _require(frames, "observation.state", where)[:, GRIPPER_INDEX]
        values += [float(g) for g, st in zip(grip, states, strict=True) if st in STABLE_HOLD_STATES]
    return float(np.median(values)) if values else None
