"""The simulated workcell: arm, gripper, cup, table and the stick disturbance, stepped at a fixed rate.

``SimWorld.step()`` advances everything by one physics step (``1 / physics_hz``). The world never
reads a clock: its time is the number of steps taken, so a run is reproducible from its seed and
the sequence of commands, whether it is stepped faster than real time (headless collection) or paced
by a wall-clock thread (the live station, ``controller.sim.station``).

Cup life cycle (``CupMode``): ON_TABLE (standing, upright) → GRASPED (between the pads, see
``controller.sim.contact``; it may still touch the table) → ON_TABLE again when released onto the
table, or FALLING (ballistic, after leaving the pads) → ON_TABLE / TIPPED on landing. Landing from
higher than ``tip_fall_height_m`` or tilted past ``tip_tilt_rad`` tips the cup over.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

from controller.config_loader import require
from controller.sim.arm import ArmConfig, ArmSim
from controller.sim.contact import (
    FingerContact,
    GraspState,
    Loads,
    PadConfig,
    WallMemory,
    contact_valid,
    finger_contacts,
    resume_wall,
    static_contact_force_n,
    step_grasp,
)
from controller.sim.cup import GRAVITY_M_S2, CupGeometry, DamageState
from controller.sim.gripper import GripperConfig, GripperSim
from controller.sim.kinematics import tcp_fast
from controller.sim.scenario import Disturbance, Scenario
from controller.sim.seeds import Stream, episode_rng

_NO_CONTACT = FingerContact.none()

HOME_JOINTS_RAD: tuple[float, ...] = (0.0, 1.2, -1.1, 0.0, 0.9, 0.0)
"""A safe start pose above the workspace (within the SDK limits)."""


class CupMode(StrEnum):
    ON_TABLE = "on_table"
    GRASPED = "grasped"
    FALLING = "falling"
    TIPPED = "tipped"


@dataclass(frozen=True, slots=True)
class WorldConfig:
    physics_hz: float = 500.0
    arm_decimation: int = 2
    """The arm servo and its kinematics advance every this many physics steps (250 Hz by default,
    above the Piper's 200 Hz joint feedback); gripper, cup contact and slip run at ``physics_hz``."""
    arm: ArmConfig = field(default_factory=ArmConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    pad: PadConfig = field(default_factory=PadConfig)
    accel_filter_s: float = 0.02
    """Low-pass time constant of the TCP acceleration estimate that loads the cup."""
    tip_fall_height_m: float = 0.03
    tip_tilt_rad: float = math.radians(20.0)

    def validate(self) -> None:
        require(100.0 <= self.physics_hz <= 5000.0, "physics_hz", "must be 100..5000 Hz")
        require(1 <= self.arm_decimation <= 10, "arm_decimation", "must be 1..10")
        require(
            self.physics_hz / self.arm_decimation >= 100.0,
            "arm_decimation",
            "the arm must still advance at >= 100 Hz",
        )
        require(self.accel_filter_s >= 0, "accel_filter_s", "must be >= 0")
        require(self.tip_fall_height_m > 0, "tip_fall_height_m", "must be > 0")
        require(0 < self.tip_tilt_rad < math.pi / 2, "tip_tilt_rad", "must be in (0, π/2)")


@dataclass(frozen=True, slots=True)
class DisturbanceState:
    """The stick push at one instant (world frame): force vector and where it meets the cup."""

    force_n: tuple[float, float, float]
    point_m: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class WorldSnapshot:
    """Immutable picture of the world at one instant; renderers and recorders read only this."""

    t_s: float
    joints_rad: tuple[float, ...]
    opening_mm: float
    tcp_m: tuple[float, float, float]
    tcp_rotation: tuple[float, ...]
    """Row-major 3x3 rotation of the TCP frame."""
    cup_mode: CupMode
    cup_bottom_m: tuple[float, float, float]
    cup_axis: tuple[float, float, float]
    squeeze_force_n: float
    dent_visible: bool
    irreversible: bool
    left: FingerContact
    right: FingerContact
    disturbance: DisturbanceState | None
    place_target_m: tuple[float, float]
    cup_geometry: CupGeometry
    """This episode's cup shape (the cameras draw it, not the type's nominal one)."""


def _mat_vec(r: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    return (
        r[0] * v[0] + r[1] * v[1] + r[2] * v[2],
        r[3] * v[0] + r[4] * v[1] + r[5] * v[2],
        r[6] * v[0] + r[7] * v[1] + r[8] * v[2],
    )


def _mat_t_vec(r: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    return (
        r[0] * v[0] + r[3] * v[1] + r[6] * v[2],
        r[1] * v[0] + r[4] * v[1] + r[7] * v[2],
        r[2] * v[0] + r[5] * v[1] + r[8] * v[2],
    )


@dataclass(slots=True)
class CupTrack:
    """Per-episode bookkeeping the outcome label is computed from (see ``controller.sim.outcome``)."""

    lifted: bool = False
    lift_grasp: tuple[float, float, float] | None = None
    """(h, e, ψ) of the grasp at lift-off: migration is measured against it."""
    max_slide_m: float = 0.0
    max_tilt_rad: float = 0.0
    carrying: bool = False
    lost_in_air: bool = False
    release_height_m: float | None = None
    landing_height_m: float | None = None
    slip_events: int = 0


class SimWorld:
    """Arm + gripper + cup + table, advanced by ``step()``; commands are latched until the next step."""

    def __init__(
        self,
        scenario: Scenario,
        config: WorldConfig | None = None,
        seed: int = 0,
        initial_joints_rad: Sequence[float] = HOME_JOINTS_RAD,
    ) -> None:
        self.config = config or WorldConfig()
        self.config.validate()
        scenario.cup.validate()
        self.scenario = scenario
        self.cup = scenario.cup
        self._cup_geometry = scenario.cup.geometry
        self.pad = self.config.pad
        self.pad.validate()
        self.dt_s = 1.0 / self.config.physics_hz
        self._arm_decimation = self.config.arm_decimation
        self._table_shear_n_per_m = 2.0 * self.pad.shear_stiffness_n_per_m
        """k_t of the compliant table hand-off: the two gels' shear stiffness (``_step_grasped``)."""
        self._com_height_m = self.cup.com_height_m
        self._half_bottom_m = 0.5 * self.cup.bottom_diameter_m
        self._probe = GraspState(0.0, 0.0, 0.0)
        self.steps = 0
        self._rng = episode_rng(seed, Stream.WORLD)
        self.arm = ArmSim(self.config.arm, initial_joints_rad)
        self.gripper = GripperSim(self.config.gripper, episode_rng(seed, Stream.GRIPPER))
        self.damage = DamageState()
        self.track = CupTrack()
        self.mode = CupMode.ON_TABLE
        self.cup_bottom = [scenario.cup_x_m, scenario.cup_y_m, 0.0]
        self.cup_axis = (0.0, 0.0, 1.0)
        self.cup_velocity = [0.0, 0.0, 0.0]
        self.grasp: GraspState | None = None
        self._wall_memory: WallMemory | None = None
        """The wall's state when the fingers last let go (None: never squeezed, a fresh wall)."""
        self._table_push_n = 0.0
        self._table_push_left = False
        self._fall_start_z = 0.0
        self._disturbance_start_s: float | None = None
        self._disturbance_now: DisturbanceState | None = None
        self._was_gripping = False
        self._contacts: tuple[FingerContact, FingerContact] | None = None
        self._contacts_step = -1
        # TCP kinematics (positions in m, rotation row-major).
        self._tcp_rot: tuple[float, ...] = ()
        self._tcp = (0.0, 0.0, 0.0)
        self._update_tcp()
        self._tcp_prev = self._tcp
        self._vel = (0.0, 0.0, 0.0)
        self._acc = (0.0, 0.0, 0.0)
        # Bound once: the gripper asks them at every physics step.
        self._resisting = self._resisting_force_at
        self._touches = self._touches_at

    # --- time ---------------------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self.steps * self.dt_s

    def advance_to(self, t_s: float) -> None:
        """Step until the world time reaches ``t_s`` (no-op if it already has)."""
        target = round(t_s * self.config.physics_hz)
        while self.steps < target:
            self.step()

    # --- commands -----------------------------------------------------------------------------------

    def command_joints(self, joints_rad: Sequence[float]) -> None:
        self.arm.command(joints_rad)

    def command_gripper(self, opening_mm: float, effort_nm: float) -> None:
        self.gripper.command(opening_mm, effort_nm)

    def set_enabled(self, enabled: bool) -> None:
        self.arm.enabled = enabled
        self.gripper.enabled = enabled
        if enabled:
            self.arm.target = list(self.arm.q)
            self.gripper.hold_here()

    def emergency_stop(self) -> None:
        self.arm.stop()
        self.gripper.hold_here()
        self.set_enabled(False)

    def start_disturbance(self, at_t_s: float | None = None) -> None:
        """Schedule the scenario's stick push ``delay_s`` after ``at_t_s`` (default now)."""
        if self.scenario.disturbance is not None and self._disturbance_start_s is None:
            base = self.t_s if at_t_s is None else at_t_s
            self._disturbance_start_s = base + self.scenario.disturbance.delay_s

    @property
    def disturbance_started(self) -> bool:
        return self._disturbance_start_s is not None

    # --- observation ----------------------------------------------------------------------------------

    @property
    def tcp_position_m(self) -> tuple[float, float, float]:
        return self._tcp

    @property
    def tcp_rotation(self) -> tuple[float, ...]:
        return self._tcp_rot

    def contacts(self) -> tuple[FingerContact, FingerContact]:
        """Per-pad contact now: left pad at +y of the tool, right at −y (computed once per step: both
        tactile sensors and the cameras' snapshots ask for it)."""
        if self._contacts_step == self.steps and self._contacts is not None:
            return self._contacts
        if self.mode is CupMode.GRASPED and self.grasp is not None:
            contacts = finger_contacts(self.cup, self.pad, self.grasp)
        elif self._table_push_n > 0.0:
            contacts = self._one_sided_contact()
        else:
            contacts = (_NO_CONTACT, _NO_CONTACT)
        self._contacts, self._contacts_step = contacts, self.steps
        return contacts

    @property
    def squeeze_force_n(self) -> float:
        if self.mode is CupMode.GRASPED and self.grasp is not None:
            return max(self.grasp.force_left_n, self.grasp.force_right_n)
        return self._table_push_n

    def snapshot(self) -> WorldSnapshot:
        left, right = self.contacts()
        return WorldSnapshot(
            t_s=self.t_s,
            joints_rad=tuple(self.arm.q),
            opening_mm=self.gripper.opening_mm,
            tcp_m=self._tcp,
            tcp_rotation=self._tcp_rot,
            cup_mode=self.mode,
            cup_bottom_m=(self.cup_bottom[0], self.cup_bottom[1], self.cup_bottom[2]),
            cup_axis=self.cup_axis,
            squeeze_force_n=self.squeeze_force_n,
            dent_visible=self.squeeze_force_n >= self.cup.visible_deformation_n or self.damage.irreversible,
            irreversible=self.damage.irreversible,
            left=left,
            right=right,
            disturbance=self._disturbance_now,
            place_target_m=(self.scenario.place_x_m, self.scenario.place_y_m),
            cup_geometry=self._cup_geometry,
        )

    # --- physics --------------------------------------------------------------------------------------

    def _update_tcp(self) -> None:
        self._tcp_rot, self._tcp = tcp_fast(self.arm.q)

    def _update_tcp_motion(self, dt: float) -> None:
        p, q = self._tcp, self._tcp_prev
        vel = ((p[0] - q[0]) / dt, (p[1] - q[1]) / dt, (p[2] - q[2]) / dt)
        raw = ((vel[0] - self._vel[0]) / dt, (vel[1] - self._vel[1]) / dt, (vel[2] - self._vel[2]) / dt)
        tau = self.config.accel_filter_s
        alpha = dt / (tau + dt) if tau > 0 else 1.0
        a = self._acc
        self._acc = (
            a[0] + alpha * (raw[0] - a[0]),
            a[1] + alpha * (raw[1] - a[1]),
            a[2] + alpha * (raw[2] - a[2]),
        )
        self._vel = vel
        self._tcp_prev = p

    def step(self) -> None:
        dt = self.dt_s
        k = self._arm_decimation
        if self.steps % k == 0:
            if self.arm.step(dt * k):
                self._tcp_rot, self._tcp = tcp_fast(self.arm.q)  # _update_tcp
            self._update_tcp_motion(dt * k)
        if self._disturbance_start_s is None:
            self._disturbance_now = None  # _update_disturbance before the push is scheduled
        else:
            self._update_disturbance()
        self.gripper.step(dt, self._resisting, self._touches)
        mode = self.mode
        if mode is CupMode.GRASPED:
            self._step_grasped()
        elif mode is CupMode.ON_TABLE:
            self._step_on_table()
        elif mode is CupMode.FALLING:
            self._step_falling()
        grasp = self.grasp
        if self.mode is CupMode.GRASPED and grasp is not None:  # squeeze_force_n, inlined
            force = max(grasp.force_left_n, grasp.force_right_n)
        else:
            force = self._table_push_n
        self.damage.update(self.cup, force, dt)
        self.steps += 1

    def _resisting_force_at(self, opening_mm: float) -> float:
        if self.mode is CupMode.GRASPED and self.grasp is not None:
            squeeze = self.cup.diameter_at(self.grasp.grasp_height_m()) - opening_mm * 1e-3
            return static_contact_force_n(
                self.cup, self.pad, squeeze, self.damage.irreversible, self.grasp.wall_squeeze_m
            )
        return self._table_push_n

    def _touches_at(self, opening_mm: float) -> bool:
        """``_resisting_force_at(opening_mm) > 0`` without solving for the force: the series contact
        pushes back exactly when the fingers squeeze (its solution is > 0 for any squeeze > 0)."""
        if self.mode is CupMode.GRASPED and self.grasp is not None:
            return self.cup.diameter_at(self.grasp.grasp_height_m()) - opening_mm * 1e-3 > 0.0
        return self._table_push_n > 0.0

    def _update_disturbance(self) -> None:
        start = self._disturbance_start_s
        push: Disturbance | None = self.scenario.disturbance
        if start is None or push is None or self.mode is not CupMode.GRASPED or self.grasp is None:
            self._disturbance_now = None
            return
        magnitude = push.force_n(self.t_s - start)
        if magnitude <= 0.0:
            self._disturbance_now = None
            return
        h = self.grasp.grasp_height_m() + push.height_offset_m
        h = min(max(h, 0.0), self.cup.height_m)
        b, u = self.cup_bottom, self.cup_axis
        radius = 0.5 * self.cup.diameter_at(h)
        c, s = math.cos(push.azimuth_rad), math.sin(push.azimuth_rad)
        # The stick meets the wall on the side it pushes from.
        point = (b[0] + u[0] * h - c * radius, b[1] + u[1] * h - s * radius, b[2] + u[2] * h)
        self._disturbance_now = DisturbanceState((c * magnitude, s * magnitude, 0.0), point)

    # --- cup on the table -------------------------------------------------------------------------------

    def _pad_frame_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Cup bottom centre and axis in the TCP frame."""
        r, t, b = self._tcp_rot, self._tcp, self.cup_bottom
        rel = _mat_t_vec(r, (b[0] - t[0], b[1] - t[1], b[2] - t[2]))
        axis = _mat_t_vec(r, self.cup_axis)
        return rel, axis

    def _step_on_table(self) -> None:
        self._table_push_n = 0.0
        t, b = self._tcp, self.cup_bottom
        if abs(t[0] - b[0]) > 0.06 or abs(t[1] - b[1]) > 0.06:
            return  # the pads are nowhere near the cup (cheap test first: this runs at 500 Hz)
        rel, axis = self._pad_frame_pose()
        psi = math.atan2(axis[0], -axis[2])
        # The would-be grasp, tested on one reused object (a fresh GraspState per step near the cup
        # costs more than the test); a real one is made when the pads close on the wall.
        probe = self._probe
        probe.px, probe.pz, probe.psi, probe.psi0 = rel[0], rel[2], psi, psi
        h = probe.grasp_height_m()
        if not contact_valid(self.cup, self.pad, probe):
            return
        if abs(axis[1]) > 0.2:
            return  # the closing axis is far from horizontal: the pads do not bracket the wall
        w = self.gripper.opening_mm * 1e-3
        diameter = self.cup.diameter_at(h)
        residual_el = 0.0
        if self._wall_memory is not None:
            # A dent left by an earlier grasp recovers with the retardation time; until then the wall
            # stands that much inside its nominal diameter (lumped on the grasp line: the cup does
            # not turn about its own axis here).
            residual_el = self._wall_memory.elastic_at(self.cup, self.t_s)
            if residual_el > 0.0:
                diameter -= self.cup.squeeze_for_force_m(residual_el, self.damage.irreversible)
        y_off = rel[1]
        near_gap = 0.5 * w - abs(y_off) - 0.5 * diameter
        if near_gap >= 0.0:
            return
        if w <= diameter:
            grasp = GraspState(px=rel[0], pz=rel[2], psi=psi, psi0=psi)
            grasp.squeeze_m = diameter - w
            resume_wall(grasp, self.cup, residual_el, self.damage.irreversible)
            self.grasp = grasp
            self.mode = CupMode.GRASPED
            self._shift_cup_along_closing_axis(-y_off)
            return
        # One finger touches first and slides the cup over the table until the other one arrives.
        self._shift_cup_along_closing_axis(-math.copysign(-near_gap, y_off))
        self._table_push_n = self.cup.table_friction * self.cup.weight_n
        self._table_push_left = y_off > 0.0  # the cup sits towards +y: the +y (left) finger pushes it

    def _shift_cup_along_closing_axis(self, distance_m: float) -> None:
        r = self._tcp_rot
        y_axis = (r[1], r[4], r[7])
        self.cup_bottom[0] += y_axis[0] * distance_m
        self.cup_bottom[1] += y_axis[1] * distance_m

    def _one_sided_contact(self) -> tuple[FingerContact, FingerContact]:
        rel, axis = self._pad_frame_pose()
        psi = math.atan2(axis[0], -axis[2])
        grasp = GraspState(px=rel[0], pz=rel[2], psi=psi, psi0=psi)
        grasp.force_n = self._table_push_n
        if self._table_push_left:
            grasp.force_left_n = self._table_push_n
        else:
            grasp.force_right_n = self._table_push_n
        return finger_contacts(self.cup, self.pad, grasp)

    # --- grasped cup --------------------------------------------------------------------------------------

    def _world_cup_pose(self, grasp: GraspState) -> None:
        r, t = self._tcp_rot, self._tcp
        ux, uz = grasp.axis()
        rel = _mat_vec(r, (grasp.px, 0.0, grasp.pz))
        self.cup_bottom = [t[0] + rel[0], t[1] + rel[1], t[2] + rel[2]]
        self.cup_axis = _mat_vec(r, (ux, 0.0, uz))

    def _lowest_point_z(self) -> float:
        # max(-1, min(1, u_z)) and max(0, ·) written out (same results, NaN included): 500 Hz.
        uz = self.cup_axis[2]
        uz = uz if uz < 1.0 else 1.0
        uz = uz if uz > -1.0 else -1.0
        horizontal = 1.0 - uz * uz
        horizontal = math.sqrt(horizontal if horizontal > 0.0 else 0.0)
        return self.cup_bottom[2] - self._half_bottom_m * horizontal

    def _step_grasped(self) -> None:
        grasp = self.grasp
        assert grasp is not None
        cup, dt = self.cup, self.dt_s
        r = self._tcp_rot
        a = self._acc
        m = cup.mass_kg
        fw = [-m * a[0], -m * a[1], m * (-GRAVITY_M_S2 - a[2])]
        # Compliant hand-off: the gels' shear compliance is in series with the table. With the cup's
        # bottom a height z above the table (z < 0: the grasp pose pressed into it), the gels carry
        # k_t z of the downward load and the table the rest, so the weight moves between table and
        # pads over a rise of W / k_t (≈ 43 µm) instead of in one step.
        k_t = self._table_shear_n_per_m
        low_z = self._lowest_point_z()
        support = max(0.0, -fw[2] - k_t * low_z)
        touching = support > 0.0
        fw[2] += support
        f_t = _mat_t_vec(r, fw)
        ux, uz = grasp.axis()
        com_h = self._com_height_m
        com_x = grasp.px + com_h * ux
        com_z = grasp.pz + com_h * uz
        fx, fy, fz = f_t
        torque = com_x * fz - com_z * fx
        push = self._disturbance_now
        if push is not None:
            fd = _mat_t_vec(r, push.force_n)
            t = self._tcp
            pd = _mat_t_vec(r, (push.point_m[0] - t[0], push.point_m[1] - t[1], push.point_m[2] - t[2]))
            fx += fd[0]
            fy += fd[1]
            fz += fd[2]
            torque += pd[0] * fd[2] - pd[2] * fd[0]
        loads = Loads(fx, fy, fz, torque)
        was_sticking = grasp.sticking
        step_grasp(
            cup,
            self.pad,
            grasp,
            self.gripper.opening_mm * 1e-3,
            loads,
            dt,
            self.damage.irreversible,
            float(self._rng.random()),
        )
        if was_sticking and not grasp.sticking:
            self.track.slip_events += 1
        self._world_cup_pose(grasp)
        gripping = grasp.force_left_n > 0.0 or grasp.force_right_n > 0.0

        # Table: a sticking grasp pressed onto it deflects the gels (the compliant load above); a
        # sliding one is stopped by it, the gels left deflected by the kinetic friction. A tilted cup
        # is set upright against it.
        bottom_z = self._lowest_point_z()
        pen = -bottom_z
        if pen > 0.0:
            v = (r[6], r[7], r[8])  # world z in the TCP frame (third row of R)
            psi_up = math.atan2(v[0], -v[2])
            if gripping and abs(grasp.psi - psi_up) > 1e-4:
                self._rotate_grasp(grasp, psi_up - grasp.psi)
                self._world_cup_pose(grasp)
                pen = -self._lowest_point_z()
            n_sum = grasp.force_left_n + grasp.force_right_n
            kinetic_pen = cup.mu_kinetic * n_sum / k_t
            static_pen = cup.mu_static * n_sum / k_t
            if not grasp.sticking or pen > static_pen:
                if grasp.sticking:
                    self.track.slip_events += 1  # pressed past the static limit within one step
                excess = pen - min(kinetic_pen, pen)
                grasp.slip_distance_m += excess
                grasp.px += v[0] * excess
                grasp.pz += v[2] * excess
                # Sliding is stopped by the table; what is left of the load (the kinetic level) is
                # inside the static limit, so the contact sticks again.
                grasp.vx = grasp.vz = grasp.omega = 0.0
                grasp.sticking = True
                self._world_cup_pose(grasp)
            touching = True
            bottom_z = self._lowest_point_z()

        self._track_grasp(grasp, touching, gripping, bottom_z)

        if not contact_valid(cup, self.pad, grasp):
            self._start_fall()
            return
        if not gripping and touching:
            self._set_down()

    @staticmethod
    def _rotate_grasp(grasp: GraspState, dpsi: float) -> None:
        c, s = math.cos(dpsi), math.sin(dpsi)
        px, pz = grasp.px, grasp.pz
        grasp.px = c * px - s * pz
        grasp.pz = s * px + c * pz
        grasp.psi += dpsi

    def _track_grasp(self, grasp: GraspState, touching: bool, gripping: bool, bottom_z: float) -> None:
        """``bottom_z``: ``_lowest_point_z()`` now."""
        track = self.track
        if gripping and not touching and bottom_z > 0.005:
            if not track.carrying:
                track.carrying = True
                track.lifted = True
                track.lift_grasp = (grasp.grasp_height_m(), grasp.lateral_offset_m(), grasp.psi)
        elif touching and track.carrying:
            track.carrying = False  # set down on the table: migration stops counting
        if track.carrying and track.lift_grasp is not None:
            h0, e0, psi0 = track.lift_grasp
            slide = math.hypot(grasp.grasp_height_m() - h0, grasp.lateral_offset_m() - e0)
            track.max_slide_m = max(track.max_slide_m, slide)
            track.max_tilt_rad = max(track.max_tilt_rad, abs(grasp.psi - psi0))
        if self._was_gripping and not gripping and track.release_height_m is None and track.lifted:
            track.release_height_m = max(0.0, bottom_z)
        self._was_gripping = gripping

    def _remember_wall(self) -> None:
        if self.grasp is not None:
            self._wall_memory = WallMemory.of(self.grasp, self.cup, self.t_s)

    def _set_down(self) -> None:
        axis = self.cup_axis
        tilt = math.acos(max(-1.0, min(1.0, axis[2])))
        fall = self.track.release_height_m or 0.0
        self._remember_wall()
        self.grasp = None
        self.cup_velocity = [0.0, 0.0, 0.0]
        if tilt > self.config.tip_tilt_rad or fall > self.config.tip_fall_height_m:
            self._tip_over()
            return
        self.cup_axis = (0.0, 0.0, 1.0)
        self.cup_bottom[2] = 0.0
        self.mode = CupMode.ON_TABLE
        self.track.landing_height_m = fall

    def _start_fall(self) -> None:
        grasp = self.grasp
        assert grasp is not None
        r = self._tcp_rot
        rel_v = _mat_vec(r, (grasp.vx, 0.0, grasp.vz))
        self.cup_velocity = [self._vel[0] + rel_v[0], self._vel[1] + rel_v[1], self._vel[2] + rel_v[2]]
        if self.track.carrying:
            self.track.lost_in_air = True
        self.track.carrying = False
        if self.track.release_height_m is None and self.track.lifted:
            self.track.release_height_m = max(0.0, self._lowest_point_z())
        self._fall_start_z = max(0.0, self._lowest_point_z())
        self._remember_wall()
        self.grasp = None
        self.mode = CupMode.FALLING

    def _step_falling(self) -> None:
        dt = self.dt_s
        v = self.cup_velocity
        v[2] -= GRAVITY_M_S2 * dt
        b = self.cup_bottom
        b[0] += v[0] * dt
        b[1] += v[1] * dt
        b[2] += v[2] * dt
        if self._lowest_point_z() <= 0.0:
            axis = self.cup_axis
            tilt = math.acos(max(-1.0, min(1.0, axis[2])))
            self.track.landing_height_m = self._fall_start_z
            if self._fall_start_z > self.config.tip_fall_height_m or tilt > self.config.tip_tilt_rad:
                self._tip_over()
            else:
                self.cup_axis = (0.0, 0.0, 1.0)
                b[2] = 0.0
                self.mode = CupMode.ON_TABLE
            self.cup_velocity = [0.0, 0.0, 0.0]

    def _tip_over(self) -> None:
        # The cup rolls onto its side; the axis lies on the table in the direction it was moving/leaning.
        axis = self.cup_axis
        heading = (
            math.atan2(axis[1], axis[0])
            if math.hypot(axis[0], axis[1]) > 1e-6
            else float(self._rng.uniform(-math.pi, math.pi))
        )
        self.cup_axis = (math.cos(heading), math.sin(heading), 0.0)
        self.cup_bottom[2] = 0.5 * self.cup.bottom_diameter_m
        self.mode = CupMode.TIPPED
        self.grasp = None
