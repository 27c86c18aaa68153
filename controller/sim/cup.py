"""The grasped object: a thin-walled tapered cup with a nonlinear compliant wall and damage.

Two presets: the paper's disposable plastic cup (3.5 g, 0.3 mm wall, sub-newton deformation regime;
visible deformation near 0.5 N, irreversible deformation under sustained load approaching 1 N) and the
unseen paper cup of Experiment 1c (stiffer, higher friction, larger force margin, clearer look).
``docs/simulation.md`` explains where every number comes from.

Wall law (lumped Kelvin–Voigt across the diameter, hardware.md §5.2, made nonlinear)::

    N(δ, δ') = k0 · δ · (1 + (δ / δs)²) + c · δ'      for δ > 0, else 0

δ is the diametral squeeze (grasp diameter minus finger opening). A thin ring first ovalizes (soft,
linear) and stiffens as the flattened wall starts to carry membrane load, hence the cubic term.

Stress relaxation (standard linear solid): under a held squeeze the elastic force decays by the
fraction ``g`` with time constant ``τ``; ``contact.step_grasp`` integrates it.

Damage (irreversible deformation): a creep integral of the load above a yield level,

    dD/dt = ((N - N_yield) / (N_ref - N_yield))^p / t_ref      for N > N_yield

so a load held at ``N_ref`` for ``t_ref`` seconds makes the dent permanent (D ≥ 1); a brief peak does
not. Loads below ``N_yield`` never damage the cup, however long they last.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.config_loader import require

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True, slots=True)
class CupGeometry:
    """The shape the cameras draw: one episode's cup (``CupModel.geometry``), which may differ from
    its type's nominal shape (``controller.sim.scenario.CupVariation``)."""

    height_m: float
    top_diameter_m: float
    bottom_diameter_m: float

    def diameter_at(self, height_m: float) -> float:
        """Outer diameter at ``height_m`` above the bottom (clamped to the cup)."""
        # min(max(h, 0), H) written out (same results, NaN included): the physics asks at 500 Hz.
        z = 0.0 if height_m < 0.0 else height_m
        height = self.height_m
        z = height if height < z else z
        return self.bottom_diameter_m + (self.top_diameter_m - self.bottom_diameter_m) * z / height


@dataclass(frozen=True, slots=True)
class CupModel:
    """Geometry, wall mechanics, friction against the gel and look of one cup type (SI units)."""

    name: str = "plastic_cup"
    mass_kg: float = 0.0035
    height_m: float = 0.080
    top_diameter_m: float = 0.066
    bottom_diameter_m: float = 0.046
    wall_thickness_m: float = 0.0003
    com_height_frac: float = 0.40
    """Centre of mass height as a fraction of the height (a cone shell plus its bottom disc)."""
    stiffness_n_per_m: float = 110.0
    """k0: small-squeeze diametral stiffness (ring ovalization)."""
    stiffening_m: float = 0.005
    """δs: squeeze at which the cubic stiffening doubles the linear term."""
    damping_ns_per_m: float = 0.4
    """c: wall damping (a thin polymer shell rings down within a few tens of ms)."""
    mu_static: float = 0.7
    """Gel–cup static friction (silicone gel with a reflective coat on polypropylene)."""
    mu_kinetic: float = 0.55
    visible_deformation_n: float = 0.5
    """Squeeze load above which the wall visibly dents (paper App. CQ: near 0.5 N)."""
    visible_min_duration_s: float = 0.15
    """A dent must last this long (≈ 5 video frames at 30 fps) to be visible on the videos."""
    yield_n: float = 0.6
    """No damage below this load, however long it is held."""
    damage_ref_n: float = 0.9
    """Holding this load for ``damage_ref_s`` makes the deformation irreversible (paper: sustained
    load approaching but below 1 N)."""
    damage_ref_s: float = 2.0
    damage_exponent: float = 2.0
    buckled_stiffness_factor: float = 0.6
    """A permanently dented wall is softer: k0 is scaled by this once D ≥ 1."""
    relaxation_fraction: float = 0.3
    """g: share of the elastic wall force that relaxes away under a held squeeze (one Prony term
    fitted to polypropylene's power-law relaxation E ∝ t^-0.08 over 0.2–20 s; docs/simulation.md)."""
    relaxation_time_s: float = 2.0
    """τ of that relaxation (the log-midpoint of the fitted span)."""
    table_friction: float = 0.4
    """Cup bottom on the table (polypropylene on a laminate table top)."""
    body_bgr: tuple[int, int, int] = (236, 224, 206)
    """Translucent plastic: pale, low-contrast against the table (hard to see edges)."""
    rim_bgr: tuple[int, int, int] = (250, 246, 240)
    band_bgr: tuple[int, int, int] | None = None
    opacity: float = 0.55

    def validate(self) -> None:
        require(self.mass_kg > 0, "mass_kg", "must be > 0")
        require(self.height_m > 0, "height_m", "must be > 0")
        require(
            self.top_diameter_m > 0 and self.bottom_diameter_m > 0, "top_diameter_m", "diameters must be > 0"
        )
        require(
            self.top_diameter_m < 0.070,
            "top_diameter_m",
            "the rim must pass between the fingers of the 70 mm stroke",
        )
        require(self.wall_thickness_m > 0, "wall_thickness_m", "must be > 0")
        require(0.0 < self.com_height_frac < 1.0, "com_height_frac", "must be in (0, 1)")
        require(self.stiffness_n_per_m > 0, "stiffness_n_per_m", "must be > 0")
        require(self.stiffening_m > 0, "stiffening_m", "must be > 0")
        require(self.damping_ns_per_m >= 0, "damping_ns_per_m", "must be >= 0")
        require(0 < self.mu_kinetic <= self.mu_static, "mu_kinetic", "must be in (0, mu_static]")
        require(self.visible_deformation_n > 0, "visible_deformation_n", "must be > 0")
        require(self.visible_min_duration_s >= 0, "visible_min_duration_s", "must be >= 0")
        require(self.yield_n >= self.visible_deformation_n, "yield_n", "must be >= visible_deformation_n")
        require(self.damage_ref_n > self.yield_n, "damage_ref_n", "must be > yield_n")
        require(self.damage_ref_s > 0, "damage_ref_s", "must be > 0")
        require(self.damage_exponent >= 1, "damage_exponent", "must be >= 1")
        require(0 < self.buckled_stiffness_factor <= 1, "buckled_stiffness_factor", "must be in (0, 1]")
        require(0 <= self.relaxation_fraction < 1, "relaxation_fraction", "must be in [0, 1)")
        require(self.relaxation_time_s > 0, "relaxation_time_s", "must be > 0")
        require(self.table_friction > 0, "table_friction", "must be > 0")
        require(0.0 < self.opacity <= 1.0, "opacity", "must be in (0, 1]")

    # --- geometry ---------------------------------------------------------------------------------

    @property
    def com_height_m(self) -> float:
        return self.com_height_frac * self.height_m

    @property
    def weight_n(self) -> float:
        return self.mass_kg * GRAVITY_M_S2

    @property
    def taper_slope(self) -> float:
        """Radius change per metre of height (tan of the wall's taper angle)."""
        return (self.top_diameter_m - self.bottom_diameter_m) / (2.0 * self.height_m)

    def diameter_at(self, height_m: float) -> float:
        """Outer diameter at ``height_m`` above the bottom (clamped to the cup)."""
        # min(max(h, 0), H) written out (same results, NaN included): the physics asks at 500 Hz.
        z = 0.0 if height_m < 0.0 else height_m
        height = self.height_m
        z = height if height < z else z
        return self.bottom_diameter_m + (self.top_diameter_m - self.bottom_diameter_m) * z / height

    @property
    def geometry(self) -> CupGeometry:
        return CupGeometry(self.height_m, self.top_diameter_m, self.bottom_diameter_m)

    @property
    def recovery_time_s(self) -> float:
        """Retardation time of the unloaded wall's creep recovery, ``τ / (1 − g)`` (standard linear
        solid at zero load)."""
        return self.relaxation_time_s / (1.0 - self.relaxation_fraction)

    @property
    def inertia_com_kg_m2(self) -> float:
        """Moment of inertia about a horizontal axis through the centre of mass (thin cone shell)."""
        r_mean = 0.25 * (self.top_diameter_m + self.bottom_diameter_m)
        return self.mass_kg * (0.5 * r_mean * r_mean + self.height_m * self.height_m / 12.0)

    # --- wall mechanics -----------------------------------------------------------------------------

    def elastic_force_n(self, squeeze_m: float, buckled: bool = False) -> float:
        """Static wall reaction for a diametral squeeze (0 without contact)."""
        if squeeze_m <= 0.0:
            return 0.0
        k0 = self.stiffness_n_per_m * (self.buckled_stiffness_factor if buckled else 1.0)
        ratio = squeeze_m / self.stiffening_m
        return k0 * squeeze_m * (1.0 + ratio * ratio)

    def wall_force_n(self, squeeze_m: float, squeeze_rate_m_s: float, buckled: bool = False) -> float:
        """Kelvin–Voigt reaction: elastic plus damping, never pulling (>= 0)."""
        if squeeze_m <= 0.0:
            return 0.0
        return max(0.0, self.elastic_force_n(squeeze_m, buckled) + self.damping_ns_per_m * squeeze_rate_m_s)

    def squeeze_for_force_m(self, force_n: float, buckled: bool = False) -> float:
        """Inverse of ``elastic_force_n`` (Newton iterations on the monotonic cubic)."""
        if force_n <= 0.0:
            return 0.0
        k0 = self.stiffness_n_per_m * (self.buckled_stiffness_factor if buckled else 1.0)
        ds2 = self.stiffening_m * self.stiffening_m
        x = force_n / k0
        for _ in range(30):
            f = k0 * x * (1.0 + x * x / ds2) - force_n
            df = k0 * (1.0 + 3.0 * x * x / ds2)
            step = f / df
            x -= step
            if abs(step) < 1e-12:
                break
        return x

    def damage_rate_per_s(self, force_n: float) -> float:
        """dD/dt of the creep damage integral at a squeeze load of ``force_n``."""
        if force_n <= self.yield_n:
            return 0.0
        excess = (force_n - self.yield_n) / (self.damage_ref_n - self.yield_n)
        return excess**self.damage_exponent / self.damage_ref_s

    def min_hold_force_n(self, vertical_accel_m_s2: float = 0.0) -> float:
        """Per-finger normal force at which two-finger Coulomb friction just carries the cup:
        ``N_min = m (g + a_z) / (2 μ_s)`` (hardware.md §5.2)."""
        return self.mass_kg * (GRAVITY_M_S2 + vertical_accel_m_s2) / (2.0 * self.mu_static)


PLASTIC_CUP = CupModel()

PAPER_CUP = CupModel(
    name="paper_cup",
    mass_kg=0.008,
    height_m=0.078,
    top_diameter_m=0.066,
    bottom_diameter_m=0.048,
    wall_thickness_m=0.0005,
    com_height_frac=0.38,
    stiffness_n_per_m=320.0,
    stiffening_m=0.004,
    damping_ns_per_m=1.0,
    mu_static=0.95,
    mu_kinetic=0.8,
    visible_deformation_n=1.5,
    yield_n=2.0,
    damage_ref_n=3.0,
    damage_ref_s=2.0,
    table_friction=0.5,
    body_bgr=(245, 248, 250),
    rim_bgr=(230, 235, 240),
    band_bgr=(60, 70, 200),
    opacity=1.0,
)

CUPS: dict[str, CupModel] = {PLASTIC_CUP.name: PLASTIC_CUP, PAPER_CUP.name: PAPER_CUP}


def cup_by_name(name: str) -> CupModel:
    try:
        return CUPS[name]
    except KeyError:
        known = ", ".join(sorted(CUPS))
        raise ValueError(f"unknown object {name!r} (known: {known})") from None


@dataclass(slots=True)
class DamageState:
    """Running deformation record of one cup over an episode."""

    damage: float = 0.0
    max_force_n: float = 0.0
    visible_run_s: float = 0.0
    visible: bool = False
    """A dent lasted ``visible_min_duration_s`` at least once."""

    @property
    def irreversible(self) -> bool:
        return self.damage >= 1.0

    def update(self, cup: CupModel, force_n: float, dt_s: float) -> None:
        if force_n > self.max_force_n:
            self.max_force_n = force_n
        if not force_n <= cup.yield_n:  # else the rate is 0: adding 0 * dt changes nothing (D >= 0)
            self.damage += cup.damage_rate_per_s(force_n) * dt_s
        if force_n >= cup.visible_deformation_n:
            self.visible_run_s += dt_s
            if self.visible_run_s >= cup.visible_min_duration_s:
                self.visible = True
        else:
            self.visible_run_s = 0.0


def time_to_irreversible_s(cup: CupModel, force_n: float) -> float:
    """Seconds a constant load must be held before the deformation becomes permanent (inf if never)."""
    rate = cup.damage_rate_per_s(force_n)
    return math.inf if rate <= 0.0 else 1.0 / rate
