"""Physics of the simulated station against hand-computed cases (cup wall, friction, slip, damage,
gripper, arm, kinematics) and the world's pick-and-place bookkeeping."""

from __future__ import annotations

import math
import struct
from dataclasses import replace

import numpy as np
import pytest

from controller.hardware import JointLimits
from controller.sim import kinematics as K
from controller.sim.arm import ArmConfig, ArmSim
from controller.sim.contact import (
    GraspState,
    Loads,
    PadConfig,
    contact_valid,
    squeeze_for_contact_force_m,
    static_contact_force_n,
    step_grasp,
)
from controller.sim.cup import GRAVITY_M_S2, PAPER_CUP, PLASTIC_CUP, DamageState, time_to_irreversible_s
from controller.sim.gripper import GripperConfig, GripperSim
from controller.sim.outcome import Outcome, judge_outcome
from controller.sim.scenario import sample_scenario
from controller.sim.world import CupMode, SimWorld

CUP = replace(PLASTIC_CUP, relaxation_fraction=0.0)
"""The friction cases below are computed by hand without the wall's stress relaxation (tested apart)."""
PAD = PadConfig()
DT = 0.002


# --- the cup ------------------------------------------------------------------------------------


def test_wall_law_is_the_documented_stiffening_cubic():
    k0, ds = CUP.stiffness_n_per_m, CUP.stiffening_m
    for squeeze_mm in (0.5, 1.0, 2.0, 3.5, 5.0):
        d = squeeze_mm * 1e-3
        assert CUP.elastic_force_n(d) == pytest.approx(k0 * d * (1 + (d / ds) ** 2))
        assert CUP.squeeze_for_force_m(CUP.elastic_force_n(d)) == pytest.approx(d, rel=1e-9)
    # Hand values for the plastic cup: 2 mm → 0.22 * 1.16 = 0.2552 N; 5 mm → 1.1 N.
    assert CUP.elastic_force_n(0.002) == pytest.approx(0.2552, abs=1e-4)
    assert CUP.elastic_force_n(0.005) == pytest.approx(1.10, abs=1e-3)
    # Nonlinear: doubling the squeeze more than doubles the force.
    assert CUP.elastic_force_n(0.004) > 2.2 * CUP.elastic_force_n(0.002)
    assert CUP.elastic_force_n(0.0) == 0.0 and CUP.wall_force_n(-0.001, 1.0) == 0.0
    assert CUP.wall_force_n(0.001, -10.0) == 0.0  # damping never pulls
    # The paper cup is stiffer with a larger force margin.
    assert PAPER_CUP.elastic_force_n(0.002) > 2.5 * CUP.elastic_force_n(0.002)
    assert PAPER_CUP.visible_deformation_n > 2 * CUP.visible_deformation_n


def test_min_hold_force_is_weight_over_two_mu():
    expected = 0.0035 * 9.81 / (2 * 0.7)
    assert CUP.min_hold_force_n() == pytest.approx(expected)
    assert CUP.min_hold_force_n(2.0) == pytest.approx(0.0035 * 11.81 / 1.4)


def test_damage_only_after_sustained_high_load():
    # dD/dt = ((N - 0.6) / 0.3)^2 / 2 s: 0.9 N takes 2.0 s, 1.2 N takes 0.5 s, <= 0.6 N never.
    assert time_to_irreversible_s(CUP, 0.9) == pytest.approx(2.0)
    assert time_to_irreversible_s(CUP, 1.2) == pytest.approx(0.5)
    assert math.isinf(time_to_irreversible_s(CUP, 0.55))

    def hold(force_n: float, seconds: float) -> DamageState:
        state = DamageState()
        for _ in range(round(seconds / DT)):
            state.update(CUP, force_n, DT)
        return state

    assert not hold(0.9, 1.9).irreversible
    assert hold(0.9, 2.1).irreversible
    assert not hold(0.55, 60.0).irreversible
    brief = hold(1.2, 0.3)
    assert not brief.irreversible and brief.max_force_n == pytest.approx(1.2)
    assert brief.visible  # 0.3 s above 0.5 N is a visible dent
    assert not hold(0.6, 0.1).visible  # too short to show on video
    assert not hold(0.45, 10.0).visible


# --- grasp friction -------------------------------------------------------------------------------


def _grasp(height_m: float = 0.04) -> GraspState:
    # Tool pointing straight down: the cup's "up" is -z, the bottom centre sits height_m below (+z).
    g = GraspState(px=0.0, pz=height_m, psi=0.0, psi0=0.0)
    g.squeeze_m = 0.0
    return g


def _opening_for(force_n: float, cup=CUP, height_m: float = 0.04) -> float:
    # Wall and both gels in series: the opening is the wall's squeeze plus each gel's 2·N/k_gel.
    return cup.diameter_at(height_m) - squeeze_for_contact_force_m(cup, PAD, force_n)


def _gravity(cup=CUP) -> Loads:
    return Loads(0.0, 0.0, cup.mass_kg * GRAVITY_M_S2, 0.0)


def _run(grasp: GraspState, opening_m: float, loads: Loads, seconds: float, cup=CUP) -> None:
    grasp.squeeze_m = cup.diameter_at(grasp.grasp_height_m()) - opening_m
    for _ in range(round(seconds / DT)):
        step_grasp(cup, PAD, grasp, opening_m, loads, DT, False, 0.5)


def test_grasp_holds_just_above_min_force():
    n_min = CUP.min_hold_force_n()
    g = _grasp()
    _run(g, _opening_for(1.05 * n_min), _gravity(), 0.5)
    assert g.sticking and g.slip_distance_m == 0.0 and g.grasp_height_m() == pytest.approx(0.04)
    assert g.force_left_n == pytest.approx(1.05 * n_min, rel=1e-6)
    # Friction carries exactly the weight while sticking.
    assert g.friction_z_n == pytest.approx(-CUP.mass_kg * GRAVITY_M_S2)


def test_slip_below_min_force_on_a_cylinder_accelerates_at_g_minus_friction():
    cylinder = replace(CUP, top_diameter_m=CUP.bottom_diameter_m)  # no taper: nothing arrests the slip
    n = 0.8 * cylinder.min_hold_force_n()
    g = _grasp()
    _run(g, _opening_for(n, cylinder), _gravity(cylinder), 0.1, cylinder)
    assert not g.sticking
    expected_accel = GRAVITY_M_S2 - 2 * cylinder.mu_kinetic * n / cylinder.mass_kg
    assert g.vz == pytest.approx(expected_accel * 0.1, rel=0.03)
    assert g.grasp_height_m() > 0.04  # the cup moved down: the pads now touch it higher up
    _run(g, _opening_for(n, cylinder), _gravity(cylinder), 1.0, cylinder)
    assert not contact_valid(cylinder, PAD, g)  # slid out past the rim: a drop


def test_slip_on_the_tapered_cup_wedges_itself_again():
    n_min = CUP.min_hold_force_n()
    g = _grasp()
    start = 0.95 * n_min
    opening = _opening_for(start)
    _run(g, opening, _gravity(), 1.0)
    assert g.sticking and g.slip_distance_m > 0.0
    assert g.force_left_n >= n_min * 0.999

    # Sliding down by Δh widens the grasped diameter by 2·tan(taper)·Δh. The slip must at least
    # cover the extra squeeze N_min needs; while sliding, kinetic friction balances the weight only at
    # N_k = m g / (2 μ_k), and a mass on that rising "spring" stops at most twice as far (from rest).
    def slide_to(force_n: float) -> float:
        extra = squeeze_for_contact_force_m(CUP, PAD, force_n) - squeeze_for_contact_force_m(CUP, PAD, start)
        return extra / (2 * CUP.taper_slope)

    n_k = CUP.mass_kg * GRAVITY_M_S2 / (2 * CUP.mu_kinetic)
    slid = g.grasp_height_m() - 0.04
    assert slide_to(n_min) * 0.999 <= slid <= 2.05 * slide_to(n_k)
    assert slid > slide_to(n_k)  # it did pass the kinetic equilibrium


def test_torsion_against_soft_finger_friction():
    n = 0.2
    r_eff = PAD.torsion_radius_m(n)
    assert r_eff == pytest.approx((2 / 3) * math.sqrt(PAD.patch_width_m * PAD.patch_length_m), rel=0.1)
    capacity = CUP.mu_static * 2 * n * r_eff
    g = _grasp()
    _run(g, _opening_for(n), Loads(0.0, 0.0, 0.0, 0.9 * capacity), 0.3)
    assert g.sticking and g.psi == 0.0
    g = _grasp()
    _run(g, _opening_for(n), Loads(0.0, 0.0, 0.0, 1.1 * capacity), 0.3)
    assert not g.sticking and g.psi > 0.0
    # Combined load inside each limit alone but outside the elliptical limit surface slips.
    g = _grasp()
    f = 0.8 * CUP.mu_static * 2 * n
    _run(g, _opening_for(n), Loads(f, 0.0, 0.0, 0.8 * capacity), 0.05)
    assert not g.sticking


def test_load_along_the_closing_axis_shifts_force_between_fingers():
    g = _grasp()
    _run(g, _opening_for(0.2), Loads(0.0, 0.1, 0.0, 0.0), 0.01)
    assert g.force_left_n == pytest.approx(0.25, rel=1e-3)
    assert g.force_right_n == pytest.approx(0.15, rel=1e-3)


# --- gripper and arm --------------------------------------------------------------------------------


def test_gripper_first_order_lag_speed_limit_and_effort_stop():
    cfg = GripperConfig.ideal()
    g = GripperSim(cfg, np.random.default_rng(0), initial_mm=50.0)
    g.command(49.0, 1.0)
    steps = round(cfg.time_constant_s / DT)
    for _ in range(steps):
        g.step(DT, lambda _w: 0.0)
    assert 50.0 - g.opening_mm == pytest.approx(1.0 - math.exp(-1.0), abs=0.03)
    g = GripperSim(cfg, np.random.default_rng(0), initial_mm=70.0)
    g.command(0.0, 1.0)
    g.step(DT, lambda _w: 0.0)
    assert 70.0 - g.opening_mm == pytest.approx(cfg.max_speed_mm_s * DT)
    # A weak effort limit stops the fingers where the wall pushes back with effort / lever.
    g = GripperSim(cfg, np.random.default_rng(0), initial_mm=60.0)
    effort = 0.005  # N·m → 0.1 N at the fingers
    g.command(40.0, effort)
    wall_mm = 57.0

    def wall(opening_mm: float) -> float:
        return CUP.elastic_force_n((wall_mm - opening_mm) * 1e-3)

    for _ in range(2000):
        g.step(DT, wall)
    stop_mm = wall_mm - 1e3 * CUP.squeeze_for_force_m(effort / cfg.effort_lever_m)
    assert g.blocked and g.opening_mm == pytest.approx(stop_mm, abs=0.1)
    assert g.measured_effort_nm(wall(g.opening_mm)) == pytest.approx(effort, abs=0.05)


def test_arm_respects_velocity_and_acceleration_limits():
    cfg = ArmConfig()
    arm = ArmSim(cfg, (0.0, 1.2, -1.1, 0.0, 0.9, 0.0))
    arm.command((1.5, 1.2, -1.1, 0.0, 0.9, 0.0))
    prev_v = 0.0
    peak = 0.0
    for _ in range(2000):
        arm.step(DT)
        v = arm.qd[0]
        assert abs(v) <= cfg.max_velocity_rad_s[0] + 1e-9
        assert abs(v - prev_v) <= cfg.max_accel_rad_s2[0] * DT + 1e-9
        prev_v = v
        peak = max(peak, abs(v))
    assert peak == pytest.approx(cfg.max_velocity_rad_s[0])
    assert arm.q[0] == pytest.approx(1.5, abs=1e-6)
    assert arm.step(DT) is False  # settled exactly: nothing moves any more


# --- kinematics ---------------------------------------------------------------------------------------


def test_forward_kinematics_matches_the_sdk_zero_pose_and_fast_path():
    flange = K.link_frames([0.0] * 6)[-1]
    assert flange[:3, 3] * 1e3 == pytest.approx([56.128, 0.0, 213.266], abs=1e-3)
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(-1.0, 1.0, 6)
        slow = K.tcp_pose(q)
        rot, pos = K.tcp_fast(q)
        assert np.allclose(np.asarray(rot).reshape(3, 3), slow.rotation, atol=1e-12)
        assert np.allclose(pos, slow.position_m, atol=1e-12)


def test_written_out_tcp_kinematics_are_bit_identical_to_the_link_loop():
    # The physics uses the written-out form, the cameras the loop that also gives the origins:
    # the same operations in the same order, so the same bits (signed zeros included).
    rng = np.random.default_rng(11)
    for k in range(2000):
        q = rng.uniform(-3.2, 3.2, 6).tolist()
        if k % 4 == 0:
            q[int(rng.integers(6))] = [0.0, -0.0, math.pi / 2, -math.pi][k % 3]
        origins: list[tuple[float, float, float]] = []
        written_out, loop = K.tcp_fast(q), K.tcp_fast(q, origins)
        assert struct.pack("12d", *written_out[0], *written_out[1]) == struct.pack("12d", *loop[0], *loop[1])
        assert len(origins) == 6


def test_link_frames_are_the_matrices_of_the_dh_rows():
    # Built from one flat list: bit for bit the products of the nested-row matrices.
    rng = np.random.default_rng(12)
    for _ in range(200):
        q = rng.uniform(-3.2, 3.2, 6)
        t = np.eye(4)
        for i, frame in enumerate(K.link_frames(q)):
            th = q[i] + K.DH_THETA_OFFSET_RAD[i]
            alpha = K.DH_ALPHA_RAD[i]
            ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(alpha), math.sin(alpha)
            a, d = K.DH_A_M[i], K.DH_D_M[i]
            t = t @ np.array([[ct, -st, 0.0, a], [st * ca, ct * ca, -sa, -sa * d],
                              [st * sa, ct * sa, ca, ca * d], [0.0, 0.0, 0.0, 1.0]])
            assert frame.tobytes() == t.tobytes()
        # Continued from a pose that shares the first joints (the IK's Jacobian): the same bits.
        full = K.link_frames(q)
        for first in range(1, 6):
            moved = q.copy()
            moved[first] += 1e-6
            tail = K.link_frames(moved, first, full[first - 1])
            assert [f.tobytes() for f in tail] == [f.tobytes() for f in K.link_frames(moved)[first:]]


def test_inverse_kinematics_round_trip_with_j4_held():
    limits = JointLimits()
    rotation = K.top_down_rotation(math.pi / 2)
    q = K.solve_ik(
        (0.3, 0.0, 0.05), rotation, (0.0, 1.2, -1.0, 0.0, 0.8, 0.0), limits.lower_rad, limits.upper_rad
    )
    pose = K.tcp_pose(q)
    assert pose.position_m == pytest.approx([0.3, 0.0, 0.05], abs=2e-4)
    assert pose.rotation[:, 2] == pytest.approx([0.0, 0.0, -1.0], abs=2e-3)
    assert q[3] == 0.0
    with pytest.raises(K.IKError):
        K.solve_ik((1.5, 0.0, 0.05), rotation, q, limits.lower_rad, limits.upper_rad, max_iterations=30)


# --- world ----------------------------------------------------------------------------------------------


def _pick_and_place(squeeze_mm: float, seed: int = 0):
    scenario = sample_scenario(seed)
    world = SimWorld(scenario, seed=seed)
    limits = JointLimits()
    pitch = math.radians(15.0)

    def rotation(x: float, y: float) -> np.ndarray:
        az = math.atan2(y, x)
        yv = np.array([-math.sin(az), math.cos(az), 0.0])
        zv = np.array([math.cos(az) * math.sin(pitch), math.sin(az) * math.sin(pitch), -math.cos(pitch)])
        return np.column_stack([np.cross(yv, zv), yv, zv])

    q = list(world.arm.q)

    def move(x: float, y: float, z: float, seconds: float) -> None:
        nonlocal q
        q = list(K.solve_ik((x, y, z), rotation(x, y), q, limits.lower_rad, limits.upper_rad))
        world.command_joints(q)
        world.advance_to(world.t_s + seconds)

    h = 0.045
    cx, cy = scenario.cup_x_m, scenario.cup_y_m
    move(cx, cy, h + 0.07, 2.0)
    move(cx, cy, h, 1.5)
    world.command_gripper(1e3 * scenario.cup.diameter_at(h) - squeeze_mm, 1.0)
    world.advance_to(world.t_s + 1.0)
    move(cx, cy, h + 0.06, 1.0)
    move(scenario.place_x_m, scenario.place_y_m, h + 0.06, 1.5)
    move(scenario.place_x_m, scenario.place_y_m, h - 0.001, 1.0)
    world.command_gripper(70.0, 1.0)
    world.advance_to(world.t_s + 0.6)
    move(scenario.place_x_m, scenario.place_y_m, h + 0.08, 1.0)
    return world


def test_world_pick_and_place_with_a_sound_grasp_is_stable():
    world = _pick_and_place(squeeze_mm=3.0)
    assert world.mode is CupMode.ON_TABLE and world.track.lifted
    assert world.cup_bottom[0] == pytest.approx(world.scenario.place_x_m, abs=0.01)
    assert world.cup_bottom[1] == pytest.approx(world.scenario.place_y_m, abs=0.01)
    outcome = judge_outcome(world)
    assert outcome.label is Outcome.STABLE, outcome.reasons
    # 3 mm of total squeeze: ≈ 1.9 mm in the wall and 1.15 mm in the two gels, ≈ 0.24 N.
    assert outcome.max_force_n == pytest.approx(static_contact_force_n(world.cup, PAD, 0.003), rel=0.15)
    assert 0.2 < outcome.max_force_n < 0.5 and not outcome.deformed


def test_world_without_grip_leaves_the_cup_and_squeezing_hard_deforms_it():
    # The fingers stay wider than the rim: lifting cannot catch the tapered wall either.
    missed = _pick_and_place(squeeze_mm=-11.0)
    assert not missed.track.lifted
    assert judge_outcome(missed).label is Outcome.DROP
    crushed = _pick_and_place(squeeze_mm=10.0)  # ≈ 1.05 N with the gels in series
    outcome = judge_outcome(crushed)
    assert outcome.deformed and outcome.label is Outcome.LOOSE
    assert "irreversible_deformation" in outcome.reasons
