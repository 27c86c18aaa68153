"""Named random streams of one simulated episode, so that comparisons pair by seed.

Every random draw of an episode comes from a generator ``numpy.random.default_rng([seed, tag, ...])``
with a fixed tag per *purpose*. The streams that make up the **scene** — where the cup stands, which
cup of the batch it is, how this episode's gels respond, the stick push, and the operator's hand
path — take only the episode seed: the same seed gives the same scene in reflex mode, manual mode
and under any policy (``docs/simulation.md``, "Seeds"). Streams whose consumption depends on what
happens (the human's button noise, stick–slip draws, gripper and stream noise) have their own tags,
so drawing more or fewer numbers from them never shifts the scene.

Usage (the deployment runner does the same)::

    scenario = sample_scenario(seed, object_name, disturbance)  # cup, gel, push: SCENE/CUP/GEL/PUSH
    path_rng = episode_rng(seed, Stream.OPERATOR_PATH)           # the hand's path and timing
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Stream(IntEnum):
    """Tags of the episode's random streams (the numbers are fixed: changing one changes episodes)."""

    SCENE = 0x5CE7
    """Cup placement on the table."""
    CUP = 0xC0B
    """This episode's cup out of the batch (stiffness, diameter, friction, mass)."""
    GEL = 0x6E1
    """This episode's gel response (gain, drift) per sensor."""
    DISTURBANCE = 0xD157
    """The stick push (Experiment 3)."""
    OPERATOR_PATH = 0x0FE7
    """The scripted hand: phase durations, aim, heights, pitch, tremor."""
    OPERATOR_NOISE = 0x4B1D
    """The manual-mode human: reaction and decision times, reading and judging errors."""
    WORLD = 0xA11
    """Stick–slip draws and the tip-over heading."""
    GRIPPER = 0x6219
    """Gripper feedback noise and this gripper's calibration offset."""
    FRAMES = 0x57A
    """Per-stream latency jitter and dropped frames (one sub-stream per image stream)."""


def episode_rng(seed: int, stream: Stream, *sub: int) -> np.random.Generator:
    """The generator of ``stream`` for episode ``seed`` (``sub`` splits it further, e.g. per device)."""
    if seed < 0:
        raise ValueError("seed must be >= 0")
    return np.random.default_rng([seed, int(stream), *sub])
