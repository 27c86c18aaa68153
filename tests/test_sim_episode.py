"""Headless episodes: determinism under a seed, the 30 Hz frame records and the mechanisms of each
mode. Outcome *rates* are observations, not pass/fail targets: benchmarks/acceptance_sim.py reports
them (and benchmarks/sim_sensitivity.py how they move with the unsourced parameters)."""

from __future__ import annotations

import hashlib
import itertools
import math

import pytest

from controller.sim.episode import EpisodeConfig, EpisodeRunner
from controller.sim.outcome import Outcome
from controller.types import ControlMode


def _run(mode: ControlMode, seed: int, images: bool = False, hardware=None, **kw):
    runner = EpisodeRunner(EpisodeConfig(mode=mode, seed=seed, render_images=images, **kw), hardware=hardware)
    frames = []
    result = runner.run(frames.append)
    return runner, result, frames


def _digest(frames) -> str:
    h = hashlib.sha256()
    for f in frames:
        h.update(repr((f.state, f.action, f.leader.joints_rad, f.controller_state, f.true_force_n)).encode())
        for key in ("front", "wrist", "tactile_left", "tactile_right"):
            frame = f.images[key]
            if frame is not None and f.index % 15 == 0:
                h.update(frame.image.tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def reflex_seed_2():
    return _run(ControlMode.REFLEX, 2, images=True)


def test_same_seed_gives_identical_outcome_trajectory_and_images(reflex_seed_2):
    runner_a, result_a, frames_a = reflex_seed_2
    _, result_b, frames_b = _run(ControlMode.REFLEX, 2, images=True)
    assert result_a.outcome == result_b.outcome
    assert len(frames_a) == len(frames_b)
    assert _digest(frames_a) == _digest(frames_b)
    # Reusing the first episode's sensors and calibration changes nothing either.
    _, result_c, frames_c = _run(ControlMode.REFLEX, 2, images=True, hardware=runner_a.hardware)
    assert _digest(frames_c) == _digest(frames_a) and result_c.outcome == result_a.outcome
    _, _, frames_d = _run(ControlMode.REFLEX, 3, hardware=runner_a.hardware)
    assert [f.state for f in frames_d[:60]] != [f.state for f in frames_a[:60]]


def test_frame_records_carry_state_realized_action_and_images(reflex_seed_2):
    _, result, frames = reflex_seed_2
    assert result.frames == len(frames)
    assert all(b.t_s - a.t_s == pytest.approx(1 / 30) for a, b in itertools.pairwise(frames))
    for f, nxt in itertools.pairwise(frames):
        assert len(f.state) == 7 and len(f.action) == 7
        assert f.action == nxt.state  # realized: where the follower actually was one frame later
    mid = frames[len(frames) // 2]
    assert mid.images["front"].image.shape == (480, 640, 3)
    assert mid.images["wrist"].image.shape == (480, 640, 3)
    assert mid.images["tactile_left"].image.shape == (240, 320, 3)
    assert mid.tactile is not None and mid.tactile.valid
    assert len(mid.leader.joints_rad) == 5 and len(mid.leader_target_rad) == 6
    phases = [f.phase for f in frames]
    for phase in ("approach", "descend", "grasp", "lift", "transport", "place", "release", "retreat"):
        assert phase in phases
    # While holding, the gripper opening in the action is the reflex-shaped realized one.
    held = [f for f in frames if f.phase == "transport"]
    assert all(f.controller_state in ("holding", "slip_correction", "relief", "protection") for f in held)
    assert all(f.cup_mode == "grasped" for f in held)


def test_reflex_mode_regulates_the_grasp_from_the_tactile_signal(reflex_seed_2):
    _, result, frames = reflex_seed_2
    assert result.events.get("armed", 0) >= 1 and result.manual_presses == 0
    # The reflex closes until contact and then holds: the carried frames are contact-qualified.
    carried = [f for f in frames if f.phase == "transport"]
    assert carried and all(f.tactile is not None and f.tactile.valid for f in carried)
    assert result.regime.cq_frames > 0
    # A grasp exists (the cup was lifted) and its force is in the sub-newton regime of the cup.
    assert result.outcome.lifted and 0.0 < result.outcome.max_force_n < 1.5


def test_manual_mode_presses_buttons_and_the_reflex_never_acts(reflex_seed_2):
    runner, _, _ = reflex_seed_2
    manual = [_run(ControlMode.MANUAL, seed, hardware=runner.hardware)[1] for seed in range(2)]
    assert all(r.manual_presses >= 8 for r in manual)  # closing ~13 mm in 2 mm steps, then releasing
    assert all(r.events.get("armed", 0) == 0 for r in manual)  # the reflex never acts in manual mode


def test_paper_cup_and_disturbance_conditions_run(reflex_seed_2):
    runner, _, _ = reflex_seed_2
    _, paper, _ = _run(ControlMode.REFLEX, 1, object_name="paper_cup", hardware=runner.hardware)
    assert paper.object_name == "paper_cup" and paper.outcome.label in set(Outcome)
    _, pushed, frames = _run(ControlMode.REFLEX, 4, disturbance=True, hardware=runner.hardware)
    assert pushed.disturbance_peak_n is not None and pushed.disturbance_peak_n > 0.0
    # The push happens while the cup is carried towards the place spot and loads the gel (shear).
    peak_shear = max(
        (
            max(f.tactile.left.shear_mag_px, f.tactile.right.shear_mag_px)
            for f in frames
            if f.tactile is not None and f.tactile.valid
        ),
        default=0.0,
    )
    assert math.isfinite(peak_shear) and peak_shear > 1.0
