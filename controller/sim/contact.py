"""Grasp mechanics between the two gel pads and the cup (lumped, analytic; hardware.md §5.2).

Everything here is expressed in the tool (TCP) frame: ``x`` across the pads, ``y`` the closing axis
(the left finger sits at +y), ``z`` the approach direction (from the flange towards the finger tips).
The pads are the planes ``y = ±w/2``; the cup's axis lies in the mid-plane ``y = 0`` (the two flat
pads centre it), so the grasped cup is a planar rigid body in the pad plane ``(x, z)`` with three
relative coordinates:

* ``px, pz`` — the cup's bottom centre in the pad plane (m),
* ``psi`` — the angle of the cup's axis: its "up" direction is ``u = (sin ψ, −cos ψ)`` in ``(x, z)``.

The pad centre is the origin. The grasp line (the pads' centre line) meets the cup axis at axial
height ``h = (0 − p)·u`` above the bottom, where the wall diameter is ``D(h)``; the diametral squeeze
is ``δ = D(h) − w``. It is shared between the wall and the two gels in series: ``δ = δ_wall + 2 N /
k_gel`` (each gel is pressed in by ``N / k_gel``, the dimple the tactile renderer draws); the wall
carries ``N = (1 − g) N_el(δ_wall) + m + c δ_wall'`` with the cup's elastic law ``N_el``, its
stress-relaxation branch ``m`` (``dm/dt = g dN_el/dt − m / τ``) and damping ``c``. The normal force is
shared by both fingers and shifted between them by the load along the closing axis.

Friction: both pads together resist a tangential force and a torsion about the closing axis with an
elliptical limit surface (soft-finger contact)::

    (|F_t| / (μ ΣN))² + (|τ| / (μ ΣN r_eff))² ≤ 1          (stick)

with ``r_eff = (2/3)·sqrt(a·b)`` of the elliptical patch. Beyond it the cup slips: kinetic friction
``μ_k ΣN`` opposes the generalized slip velocity ``(v, ω r_eff)``. Slip moves the cup down the pads
(the contact climbs up the tapered wall, which squeezes harder: tapered cups wedge), sideways across
them, or rotates it about the closing axis. Leaving the pads (the grasp line above the rim, the axis
beyond the pad edge, or a tilt past ``max_tilt_rad``) is a drop.

The dynamics neglect the coupling between the cup's translation and rotation through its centre of
mass offset (the cup is 3.5 g; the coupling changes slip onset by a few per cent). The table
(``controller.sim.world``) loads the cup through the gels' shear compliance and stops a sliding cup
as a position constraint. When the fingers let go, the wall keeps its viscoelastic state: released,
a standard linear solid springs back at once by its instantaneous stiffness and recovers the rest of
its dent with the retardation time ``τ / (1 − g)`` (``free_wall_elastic_n``, ``WallMemory``), so a
regrasp soon after a long squeeze finds a wall that is still dented.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from controller.config_loader import require
from controller.sim.cup import CupModel


@dataclass(frozen=True, slots=True)
class PadConfig:
    """Geometry and gel properties of one finger's tactile pad (both pads are identical)."""

    width_m: float = 0.024
    """Sensing area across the pad (image x, 320 px)."""
    height_m: float = 0.018
    """Sensing area along the finger (image y, 240 px)."""
    patch_width_m: float = 0.0030
    """Contact patch semi-axis across the cup axis at the reference force."""
    patch_length_m: float = 0.0036
    """Contact patch semi-axis along the cup axis at the reference force."""
    patch_ref_force_n: float = 0.25
    patch_growth_exponent: float = 0.15
    """Patch semi-axes scale as (N / N_ref)^exponent: a soft gel spreads slowly under load."""
    patch_min_scale: float = 0.5
    patch_max_scale: float = 1.4
    taper_patch_shift_m: float = 0.0015
    """The tapered wall touches the pad's upper part first: the patch centre sits this far towards
    the cup's top from the grasp line."""
    shear_stiffness_n_per_m: float = 400.0
    """Tangential stiffness of the gel under one patch: 17 mN (half the cup's weight) drags the
    gel surface 43 µm ≈ 0.6 px."""
    normal_stiffness_n_per_m: float = 417.0
    """Normal stiffness of the gel under one patch, in series with the wall: 1 / (2.4 mm/N), the
    dimple depth the tactile renderer draws (``indent_depth_per_n`` 0.20 of the 12 mm half-width per
    newton), so the mechanics and the images agree; a 55 Shore 00 gel layer estimate gives 400–900
    N/m (docs/simulation.md)."""
    slip_flicker: float = 0.35
    """Stick–slip fluctuation of the gel's shear while sliding, as a fraction of its saturated value."""
    slip_flicker_length_m: float = 0.0003
    """Sliding distance between stick–slip events."""
    rim_margin_m: float = 0.003
    """The grasp line must stay this far below the rim to keep contact."""
    max_tilt_rad: float = math.radians(55.0)
    """Relative tilt beyond which the cup pivots out of the pads."""

    def validate(self) -> None:
        for name in (
            "width_m",
            "height_m",
            "patch_width_m",
            "patch_length_m",
            "patch_ref_force_n",
            "shear_stiffness_n_per_m",
            "normal_stiffness_n_per_m",
            "slip_flicker_length_m",
            "max_tilt_rad",
        ):
            require(getattr(self, name) > 0, name, "must be > 0")
        require(0 <= self.patch_growth_exponent <= 1, "patch_growth_exponent", "must be in [0, 1]")
        require(
            0 < self.patch_min_scale <= 1 <= self.patch_max_scale, "patch_max_scale", "needs min <= 1 <= max"
        )
        require(self.taper_patch_shift_m >= 0, "taper_patch_shift_m", "must be >= 0")
        require(0 <= self.slip_flicker < 1, "slip_flicker", "must be in [0, 1)")
        require(self.rim_margin_m >= 0, "rim_margin_m", "must be >= 0")

    @property
    def metres_per_px(self) -> float:
        return self.width_m / 320.0

    def patch_scale(self, force_n: float) -> float:
        if force_n <= 0.0:
            return 0.0
        scale = (force_n / self.patch_ref_force_n) ** self.patch_growth_exponent
        return min(self.patch_max_scale, max(self.patch_min_scale, scale))

    def torsion_radius_m(self, force_n: float) -> float:
        s = self.patch_scale(force_n)
        return (2.0 / 3.0) * math.sqrt(self.patch_width_m * self.patch_length_m) * s


@dataclass(frozen=True, slots=True)
class FingerContact:
    """What one pad feels: force, patch (pad-plane metres) and gel shear (metres, pad plane)."""

    normal_force_n: float
    center_x_m: float
    center_z_m: float
    semi_width_m: float
    semi_length_m: float
    axis_angle_rad: float
    """Angle of the cup axis in the pad plane (ψ)."""
    shear_x_m: float
    shear_z_m: float

    @classmethod
    def none(cls) -> FingerContact:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def in_contact(self) -> bool:
        return self.normal_force_n > 0.0


@dataclass(slots=True)
class GraspState:
    """Relative pose and velocity of the grasped cup in the pad plane, plus slip bookkeeping."""

    px: float
    pz: float
    psi: float
    psi0: float = 0.0
    """ψ when the grasp formed (the cup upright): tilt is judged against it."""
    vx: float = 0.0
    vz: float = 0.0
    omega: float = 0.0
    sticking: bool = True
    squeeze_m: float = 0.0
    force_n: float = 0.0
    force_left_n: float = 0.0
    force_right_n: float = 0.0
    friction_x_n: float = 0.0
    friction_z_n: float = 0.0
    friction_torque_nm: float = 0.0
    slip_distance_m: float = 0.0
    """Total sliding path length of the contact (translation + torsion at r_eff)."""
    wall_squeeze_m: float = math.nan
    """δ_wall: the wall's share of the squeeze (NaN until the first step solves it)."""
    elastic_n: float = 0.0
    """N_el(δ_wall) of the last step."""
    relaxation_n: float = 0.0
    """m: the stress-relaxation branch of the wall force."""
    flicker_phase: float = 0.0
    flicker_value: float = 0.0
    _axis_psi: float = field(default=math.nan, repr=False, compare=False)
    _axis: tuple[float, float] = field(default=(0.0, -1.0), repr=False, compare=False)

    def axis(self) -> tuple[float, float]:
        # Called many times per physics step; ψ changes only while the cup rotates in the grasp.
        if self.psi != self._axis_psi:
            self._axis = (math.sin(self.psi), -math.cos(self.psi))
            self._axis_psi = self.psi
        return self._axis

    def grasp_height_m(self) -> float:
        if self.psi != self._axis_psi:  # axis(), inlined (the physics asks several times a step)
            self._axis = (math.sin(self.psi), -math.cos(self.psi))
            self._axis_psi = self.psi
        ux, uz = self._axis
        return -(self.px * ux + self.pz * uz)

    def lateral_offset_m(self) -> float:
        """Signed distance of the pad centre from the cup axis across the pad (x for ψ = 0)."""
        ux, uz = self.axis()
        # In-plane normal n = (cos ψ, sin ψ); the pad centre is at -p relative to the bottom centre.
        return -(self.px * (-uz) + self.pz * ux)


@dataclass(frozen=True, slots=True)
class WallMemory:
    """The wall's viscoelastic state at the instant the fingers let go of it.

    ``elastic_n`` is ``N_el`` of the residual squeeze of the free wall just after the release: a
    standard linear solid unloaded from ``(N_el, m)`` springs back at once until
    ``(1 − g) N_el' + m' = 0`` with the relaxation branch continuous (``m' = m + g (N_el' − N_el)``),
    i.e. to ``N_el' = g N_el − m``; after a step squeeze held for ``t`` that is
    ``g N_el (1 − e^(−t/τ))``. Free, it then recovers as ``N_el' e^(−(1 − g) t / τ)``.
    """

    elastic_n: float
    released_at_s: float

    @classmethod
    def of(cls, grasp: GraspState, cup: CupModel, t_s: float) -> WallMemory:
        if math.isnan(grasp.wall_squeeze_m):
            return cls(0.0, t_s)
        residual = cup.relaxation_fraction * grasp.elastic_n - grasp.relaxation_n
        return cls(max(0.0, residual), t_s)

    def elastic_at(self, cup: CupModel, t_s: float) -> float:
        """``N_el`` of the free wall's residual squeeze at ``t_s``."""
        return free_wall_elastic_n(cup, self.elastic_n, max(0.0, t_s - self.released_at_s))


_FRESH_WALL_N = 1e-7
"""A residual below this (0.1 µN) is a recovered wall: the grasp starts fresh."""


def free_wall_elastic_n(cup: CupModel, released_elastic_n: float, elapsed_s: float) -> float:
    """Creep recovery of the unloaded wall (standard linear solid with ``N = 0``:
    ``dN_el/dt = −(1 − g) N_el / τ``), from ``N_el`` just after the release."""
    return released_elastic_n * math.exp(-elapsed_s / cup.recovery_time_s)


def resume_wall(grasp: GraspState, cup: CupModel, elastic_n: float, buckled: bool) -> None:
    """Start ``grasp`` on a free wall that still carries a residual squeeze of ``N_el = elastic_n``
    (its relaxation branch balances the elastic one: ``m = −(1 − g) N_el``)."""
    if elastic_n < _FRESH_WALL_N:
        return
    grasp.wall_squeeze_m = cup.squeeze_for_force_m(elastic_n, buckled)
    grasp.elastic_n = elastic_n
    grasp.relaxation_n = -(1.0 - cup.relaxation_fraction) * elastic_n


@dataclass(frozen=True, slots=True)
class Loads:
    """External loads on the cup in the TCP pad frame (gravity and inertia included by the caller).

    ``fx, fz`` tangential force components, ``fy`` along the closing axis (towards the left pad),
    ``torque_y`` torque about the closing axis through the pad centre (N·m, +x towards +z).
    """

    fx: float
    fy: float
    fz: float
    torque_y: float


def contact_valid(cup: CupModel, pad: PadConfig, grasp: GraspState) -> bool:
    """Whether the pads still bracket the cup's wall (else the cup is lost)."""
    h = grasp.grasp_height_m()
    if h > cup.height_m - pad.rim_margin_m or h < 0.0:
        return False
    if abs(grasp.lateral_offset_m()) > 0.5 * pad.width_m:
        return False
    return abs(grasp.psi - grasp.psi0) <= pad.max_tilt_rad


def step_grasp(
    cup: CupModel,
    pad: PadConfig,
    grasp: GraspState,
    opening_m: float,
    loads: Loads,
    dt_s: float,
    buckled: bool,
    flicker_draw: float,
) -> None:
    """Advance the grasped cup by ``dt_s`` under ``loads`` with the fingers at ``opening_m``."""
    h = grasp.grasp_height_m()
    squeeze = cup.diameter_at(h) - opening_m
    grasp.squeeze_m = squeeze
    force = _series_wall_force(cup, pad, grasp, squeeze, dt_s, buckled)
    left = max(0.0, force + 0.5 * loads.fy) if force > 0.0 else 0.0
    right = max(0.0, force - 0.5 * loads.fy) if force > 0.0 else 0.0
    grasp.force_n = force
    grasp.force_left_n = left
    grasp.force_right_n = right
    n_sum = left + right

    r_eff = pad.torsion_radius_m(force) if force > 0.0 else 0.0

    cap_s = cup.mu_static * n_sum
    if grasp.sticking:
        if cap_s > 0.0 and r_eff > 0.0:
            utilization = math.hypot(math.hypot(loads.fx, loads.fz) / cap_s, loads.torque_y / (cap_s * r_eff))
        else:
            utilization = math.inf if (loads.fx or loads.fz or loads.torque_y) else 0.0
        if utilization <= 1.0:
            grasp.vx = grasp.vz = grasp.omega = 0.0
            grasp.friction_x_n, grasp.friction_z_n = -loads.fx, -loads.fz
            grasp.friction_torque_nm = -loads.torque_y
            grasp.flicker_value = 0.0
            return
        grasp.sticking = False

    mass = cup.mass_kg
    ux, uz = grasp.axis()
    # Lever from the contact (the pad centre) to the centre of mass, for the rotational inertia.
    com_x = grasp.px + cup.com_height_m * ux
    com_z = grasp.pz + cup.com_height_m * uz
    inertia = cup.inertia_com_kg_m2 + mass * (com_x * com_x + com_z * com_z)
    # Sliding: kinetic friction against the generalized slip velocity (or the load when at rest).
    cap_k = cup.mu_kinetic * n_sum
    gx, gz, gw = grasp.vx, grasp.vz, grasp.omega * r_eff
    speed = math.sqrt(gx * gx + gz * gz + gw * gw)
    if speed < 1e-6:
        gx, gz = loads.fx, loads.fz
        gw = loads.torque_y / r_eff if r_eff > 0.0 else 0.0
        speed = math.sqrt(gx * gx + gz * gz + gw * gw)
    if speed > 0.0 and cap_k > 0.0:
        ffx, ffz, ffw = -cap_k * gx / speed, -cap_k * gz / speed, -cap_k * gw / speed
    else:
        ffx = ffz = ffw = 0.0
    ftorque = ffw * r_eff
    old_vx, old_vz, old_w = grasp.vx, grasp.vz, grasp.omega
    vx = old_vx + dt_s * (loads.fx + ffx) / mass
    vz = old_vz + dt_s * (loads.fz + ffz) / mass
    omega = old_w + dt_s * (loads.torque_y + ftorque) / inertia
    # Friction cannot reverse the slip: when the generalized velocity turns back, the contact sticks
    # again if the static limit now holds.
    reversed_ = (vx * old_vx + vz * old_vz + omega * old_w * r_eff * r_eff) < 0.0
    if reversed_ and cap_s > 0.0 and r_eff > 0.0:
        utilization = math.hypot(math.hypot(loads.fx, loads.fz) / cap_s, loads.torque_y / (cap_s * r_eff))
        if utilization <= 1.0:
            grasp.vx = grasp.vz = grasp.omega = 0.0
            grasp.sticking = True
            grasp.friction_x_n, grasp.friction_z_n = -loads.fx, -loads.fz
            grasp.friction_torque_nm = -loads.torque_y
            grasp.flicker_value = 0.0
            return
        vx = vz = omega = 0.0
    grasp.vx, grasp.vz, grasp.omega = vx, vz, omega
    grasp.friction_x_n, grasp.friction_z_n, grasp.friction_torque_nm = ffx, ffz, ftorque

    # Move: the material point at the pad centre translates, the cup rotates about it.
    dpsi = omega * dt_s
    if dpsi:
        c, s = math.cos(dpsi), math.sin(dpsi)
        px, pz = grasp.px, grasp.pz
        # Rotation in the (x, z) plane consistent with u = (sin ψ, −cos ψ).
        grasp.px = c * px - s * pz
        grasp.pz = s * px + c * pz
        grasp.psi += dpsi
    grasp.px += vx * dt_s
    grasp.pz += vz * dt_s
    path = math.sqrt(vx * vx + vz * vz + (omega * r_eff) ** 2) * dt_s
    grasp.slip_distance_m += path
    grasp.flicker_phase += path / pad.slip_flicker_length_m
    if grasp.flicker_phase >= 1.0:
        grasp.flicker_phase %= 1.0
        grasp.flicker_value = flicker_draw


def _series_wall_force(
    cup: CupModel, pad: PadConfig, grasp: GraspState, squeeze_m: float, dt_s: float, buckled: bool
) -> float:
    """Normal force of the wall and gels in series at a total squeeze, stepping the relaxation."""
    first = math.isnan(grasp.wall_squeeze_m)
    if first and squeeze_m <= 0.0:
        grasp.wall_squeeze_m = 0.0
        return 0.0
    previous = squeeze_m if first else grasp.wall_squeeze_m
    g = cup.relaxation_fraction
    decay = 1.0 / (1.0 + dt_s / cup.relaxation_time_s) if dt_s > 0 else 1.0
    # Implicit in the relaxation branch: m_new = decay (m + g (N_el_new − N_el_old)).
    # Then N = (1 − g) N_el_new + m_new = (1 − g + g decay) N_el_new + decay (m − g N_el_old).
    m_old, el_old = (0.0, 0.0) if first else (grasp.relaxation_n, grasp.elastic_n)
    gain = 1.0 - g + g * decay  # effective weight of N_el_new in N
    offset = decay * (m_old - g * el_old)
    # The free wall (N = 0) would sit at N_el = −offset / gain after this step (creep recovery of a
    # dent a release left behind); the fingers touch it only where their squeeze exceeds that.
    free_el = -offset / gain if offset < 0.0 else 0.0
    if squeeze_m <= 0.0 or cup.elastic_force_n(squeeze_m, buckled) <= free_el:
        grasp.wall_squeeze_m = cup.squeeze_for_force_m(free_el, buckled) if free_el > 0.0 else 0.0
        grasp.elastic_n = free_el
        grasp.relaxation_n = decay * (m_old + g * (free_el - el_old))
        return 0.0
    damping = 0.0 if first or dt_s <= 0 else cup.damping_ns_per_m / dt_s
    # Solve with the effective elastic weight ``gain`` (pass it through a scaled cup).
    x = _solve_wall_squeeze_weighted(cup, pad, squeeze_m, gain, offset, damping, previous, buckled, previous)
    el_new = cup.elastic_force_n(x, buckled)
    force = max(0.0, gain * el_new + offset + damping * (x - previous))
    grasp.wall_squeeze_m = x
    grasp.elastic_n = el_new
    grasp.relaxation_n = decay * (m_old + g * (el_new - el_old))
    return force


def _solve_wall_squeeze_weighted(
    cup: CupModel, pad: PadConfig, squeeze_m: float, weight: float, offset_n: float,
    damping_n_per_m: float, previous_m: float, buckled: bool, guess_m: float,
) -> float:
    """δ_wall with ``δ_wall + 2 max(0, weight N_el(δ_wall) + offset + damping (δ_wall − previous))
    / k_gel = squeeze`` (monotonic: Newton from ``guess``, kept in [0, squeeze])."""
    k0 = cup.stiffness_n_per_m * (cup.buckled_stiffness_factor if buckled else 1.0)
    ds2 = cup.stiffening_m * cup.stiffening_m
    compliance = 2.0 / pad.normal_stiffness_n_per_m
    x = min(max(guess_m, 0.0), squeeze_m)
    for _ in range(25):
        n = weight * k0 * x * (1.0 + x * x / ds2) + offset_n + damping_n_per_m * (x - previous_m)
        if n <= 0.0:
            # No push on the gels: the whole squeeze is the wall's (released faster than it recovers).
            if x >= squeeze_m:
                break
            x, step = squeeze_m, squeeze_m - x
            continue
        f = x + compliance * n - squeeze_m
        df = 1.0 + compliance * (weight * k0 * (1.0 + 3.0 * x * x / ds2) + damping_n_per_m)
        step = f / df
        x = min(max(x - step, 0.0), squeeze_m)
        if abs(step) < 1e-11:
            break
    return x


def static_contact_force_n(
    cup: CupModel, pad: PadConfig, squeeze_m: float, buckled: bool = False, guess_m: float = math.nan
) -> float:
    """Unrelaxed normal force of wall and gels in series at a total squeeze (no damping);
    ``guess_m`` a wall squeeze to start the iterations from (e.g. the grasp's last one)."""
    if squeeze_m <= 0.0:
        return 0.0
    start = squeeze_m if math.isnan(guess_m) else guess_m
    x = _solve_wall_squeeze_weighted(cup, pad, squeeze_m, 1.0, 0.0, 0.0, 0.0, buckled, start)
    return cup.elastic_force_n(x, buckled)


def squeeze_for_contact_force_m(
    cup: CupModel, pad: PadConfig, force_n: float, buckled: bool = False
) -> float:
    """Total squeeze (finger opening below the wall diameter) for an unrelaxed normal force."""
    if force_n <= 0.0:
        return 0.0
    return cup.squeeze_for_force_m(force_n, buckled) + 2.0 * force_n / pad.normal_stiffness_n_per_m


def finger_contacts(cup: CupModel, pad: PadConfig, grasp: GraspState) -> tuple[FingerContact, FingerContact]:
    """Per-pad contact (left at +y, right at −y) for the tactile renderer."""
    out = []
    ux, uz = grasp.axis()
    h = grasp.grasp_height_m()
    shift = pad.taper_patch_shift_m
    # Patch centre on the pad plane: the cup axis point at the grasp line, nudged towards the rim,
    # kept inside the wall's extent.
    centre_h = min(h + shift, cup.height_m - pad.rim_margin_m)
    cx = grasp.px + centre_h * ux
    cz = grasp.pz + centre_h * uz
    n_sum = grasp.force_left_n + grasp.force_right_n
    for force in (grasp.force_left_n, grasp.force_right_n):
        if force <= 0.0:
            out.append(FingerContact.none())
            continue
        s = pad.patch_scale(force)
        share = force / n_sum if n_sum > 0 else 0.5
        # The gel surface is dragged with the cup: the force on the gel is minus the friction on the cup.
        fx = -grasp.friction_x_n * share
        fz = -grasp.friction_z_n * share
        k = pad.shear_stiffness_n_per_m
        sx, sz = fx / k, fz / k
        if not grasp.sticking and grasp.flicker_value:
            relax = 1.0 - pad.slip_flicker * grasp.flicker_value
            sx *= relax
            sz *= relax
        out.append(
            FingerContact(force, cx, cz, pad.patch_width_m * s, pad.patch_length_m * s, grasp.psi, sx, sz)
        )
    return out[0], out[1]
