"""Episode conditions: which cup, where it stands, where it goes, and the optional disturbance.

``sample_scenario`` draws one episode's conditions from a seed, following the paper's evaluation
conditions (Setup, "Evaluation conditions"): nominal workspace with randomized cup placement (ID),
the unseen paper cup (OOD) and a randomized lateral stick disturbance once place begins
(Experiment 3: "Once the cup is stably lifted and place begins, a second person applies a lateral
stick disturbance"). Each episode also draws its own cup out of the batch (``CupVariation``) and its
own gel response (``GelVariation``). Every part comes from its own seeded stream
(``controller.sim.seeds``) that does not depend on the control mode, so a seed is one scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from controller.config_loader import require
from controller.sim.cup import CupModel, cup_by_name
from controller.sim.seeds import Stream, episode_rng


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
class CupVariation:
    """Cup-to-cup scatter of one batch (uniform draws; docs/simulation.md gives the reasoning).

    The wall thickness sets both the mass (∝ t) and the ring stiffness (∝ t³, thin-ring bending), so
    one thickness factor drives both; the diameter scatters with the thermoforming shrinkage and the
    gel friction with the surface state of cup and gel coat.
    """

    thickness_rel: float = 0.05
    """± relative wall thickness (mass × (1 ± 5 %), stiffness × (1 ± 5 %)³)."""
    diameter_m: float = 0.0003
    """± change of both diameters."""
    friction_rel: float = 0.15
    """± relative scale of μs and μk together."""

    def validate(self) -> None:
        require(0.0 <= self.thickness_rel < 0.5, "thickness_rel", "must be in [0, 0.5)")
        require(0.0 <= self.diameter_m <= 0.003, "diameter_m", "must be in [0, 3 mm]")
        require(0.0 <= self.friction_rel < 0.5, "friction_rel", "must be in [0, 0.5)")

    def draw(self, cup: CupModel, seed: int) -> CupModel:
        rng = episode_rng(seed, Stream.CUP)
        t = 1.0 + float(rng.uniform(-self.thickness_rel, self.thickness_rel))
        dd = float(rng.uniform(-self.diameter_m, self.diameter_m))
        f = 1.0 + float(rng.uniform(-self.friction_rel, self.friction_rel))
        return replace(
            cup,
            mass_kg=cup.mass_kg * t,
            wall_thickness_m=cup.wall_thickness_m * t,
            stiffness_n_per_m=cup.stiffness_n_per_m * t**3,
            top_diameter_m=min(cup.top_diameter_m + dd, 0.0699),
            bottom_diameter_m=cup.bottom_diameter_m + dd,
            mu_static=cup.mu_static * f,
            mu_kinetic=cup.mu_kinetic * f,
        )


@dataclass(frozen=True, slots=True)
class GelState:
    """One sensor's gel response in this episode: the image shows ``gain(t)`` × the true force."""

    gain: float = 1.0
    drift_per_s: float = 0.0
    """Relative gain change per second of episode time (LED warm-up, gel creep)."""

    def gain_at(self, t_s: float) -> float:
        return max(0.0, self.gain * (1.0 + self.drift_per_s * t_s))


@dataclass(frozen=True, slots=True)
class GelVariation:
    """Per-episode scatter of the two gels' optical response (uniform draws, per sensor)."""

    gain_rel: float = 0.05
    """± relative indentation-to-image gain (gel and coat ageing, LED intensity between sessions)."""
    drift_per_min: float = 0.02
    """± relative gain drift per minute within an episode."""

    def validate(self) -> None:
        require(0.0 <= self.gain_rel < 0.5, "gain_rel", "must be in [0, 0.5)")
        require(0.0 <= self.drift_per_min < 0.5, "drift_per_min", "must be in [0, 0.5)")

    def draw(self, seed: int) -> tuple[GelState, GelState]:
        rng = episode_rng(seed, Stream.GEL)
        out = []
        for _ in range(2):
            gain = 1.0 + float(rng.uniform(-self.gain_rel, self.gain_rel))
            drift = float(rng.uniform(-self.drift_per_min, self.drift_per_min)) / 60.0
            out.append(GelState(gain, drift))
        return out[0], out[1]


@dataclass(frozen=True, slots=True)
class SceneVariation:
    """What varies between episodes besides placement and push; ``none()`` switches it all off."""

    cup: CupVariation = field(default_factory=CupVariation)
    gel: GelVariation = field(default_factory=GelVariation)

    @classmethod
    def none(cls) -> SceneVariation:
        return cls(CupVariation(0.0, 0.0, 0.0), GelVariation(0.0, 0.0))

    def validate(self) -> None:
        self.cup.validate()
        self.gel.validate()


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
    gel_left: GelState = GelState()
    gel_right: GelState = GelState()


def sample_scenario(
    seed: int,
    object_name: str = "plastic_cup",
    disturbance: bool = False,
    workspace: WorkspaceConfig | None = None,
    disturbance_config: DisturbanceConfig | None = None,
    variation: SceneVariation | None = None,
    cup: CupModel | None = None,
) -> Scenario:
    """Draw one episode's conditions; the same arguments always give the same scenario (the mode
    and the policy are not arguments: a seed is one scene for all of them). ``cup`` replaces the
    preset of ``object_name`` as the batch's nominal cup (sensitivity studies)."""
    workspace = workspace or WorkspaceConfig()
    workspace.validate()
    variation = variation or SceneVariation()
    variation.validate()
    cup = variation.cup.draw(cup if cup is not None else cup_by_name(object_name), seed)
    cup.validate()
    gel_left, gel_right = variation.gel.draw(seed)
    rng = episode_rng(seed, Stream.SCENE)
    j = workspace.placement_jitter_m
    cup_x = workspace.pick_x_m + float(rng.uniform(-j, j))
    cup_y = workspace.pick_y_m + float(rng.uniform(-j, j))
    push = None
    if disturbance:
        cfg = disturbance_config or DisturbanceConfig()
        cfg.validate()
        rng = episode_rng(seed, Stream.DISTURBANCE)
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
        gel_left=gel_left,
        gel_right=gel_right,
    )
