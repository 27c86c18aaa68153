"""Episode conditions: which cup, where it stands, where it goes, and the optional disturbance.

``sample_scenario`` draws one episode's conditions from a seed, following the paper's evaluation
conditions (Setup, "Evaluation conditions"): nominal workspace with randomized cup placement (ID),
the unseen paper cup (OOD) and a randomized lateral stick disturbance once place begins
(Experiment 3: "Once the cup is stably lifted and place begins, a second person applies a lateral
stick disturbance").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.config_loader import require
from controller.sim.cup import CupModel, cup_by_name


@dataclass(frozen=True, slots=True)
class WorkspaceConfig:
    """Nominal workspace (base frame, metres; the table top is z = 0, the arm stands on it)."""

    pick_x_m: float = 0.30
    pick_y_m: float = -0.08
    place_x_m: float = 0.30
    place_y_m: float = 0.10
    placement_jitter_m: float = 0.02
    """Cup placement is uniform within ± this of the nominal pick spot (each axis)."""
    place_tolerance_m: float = 0.03
    """A cup set down farther than this from the place target did not complete the placement."""

    def validate(self) -> None:
        require(
            0.15 <= math.hypot(self.pick_x_m, self.pick_y_m) <= 0.45,
            "pick_x_m",
            "pick spot must be 0.15–0.45 m from the base",
        )
        require(
            0.15 <= math.hypot(self.place_x_m, self.place_y_m) <= 0.45,
            "place_x_m",
            "place spot must be 0.15–0.45 m from the base",
        )
        require(0 <= self.placement_jitter_m <= 0.05, "placement_jitter_m", "must be in [0, 0.05] m")
        require(self.place_tolerance_m > 0, "place_tolerance_m", "must be > 0")


@dataclass(frozen=True, slots=True)
class DisturbanceConfig:
    """Ranges of the lateral stick push (uniform draws).

    A hand-held stick taps the cup sideways: a half-sine force pulse of ``peak_n`` for
    ``duration_s``, horizontal, at a random azimuth, pressing the wall at a height near the grasp
    line. Peak forces of 0.1–0.4 N and 0.15–0.4 s are a light tap to a firm shove of a cup that
    weighs 34 mN: enough to move it in a sub-newton grasp, not enough to knock a rigid object out.
    """

    delay_s: tuple[float, float] = (0.2, 0.8)
    """Delay after place begins."""
    peak_n: tuple[float, float] = (0.1, 0.4)
    duration_s: tuple[float, float] = (0.15, 0.4)
    height_offset_m: tuple[float, float] = (-0.015, 0.005)
    """Where the stick meets the wall, relative to the grasp line (negative: below it)."""

    def validate(self) -> None:
        for name in ("delay_s", "peak_n", "duration_s", "height_offset_m"):
            lo, hi = getattr(self, name)
            require(lo <= hi, name, "needs low <= high")
        require(self.delay_s[0] >= 0, "delay_s", "must be >= 0")
        require(self.peak_n[0] > 0, "peak_n", "must be > 0")
        require(self.duration_s[0] > 0, "duration_s", "must be > 0")


@dataclass(frozen=True, slots=True)
class Disturbance:
    """One drawn push."""

    delay_s: float
    peak_n: float
    duration_s: float
    azimuth_rad: float
    height_offset_m: float

    def force_n(self, t_since_start_s: float) -> float:
        if t_since_start_s < 0.0 or t_since_start_s > self.duration_s:
            return 0.0
        return self.peak_n * math.sin(math.pi * t_since_start_s / self.duration_s)


@dataclass(frozen=True, slots=True)
class Scenario:
    """Everything that differs between episodes apart from the operator."""

    seed: int
    cup: CupModel
    cup_x_m: float
    cup_y_m: float
    place_x_m: float
    place_y_m: float
    disturbance: Disturbance | None


def sample_scenario(
    seed: int,
    object_name: str = "plastic_cup",
    disturbance: bool = False,
    workspace: WorkspaceConfig | None = None,
    disturbance_config: DisturbanceConfig | None = None,
) -> Scenario:
    """Draw one episode's conditions; the same arguments always give the same scenario."""
    workspace = workspace or WorkspaceConfig()
    workspace.validate()
    cup = cup_by_name(object_name)
    rng = np.random.default_rng([seed, 0x5CE7])
    j = workspace.placement_jitter_m
    cup_x = workspace.pick_x_m + float(rng.uniform(-j, j))
    cup_y = workspace.pick_y_m + float(rng.uniform(-j, j))
    push = None
    if disturbance:
        cfg = disturbance_config or DisturbanceConfig()
        cfg.validate()
        push = Disturbance(
            delay_s=float(rng.uniform(*cfg.delay_s)),
            peak_n=float(rng.uniform(*cfg.peak_n)),
            duration_s=float(rng.uniform(*cfg.duration_s)),
            azimuth_rad=float(rng.uniform(-math.pi, math.pi)),
            height_offset_m=float(rng.uniform(*cfg.height_offset_m)),
        )
    return Scenario(
        seed=seed,
        cup=cup,
        cup_x_m=cup_x,
        cup_y_m=cup_y,
        place_x_m=workspace.place_x_m,
        place_y_m=workspace.place_y_m,
        disturbance=push,
    )
