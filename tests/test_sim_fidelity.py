"""Simulator fidelity (issue 14): compliant table hand-off, paired seeds, and each added mechanic
against a hand-computed case (gels in series with the wall, wall relaxation, gripper play, stream
jitter and drops, cup and gel scatter, the human's slip corroboration)."""

from __future__ import annotations

import math
import threading
from dataclasses import replace

import numpy as np
import pytest

from controller.hardware import JointLimits
from controller.sim import kinematics as K
from controller.sim.cameras import CameraConfig, SceneRenderer
from controller.sim.contact import (
    GraspState,
    Loads,
    PadConfig,
    WallMemory,
    free_wall_elastic_n,
    squeeze_for_contact_force_m,
    static_contact_force_n,
    step_grasp,
)
from controller.sim.cup import GRAVITY_M_S2, PLASTIC_CUP
from controller.sim.devices import CachedGelRenderer, FrameStream, contact_state
from controller.sim.episode import EpisodeConfig, EpisodeRunner
from controller.sim.gripper import GripperConfig, GripperSim
from controller.sim.operators import HumanButtonModel, HumanModelConfig, OperatorView, ScriptedOperator
from controller.sim.scenario import CupVariation, GelState, SceneVariation, sample_scenario
from controller.sim.seeds import Stream, episode_rng
from controller.sim.tactile_render import RendererConfig
from controller.sim.timing import StreamTiming
from controller.sim.world import HOME_JOINTS_RAD, CupMode, SimWorld
from controller.tactile import TactileConfig, TactileProcessor, calibrate
from controller.teleop import ButtonPanel, TeleopConfig
from controller.types import ControlMode, Frame

PAD = PadConfig()
DT = 0.002


# --- compliant table hand-off -------------------------------------------------------------------------


def _min_jerk(s: float) -> float:
    s = min(1.0, max(0.0, s))
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


class _HandOff:
    """A world with a sound grasp on the cup standing on the table, the tactile pipeline on the left
    pad, and a hand moved like the scripted operator (IK waypoints joined by a min-jerk segment in
    joint space, sent at 30 Hz), without tremor."""

    def __init__(self, seed: int = 0) -> None:
        scenario = sample_scenario(seed, variation=SceneVariation.none())
        self.world = SimWorld(scenario, seed=seed)
        self.limits = JointLimits()
        self.pitch = math.radians(15.0)
        self.q = list(self.world.arm.q)
        self.renderer = CachedGelRenderer(RendererConfig(), seed=3)
        config = TactileConfig()
        blank = contact_state(self.world.contacts()[0], PAD, mirror=False)
        frames = [Frame(self.renderer.render(blank, i), i, i / 30) for i in range(30)]
        self.processor = TactileProcessor(calibrate(frames, config, "left"), config)
        self.seq = 100
        self.h = 0.045
        self.cx, self.cy = scenario.cup_x_m, scenario.cup_y_m
        self._move_to(self.cx, self.cy, self.h + 0.07, 2.0)
        self._move_to(self.cx, self.cy, self.h, 1.5)
        self.world.command_gripper(1e3 * scenario.cup.diameter_at(self.h) - 3.0, 1.0)
        self.world.advance_to(self.world.t_s + 1.0)

    def _solve(self, x: float, y: float, z: float) -> list[float]:
        az = math.atan2(y, x)
        yv = np.array([-math.sin(az), math.cos(az), 0.0])
        zv = np.array([math.cos(az) * math.sin(self.pitch), math.sin(az) * math.sin(self.pitch),
                       -math.cos(self.pitch)])
        rotation = np.column_stack([np.cross(yv, zv), yv, zv])
        return list(K.solve_ik((x, y, z), rotation, self.q, self.limits.lower_rad, self.limits.upper_rad))

    def _move_to(self, x: float, y: float, z: float, seconds: float) -> None:
        self.q = self._solve(x, y, z)
        self.world.command_joints(self.q)
        self.world.advance_to(self.world.t_s + seconds)

    def segment(self, z_to: float, seconds: float) -> tuple[list[bool], list[float]]:
        """Move to ``z_to`` over ``seconds``; per 30 Hz frame: pipeline slip flag, true shear (px);
        ``self.tcp_z`` collects the TCP height at each frame."""
        start = list(self.q)
        end = self._solve(self.cx, self.cy, z_to)
        flags, shear = [], []
        self.tcp_z = [self.world.tcp_position_m[2]]
        t0 = self.world.t_s
        for k in range(1, round(seconds * 30) + 12):
            s = _min_jerk(k / 30 / seconds)
            self.world.command_joints([a + s * (b - a) for a, b in zip(start, end, strict=True)])
            self.world.advance_to(t0 + k / 30)
            left = self.world.contacts()[0]
            state = contact_state(left, PAD, mirror=False)
            self.seq += 1
            metrics = self.processor.process(Frame(self.renderer.render(state, self.seq), self.seq, 0.0))
            flags.append(bool(metrics.slip))
            shear.append(math.hypot(state.shear_x_px, state.shear_y_px))
            self.tcp_z.append(self.world.tcp_position_m[2])
        self.q = end
        return flags, shear


def test_table_hand_off_moves_the_weight_with_the_hand_not_in_one_step():
    rig = _HandOff()
    world = rig.world
    assert world.mode is CupMode.GRASPED and world.grasp is not None
    _, shear = rig.segment(rig.h + 0.06, 0.9)  # the operator's lift: 5-8 cm in 0.7-1.1 s
    assert world.track.lifted and world.track.slip_events == 0  # the cup stuck throughout
    # Hanging, each gel carries half the weight: (m g / 2) / k_shear = 43 µm ≈ 0.57 px.
    hanging_px = 0.5 * world.cup.weight_n / PAD.shear_stiffness_n_per_m / PAD.metres_per_px
    assert shear[-1] == pytest.approx(hanging_px, rel=0.1)
    # While the table still carries part of the weight the gel moves with the hand: no frame's shear
    # change exceeds the hand's rise in that frame (the binary table of before put all 0.57 px into
    # one frame whatever the speed).
    steps = np.abs(np.diff([0.0, *shear]))
    rise_px = np.diff(rig.tcp_z) / PAD.metres_per_px
    transfer = [k for k, step in enumerate(steps) if step > 0.02]
    assert len(transfer) >= 2 and steps.max() < 0.8 * hanging_px
    for k in transfer[:-1]:
        assert steps[k] <= rise_px[k] * 1.1 + 0.02


def test_a_gentle_hand_off_raises_no_slip_flag_while_the_cup_sticks():
    rig = _HandOff()
    world = rig.world
    flags_up, shear_up = rig.segment(rig.h + 0.01, 1.5)  # a careful 1 cm lift
    assert world.track.lifted and world.track.slip_events == 0
    assert np.abs(np.diff([0.0, *shear_up])).max() < 0.3 and not any(flags_up)
    # Touch-down, stopping at the first table contact: the table takes the weight back smoothly.
    z_touch = world.tcp_position_m[2] - world._lowest_point_z()
    flags_down, shear_down = rig.segment(z_touch, 1.0)
    assert world.track.slip_events == 0
    assert np.abs(np.diff(shear_down)).max() < 0.3 and not any(flags_down)
    assert shear_down[-1] < 0.5 * shear_up[-1]  # the table carries (most of) the weight again


def test_pressing_a_stuck_cup_onto_the_table_loads_the_gels_until_it_slips():
    rig = _HandOff()
    world = rig.world
    grasp = world.grasp
    assert grasp is not None
    # Lowered 0.2 mm while sticking, the gels (2 × k_shear = 800 N/m) push the cup down with 0.16 N:
    # within μs ΣN (0.7 × ≈ 0.41 N) the cup keeps sticking, the gels deflected by the full 0.2 mm.
    z0 = world.tcp_position_m[2]
    rig.segment(z0 - 0.0002, 0.5)
    assert grasp.sticking and world.track.slip_events == 0
    assert -world._lowest_point_z() == pytest.approx(0.0002, abs=0.00001)
    assert math.hypot(grasp.friction_x_n, grasp.friction_z_n) == pytest.approx(
        2 * PAD.shear_stiffness_n_per_m * 0.0002, rel=0.05)
    # 2 mm down is far beyond the static limit: the cup slides up the pads and the gels stay loaded
    # at the kinetic level μk ΣN / (2 k_shear).
    rig.segment(z0 - 0.002, 0.5)
    assert world.track.slip_events >= 1
    n_sum = grasp.force_left_n + grasp.force_right_n
    kinetic_pen = world.cup.mu_kinetic * n_sum / (2 * PAD.shear_stiffness_n_per_m)
    static_pen = world.cup.mu_static * n_sum / (2 * PAD.shear_stiffness_n_per_m)
    assert kinetic_pen * 0.9 <= -world._lowest_point_z() <= static_pen * 1.1


# --- paired seeds -------------------------------------------------------------------------------------


def test_the_scene_does_not_depend_on_the_mode():
    for seed in (0, 7):
        assert sample_scenario(seed, disturbance=True) == sample_scenario(seed, disturbance=True)
        # The push is drawn from its own stream: switching it on leaves the rest of the scene alone.
        assert replace(sample_scenario(seed, disturbance=True), disturbance=None) == sample_scenario(seed)
        operators = [
            ScriptedOperator(sample_scenario(seed), mode, TeleopConfig(), JointLimits(), HOME_JOINTS_RAD,
                             episode_rng(seed, Stream.OPERATOR_PATH),
                             human_rng=episode_rng(seed, Stream.OPERATOR_NOISE))
            for mode in (ControlMode.REFLEX, ControlMode.MANUAL)
        ]
        a, b = operators
        assert a._waypoints == b._waypoints and a._durations == b._durations
        assert a.grasp_height_m == b.grasp_height_m and a._tremor == b._tremor
    assert sample_scenario(0) != sample_scenario(1)


def test_paired_seeds_give_the_same_episode_until_the_modes_differ():
    def approach(mode: ControlMode) -> list[tuple]:
        runner = EpisodeRunner(EpisodeConfig(mode=mode, seed=11, render_images=False))
        out = []
        for record in runner.frames():
            if record.phase not in ("approach", "descend"):
                break
            # The arm and the hand; the gripper differs by design (manual mode's buttons start from
            # the measured opening, the reflex from its open position).
            out.append((record.state[:6], record.leader.joints_rad, record.images["tactile_left"].seq))
        return out

    reflex, manual = approach(ControlMode.REFLEX), approach(ControlMode.MANUAL)
    assert len(reflex) > 60 and reflex == manual


# --- gels in series with the wall -----------------------------------------------------------------


def test_gels_in_series_with_the_wall_hand_computed():
    cup = replace(PLASTIC_CUP, relaxation_fraction=0.0)
    # The gel's normal stiffness is the dimple the renderer draws: 0.20 × 12 mm per newton.
    depth_m_per_n = RendererConfig().indent_depth_per_n * 0.5 * PAD.width_m
    assert 1.0 / PAD.normal_stiffness_n_per_m == pytest.approx(depth_m_per_n, rel=0.01)
    # δ_total = δ_wall + 2 N / k_gel: at 0.25 N the wall takes 2.16 mm and each gel 0.60 mm.
    wall = cup.squeeze_for_force_m(0.25)
    assert squeeze_for_contact_force_m(cup, PAD, 0.25) == pytest.approx(wall + 2 * 0.25 / 417.0, rel=1e-3)
    total = wall + 2 * 0.25 / PAD.normal_stiffness_n_per_m
    assert static_contact_force_n(cup, PAD, total) == pytest.approx(0.25, rel=1e-6)
    # The grasp reaches it from rest (damping only acts on the rate).
    g = GraspState(px=0.0, pz=0.04, psi=0.0)
    opening = cup.diameter_at(0.04) - total
    for _ in range(200):
        step_grasp(cup, PAD, g, opening, Loads(0.0, 0.0, 0.0, 0.0), DT, False, 0.5)
    assert g.force_n == pytest.approx(0.25, rel=1e-4) and g.wall_squeeze_m == pytest.approx(wall, rel=1e-4)
    # Series compliance: one 2 mm step of the fingers adds far less force than on the bare wall.
    assert static_contact_force_n(cup, PAD, 0.002) < 0.7 * cup.elastic_force_n(0.002)


def test_wall_relaxes_under_a_held_squeeze():
    stiff_gel = replace(PAD, normal_stiffness_n_per_m=1e9)  # the whole squeeze in the wall
    cup = PLASTIC_CUP
    g_frac, tau = cup.relaxation_fraction, cup.relaxation_time_s
    squeeze = 0.002
    n0 = cup.elastic_force_n(squeeze)
    g = GraspState(px=0.0, pz=0.04, psi=0.0)
    opening = cup.diameter_at(0.04) - squeeze
    forces = {}
    for k in range(1, round(5 * tau / DT) + 1):
        step_grasp(cup, stiff_gel, g, opening, Loads(0.0, 0.0, 0.0, 0.0), DT, False, 0.5)
        forces[k] = g.force_n
    assert forces[1] == pytest.approx(n0, rel=1e-3)
    # Standard linear solid: N(t) = N_el (1 − g + g e^(−t/τ)).
    for t in (tau, 5 * tau):
        expected = n0 * (1 - g_frac + g_frac * math.exp(-t / tau))
        assert forces[round(t / DT)] == pytest.approx(expected, rel=0.01)
    # Released, nothing pulls: the force is zero at once.
    step_grasp(cup, stiff_gel, g, cup.diameter_at(0.04) + 0.001, Loads(0.0, 0.0, 0.0, 0.0), DT, False, 0.5)
    assert g.force_n == 0.0


def test_released_wall_recovers_with_the_retardation_time_hand_computed():
    # Standard linear solid, no damping, the whole squeeze in the wall: squeezed by δ for t_h, the
    # wall carries N_el (1 − g + g e^(−t_h/τ)); released, it springs back at once to a residual dent
    # of N_el' = g N_el (1 − e^(−t_h/τ)) and recovers that as e^(−(1 − g) t / τ).
    stiff_gel = replace(PAD, normal_stiffness_n_per_m=1e9)
    cup = replace(PLASTIC_CUP, damping_ns_per_m=0.0)
    g_frac, tau = cup.relaxation_fraction, cup.relaxation_time_s
    assert cup.recovery_time_s == pytest.approx(tau / (1 - g_frac))
    squeeze, t_hold, t_free = 0.003, 2.0, 1.5
    n_el = cup.elastic_force_n(squeeze)
    d = cup.diameter_at(0.04)
    no_load = Loads(0.0, 0.0, 0.0, 0.0)
    g = GraspState(px=0.0, pz=0.04, psi=0.0)
    for _ in range(round(t_hold / DT)):
        step_grasp(cup, stiff_gel, g, d - squeeze, no_load, DT, False, 0.5)
    assert g.force_n == pytest.approx(n_el * (1 - g_frac + g_frac * math.exp(-t_hold / tau)), rel=0.01)
    step_grasp(cup, stiff_gel, g, d + 0.005, no_load, DT, False, 0.5)  # fingers wide open
    residual = g_frac * n_el * (1 - math.exp(-t_hold / tau))  # 0.090 N of a 0.451 N squeeze
    assert g.force_n == 0.0
    assert g.elastic_n == pytest.approx(residual, rel=0.01)
    assert g.wall_squeeze_m == pytest.approx(cup.squeeze_for_force_m(residual), rel=0.01)
    for _ in range(round(t_free / DT) - 1):
        step_grasp(cup, stiff_gel, g, d + 0.005, no_load, DT, False, 0.5)
    recovered = residual * math.exp(-t_free / cup.recovery_time_s)
    assert g.elastic_n == pytest.approx(recovered, rel=0.01)
    assert WallMemory.of(g, cup, 7.0).elastic_at(cup, 7.0 + 1.0) == pytest.approx(
        recovered * math.exp(-1.0 / cup.recovery_time_s), rel=1e-3)
    # Fingers closing to less than the dent that is left do not touch the wall.
    dent = cup.squeeze_for_force_m(recovered)
    step_grasp(cup, stiff_gel, g, d - 0.8 * dent, no_load, DT, False, 0.5)
    assert g.force_n == 0.0
    # Closing back to δ: the instantaneous stiffness acts on the squeeze beyond the dent, N_el(δ) −
    # N_el(dent), less than the fresh wall's N_el(δ) (a wall that had snapped back gives that).
    step_grasp(cup, stiff_gel, g, d - squeeze, no_load, DT, False, 0.5)
    expected = n_el - cup.elastic_force_n(dent)
    assert g.force_n == pytest.approx(expected, rel=0.01) and g.force_n < 0.9 * n_el
    fresh = GraspState(px=0.0, pz=0.04, psi=0.0)
    step_grasp(cup, stiff_gel, fresh, d - squeeze, no_load, DT, False, 0.5)
    assert fresh.force_n == pytest.approx(n_el, rel=1e-3)
    # Long after (5 retardation times) the wall is as good as new.
    assert free_wall_elastic_n(cup, residual, 5 * cup.recovery_time_s) < 0.01 * residual


def test_a_regrasp_after_set_down_finds_the_wall_still_dented():
    rig = _HandOff()
    world = rig.world
    grasp = world.grasp
    assert grasp is not None and world.mode is CupMode.GRASPED
    cup = world.cup
    diameter = cup.diameter_at(rig.h)
    world.command_gripper(1e3 * diameter - 5.5, 1.0)  # ≈ 0.45 N, held 2 s
    world.advance_to(world.t_s + 2.0)
    released = cup.relaxation_fraction * grasp.elastic_n - grasp.relaxation_n
    assert released > 0.05
    world.command_gripper(1e3 * diameter + 6.0, 1.0)
    t_open = world.t_s
    world.advance_to(t_open + 0.5)
    assert world.mode is CupMode.ON_TABLE and world._wall_memory is not None
    memory = world._wall_memory
    # The wall recovered freely from the instant the fingers let go (within the 0.5 s of opening).
    age = memory.released_at_s - t_open
    assert 0.0 < age < 0.3
    assert memory.elastic_n == pytest.approx(released * math.exp(-age / cup.recovery_time_s), rel=0.05)
    # Closing again 1 s later: contact starts only once the fingers pass the recovered dent.
    world.advance_to(world.t_s + 1.0)
    world.command_gripper(1e3 * diameter - 3.0, 1.0)
    while world.mode is not CupMode.GRASPED:
        before_m = world.gripper.opening_mm * 1e-3
        world.step()
    after_m = world.gripper.opening_mm * 1e-3
    residual = memory.elastic_n * math.exp(-(world.t_s - memory.released_at_s) / cup.recovery_time_s)
    dent = cup.squeeze_for_force_m(residual)
    assert dent > 0.0004
    # The step that found contact is the one whose fingers crossed diameter − dent (within a few µm
    # of the pose's grasp height); a fresh wall would have been touched at the nominal diameter.
    assert after_m - 5e-6 <= diameter - dent <= before_m + 5e-6
    assert before_m < diameter - 0.0004
    assert world.grasp is not None and world.grasp.elastic_n > 0.0


def test_relaxation_loosens_a_light_grasp_under_its_weight():
    # Held just above the minimum force, the relaxing wall drops below m g / (2 μs): the cup slides.
    cylinder = replace(PLASTIC_CUP, top_diameter_m=PLASTIC_CUP.bottom_diameter_m)
    n = 1.2 * cylinder.min_hold_force_n()
    g = GraspState(px=0.0, pz=0.04, psi=0.0)
    opening = cylinder.diameter_at(0.04) - squeeze_for_contact_force_m(cylinder, PAD, n)
    weight = Loads(0.0, 0.0, cylinder.mass_kg * GRAVITY_M_S2, 0.0)
    for _ in range(round(0.5 / DT)):
        step_grasp(cylinder, PAD, g, opening, weight, DT, False, 0.5)
    assert g.sticking and g.slip_distance_m == 0.0
    # 1 − g (1 − e^(−t/τ)) < 1/1.2 after t = −τ ln(1 − (1 − 1/1.2)/g) ≈ 1.5 s.
    for _ in range(round(3.0 / DT)):
        step_grasp(cylinder, PAD, g, opening, weight, DT, False, 0.5)
    assert g.slip_distance_m > 0.0


# --- gripper drive ------------------------------------------------------------------------------------


def test_gripper_deadband_backlash_and_zero_error():
    cfg = replace(GripperConfig.ideal(), deadband_mm=0.05, backlash_mm=0.2, zero_error_mm=0.3,
                  position_noise_mm=0.0)
    g = GripperSim(cfg, np.random.default_rng(4), initial_mm=40.0)
    offset = g.zero_offset_mm
    assert 0.0 < abs(offset) <= 0.3
    # Fingers start at the opening end of the play; the encoder reads the drive.
    assert g.opening_mm == pytest.approx(40.0 + offset + 0.1)
    assert g.measured_opening_mm() == pytest.approx(40.0)
    # A command inside the deadband is not acted on.
    g.command(39.96, 1.0)
    for _ in range(200):
        g.step(DT, lambda _w: 0.0)
    assert g.drive_mm == 40.0
    # Closing: the drive pushes the fingers from the opening side, they move with it 1:1.
    def settle(target_mm: float) -> None:
        g.command(target_mm, 1.0)
        for _ in range(500):
            g.step(DT, lambda _w: 0.0)

    settle(39.0)
    assert g.drive_mm == pytest.approx(39.0, abs=0.05)
    assert g.opening_mm == pytest.approx(g.drive_mm + offset + 0.1, abs=1e-9)
    # Reversing to open by 1 mm: the first 0.2 mm of drive travel cross the play.
    closed_fingers = g.opening_mm
    settle(40.0)
    assert g.opening_mm - closed_fingers == pytest.approx(g.drive_mm - 39.0 - 0.2, abs=0.06)
    assert g.opening_mm == pytest.approx(g.drive_mm + offset - 0.1, abs=1e-9)
    # Closing 0.5 mm again: the fingers move only 0.5 − 0.2 mm.
    open_fingers, open_drive = g.opening_mm, g.drive_mm
    settle(39.5)
    assert open_fingers - g.opening_mm == pytest.approx(open_drive - g.drive_mm - 0.2, abs=1e-9)
    # A wall pushing back holds the fingers at the opening end of the play.
    g.step(DT, lambda w: 0.1 if w < 50.0 else 0.0)
    assert g.opening_mm == pytest.approx(g.drive_mm + offset + 0.1, abs=1e-9)


# --- streams ----------------------------------------------------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.now_s = 0.0
        self.lock = threading.RLock()


def test_stream_latency_jitter_and_dropped_frames():
    clock = _Clock()
    timing = StreamTiming(jitter_mean_s=0.004, drop_probability=0.05)
    stream = FrameStream(clock, "tactile_left", 30.0, 0.04, 0.0, lambda p, s: np.zeros((2, 2, 3), np.uint8),
                         lambda: None, timing, np.random.default_rng(9))
    stream.connect()
    arrivals, seqs = [], []
    for k in range(3000):
        clock.now_s = k / 30.0
        stream.expose(clock.now_s)
        for exposure in stream._pending:
            if exposure.seq not in seqs:
                seqs.append(exposure.seq)
                arrivals.append(exposure.t_arrival_s - exposure.t_capture_s)
    extra = np.array(arrivals) - 0.04
    assert extra.min() >= 0.0
    assert extra.mean() == pytest.approx(0.004, rel=0.15)  # exponential, mean 4 ms
    lost = 3000 - len(seqs)
    assert lost == stream.dropped and 100 <= lost <= 200  # 5 % of 3000, ±4 σ
    assert seqs == sorted(seqs) and seqs[-1] >= 2990  # sequence numbers skip the lost frames
    # In order: never before the previous frame.
    t_arrival = [e.t_arrival_s for e in stream._pending]
    assert t_arrival == sorted(t_arrival)


# --- per-episode cup and gel ----------------------------------------------------------------------------


def test_cup_and_gel_scatter_within_the_stated_ranges():
    var = SceneVariation()
    base = PLASTIC_CUP
    seen = []
    for seed in range(40):
        cup = sample_scenario(seed).cup
        t = cup.mass_kg / base.mass_kg
        assert abs(t - 1.0) <= var.cup.thickness_rel + 1e-12
        assert cup.stiffness_n_per_m == pytest.approx(base.stiffness_n_per_m * t**3)  # ring: k ∝ t³
        assert abs(cup.bottom_diameter_m - base.bottom_diameter_m) <= var.cup.diameter_m + 1e-12
        f = cup.mu_static / base.mu_static
        assert abs(f - 1.0) <= var.cup.friction_rel + 1e-12
        assert cup.mu_kinetic == pytest.approx(base.mu_kinetic * f)
        seen.append(t)
    assert max(seen) - min(seen) > 0.05  # it does vary
    assert sample_scenario(3).cup == sample_scenario(3).cup
    assert sample_scenario(3, variation=SceneVariation.none()).cup == base
    unthick = replace(CupVariation(), thickness_rel=0.0).draw(base, 3)
    assert unthick.stiffness_n_per_m == base.stiffness_n_per_m
    gel = GelState(gain=1.04, drift_per_s=0.02 / 60.0)
    assert gel.gain_at(30.0) == pytest.approx(1.04 * 1.01)
    scene = sample_scenario(5)
    for state in (scene.gel_left, scene.gel_right):
        assert abs(state.gain - 1.0) <= 0.05 and abs(state.drift_per_s) <= 0.02 / 60.0


# --- the human's slip corroboration ---------------------------------------------------------------------


def _view(t: float, slip: bool = False, migration_mm: float = 0.0) -> OperatorView:
    return OperatorView(t_s=t, fn_min=2.4, fn_max=2.4, slip=slip, reflex_state="manual",
                        gripper_opening_mm=50.0, cup_gap_mm=math.nan, dent_visible=False,
                        migration_mm=migration_mm, tilt_deg=0.0, grasp_height_m=0.04,
                        cup_diameter_mm=56.0, rim_diameter_mm=66.0)


def _monitor(views: list[OperatorView]) -> int:
    cfg = HumanModelConfig(reaction_s=(0.25, 0.25), decision_s=(0.4, 0.4), jitter_s=0.0)
    human = HumanButtonModel(cfg, np.random.default_rng(0), opaque_cup=False)
    panel = ButtonPanel()
    human.start_monitor(views[0])
    for view in views:
        human.update(view, panel)
    return human.presses


def test_human_closes_on_a_slip_flag_only_with_visible_motion_and_forgets_pre_lift_flags():
    frames = [k / 30.0 for k in range(120)]
    # A flag alone (the cup does not move): no press.
    assert _monitor([_view(t, slip=20 <= i < 23) for i, t in enumerate(frames)]) == 0
    # A flag and 1 mm of migration (below the unprompted 1.5 mm, above the cued 0.75 mm): one press.
    cued = [_view(t, slip=20 <= i < 23, migration_mm=1.0 if i >= 25 else 0.0) for i, t in enumerate(frames)]
    assert _monitor(cued) == 1
    # The same migration without a flag goes unnoticed; 2 mm is noticed unprompted.
    assert _monitor([_view(t, migration_mm=1.0 if i >= 25 else 0.0) for i, t in enumerate(frames)]) == 0
    assert _monitor([_view(t, migration_mm=2.0 if i >= 25 else 0.0) for i, t in enumerate(frames)]) == 1
    # A flag shown before the lift (the monitor starts at frame 30) is not acted on.
    pre = [_view(t, slip=i < 10, migration_mm=1.0 if i >= 40 else 0.0) for i, t in enumerate(frames)]
    cfg = HumanModelConfig(reaction_s=(0.25, 0.25), decision_s=(0.4, 0.4), jitter_s=0.0)
    human = HumanButtonModel(cfg, np.random.default_rng(0), opaque_cup=False)
    panel = ButtonPanel()
    for i, view in enumerate(pre):
        if i == 30:
            human.start_monitor(view)
        human.update(view, panel)
    assert human.presses == 0


# --- under-grip failure under the push ------------------------------------------------------------------


def _carry_with_push(squeeze_mm: float, peak_n: float) -> SimWorld:
    from controller.sim.scenario import Disturbance

    scenario = replace(sample_scenario(2, variation=SceneVariation.none()),
                       disturbance=Disturbance(0.1, peak_n, 0.3, 0.0, 0.0))
    rig = _HandOff.__new__(_HandOff)
    rig.world = SimWorld(scenario, seed=2)
    rig.limits, rig.pitch, rig.q = JointLimits(), math.radians(15.0), list(rig.world.arm.q)
    rig.h, rig.cx, rig.cy = 0.045, scenario.cup_x_m, scenario.cup_y_m
    world = rig.world
    rig._move_to(rig.cx, rig.cy, rig.h + 0.07, 2.0)
    rig._move_to(rig.cx, rig.cy, rig.h, 1.5)
    world.command_gripper(1e3 * scenario.cup.diameter_at(rig.h) - squeeze_mm, 1.0)
    world.advance_to(world.t_s + 1.0)
    rig._move_to(rig.cx, rig.cy, rig.h + 0.06, 1.0)
    world.start_disturbance()  # the stick pushes along +x (azimuth 0) 0.1 s later
    rig._move_to(rig.cx, rig.cy, rig.h + 0.06, 1.0)
    return world


def test_a_light_grasp_loses_the_cup_to_the_push_a_firm_one_keeps_it():
    # 0.25 N sideways against two-finger friction 2 μs N: at 1 mm of squeeze (≈ 0.07 N, capacity
    # ≈ 0.1 N) the push wins; at 5 mm (≈ 0.43 N, capacity ≈ 0.6 N) the grasp holds it.
    light = _carry_with_push(1.0, 0.25)
    assert light.track.slip_events >= 1
    assert light.track.max_slide_m > 0.003 or light.mode is not CupMode.GRASPED
    firm = _carry_with_push(5.0, 0.25)
    assert firm.mode is CupMode.GRASPED and firm.track.max_slide_m < 0.001


# --- the cameras draw the episode's cup ---------------------------------------------------------------


def _open_hand_at_the_cup(scenario) -> SimWorld:
    """A world whose open gripper stands around the cup on the table at 45 mm (the cameras' view of
    a grasp about to close)."""
    rig = _HandOff.__new__(_HandOff)
    rig.world = SimWorld(scenario, seed=0)
    rig.limits, rig.pitch, rig.q = JointLimits(), math.radians(15.0), list(rig.world.arm.q)
    rig.cx, rig.cy = scenario.cup_x_m, scenario.cup_y_m
    rig._move_to(rig.cx, rig.cy, 0.115, 2.0)
    rig._move_to(rig.cx, rig.cy, 0.045, 1.5)
    return rig.world


def _body_width_px(renderer: SceneRenderer, snap, height_m: float) -> tuple[int, int, float]:
    """Width of the cup body's colour run on the image row through the cup axis at ``height_m``, the
    row, and the axis point's depth in the camera (m)."""
    image = renderer.render(snap, 0)
    proj = renderer._projector(snap)
    point = np.asarray(snap.cup_bottom_m) + height_m * np.asarray(snap.cup_axis)
    (u, v), depth = proj.project(point[None, :])[0][0], float(proj.cam(point[None, :])[0, 2])
    row = image[round(v)]
    body = np.all(row == np.array(renderer._body_bgr, dtype=np.uint8), axis=1)
    left = right = round(u)
    assert body[left], "the cup axis point must be on the cup's body"
    while left > 0 and body[left - 1]:
        left -= 1
    while right < len(body) - 1 and body[right + 1]:
        right += 1
    return right - left + 1, round(v), depth


def _silhouette_width_px(renderer: SceneRenderer, snap, geometry, row: int) -> float:
    """The pinhole image of the solid cone ``geometry`` (densely sampled surface): its extent along
    image row ``row``."""
    proj = renderer._projector(snap)
    u_axis = np.asarray(snap.cup_axis)
    e1 = np.cross(u_axis, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u_axis, e1)
    hs = np.linspace(0.0, geometry.height_m, 400)
    radius = 0.5 * (geometry.bottom_diameter_m
                    + (geometry.top_diameter_m - geometry.bottom_diameter_m) * hs / geometry.height_m)
    ang = np.linspace(0.0, 2.0 * math.pi, 720, endpoint=False)
    pts = (np.asarray(snap.cup_bottom_m)[None, None, :] + hs[:, None, None] * u_axis
           + radius[:, None, None] * (np.cos(ang)[None, :, None] * e1 + np.sin(ang)[None, :, None] * e2))
    uv, _ = proj.project(pts.reshape(-1, 3))
    on_row = np.abs(uv[:, 1] - row) < 0.5
    return float(uv[on_row, 0].max() - uv[on_row, 0].min())


def test_the_cameras_draw_the_episodes_cup_not_the_nominal_one():
    # Two draws of a batch with ± 3 mm of diameter scatter (the widest the config allows).
    batch = CupVariation(thickness_rel=0.0, diameter_m=0.003, friction_rel=0.0)
    draws = sorted((batch.draw(PLASTIC_CUP, seed) for seed in range(12)), key=lambda c: c.top_diameter_m)
    small, large = draws[0], draws[-1]
    d_diameter = large.bottom_diameter_m - small.bottom_diameter_m
    assert d_diameter > 0.004
    scenario = replace(sample_scenario(0, variation=SceneVariation.none()), cup=small)
    world = _open_hand_at_the_cup(scenario)
    snap_small = world.snapshot()
    assert snap_small.cup_geometry == small.geometry and snap_small.cup_mode is CupMode.ON_TABLE
    snap_large = replace(snap_small, cup_geometry=large.geometry)
    for mount, cfg, height in (("front", CameraConfig(noise_sigma=0.0), 0.012),
                               ("wrist", CameraConfig(noise_sigma=0.0, hfov_deg=87.0), 0.024)):
        # One renderer of the cup type (as a session shares it) draws both episodes' cups.
        renderer = SceneRenderer(cfg, mount, PLASTIC_CUP, seed=5)
        w_small, row, depth = _body_width_px(renderer, snap_small, height)
        w_large, row_large, _ = _body_width_px(renderer, snap_large, height)
        assert row_large == row
        # Each is the pinhole image of its own cone (20-gon rings: within 2 px of the true outline).
        for width, cup in ((w_small, small), (w_large, large)):
            assert width == pytest.approx(_silhouette_width_px(renderer, snap_small, cup.geometry, row),
                                          abs=2.0), mount
        assert w_large - w_small >= 4, mount
        if mount == "front":
            # Far and near the optical axis: ΔD at depth z widens the silhouette by f ΔD / z (≈ 5 px).
            f = 0.5 * cfg.width / math.tan(math.radians(cfg.hfov_deg) / 2.0)
            assert w_large - w_small == pytest.approx(f * d_diameter / depth, rel=0.25, abs=1.0)
