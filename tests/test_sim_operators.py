"""Simulated operators: the human button model's delays and coarse corrections, scripted variation."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from controller.hardware import JointLimits
from controller.sim.operators import HumanButtonModel, HumanModelConfig, OperatorView, ScriptedOperator
from controller.sim.scenario import sample_scenario
from controller.sim.world import HOME_JOINTS_RAD
from controller.teleop import ButtonPanel, TeleopConfig
from controller.types import ControlMode

DT = 1.0 / 30.0


def _view(
    t: float,
    gap_mm: float = math.nan,
    fn: float = 0.0,
    dent: bool = False,
    slip: bool = False,
    opening: float = 60.0,
) -> OperatorView:
    return OperatorView(
        t_s=t,
        fn_min=fn,
        fn_max=fn,
        slip=slip,
        reflex_state="manual",
        gripper_opening_mm=opening,
        cup_gap_mm=gap_mm,
        dent_visible=dent,
        migration_mm=0.0,
        tilt_deg=0.0,
        grasp_height_m=None,
        cup_diameter_mm=56.0,
        rim_diameter_mm=66.0,
    )


def _exact_human(**overrides) -> HumanButtonModel:
    cfg = HumanModelConfig(
        reaction_s=(0.25, 0.25),
        decision_s=(0.4, 0.4),
        press_interval_s=(0.2, 0.2),
        jitter_s=0.0,
        fn_reading_noise=0.0,
        gap_judgement_mm=(1e-9, 1e-9),
        settle_look_s=(0.5, 0.5),
        **overrides,
    )
    return HumanButtonModel(cfg, np.random.default_rng(0), opaque_cup=False)


def test_rapid_presses_overshoot_by_the_reaction_time():
    human = _exact_human()
    buttons = ButtonPanel()
    human.start_grasp(0.0)
    presses: list[float] = []
    t = 0.0
    while t < 3.0:
        gap = 6.0 if t < 1.0 else 1.0  # the fingers reach the careful zone at t = 1 s
        before = buttons.total_presses
        human.update(_view(t, gap_mm=gap), buttons)
        if buttons.total_presses > before:
            presses.append(t)
        t += DT
    fast = [p for p in presses if p < 1.6]
    # 0.25 s reaction first, then one press every 0.2 s, and presses continue for a reaction time
    # after the gap became small: the human acts on what they saw 0.25 s ago.
    assert fast[0] == pytest.approx(0.25, abs=DT)
    assert all(b - a == pytest.approx(0.2, abs=DT) for a, b in itertools.pairwise(fast))
    assert max(fast) > 1.0 and max(fast) <= 1.0 + 0.25 + 0.2 + DT
    assert human.state in ("careful", "adjust")


def test_careful_pressing_then_satisfied_inside_the_gui_lines():
    human = _exact_human()
    buttons = ButtonPanel()
    human.start_grasp(0.0)
    t = 0.0
    fn = 0.0
    while t < 8.0 and not human.satisfied:
        before = buttons.take()
        fn += 1.2 * before  # each close press raises F_n by 1.2 (a coarse step)
        human.update(_view(t, gap_mm=0.0, fn=fn), buttons)
        t += DT
    assert human.satisfied
    assert 1.5 <= fn <= 4.5
    assert human.presses >= 2


def test_visible_dent_makes_the_human_open_one_step_after_a_delay():
    human = _exact_human()
    buttons = ButtonPanel()
    human.state = "adjust"
    human._next_s = 0.0
    t = 0.0
    opened_at = None
    while t < 2.0:
        human.update(_view(t, gap_mm=-2.0, fn=6.0, dent=True), buttons)
        steps = buttons.take()
        if steps < 0 and opened_at is None:
            opened_at = t
        t += DT
    assert opened_at is not None
    assert human.corrections >= 1


def test_scripted_operator_varies_with_the_seed_and_repeats_with_it():
    limits = JointLimits()
    scenario = sample_scenario(3)

    def operator(seed: int) -> ScriptedOperator:
        return ScriptedOperator(
            scenario, ControlMode.REFLEX, TeleopConfig(), limits, HOME_JOINTS_RAD, np.random.default_rng(seed)
        )

    a, b, c = operator(1), operator(1), operator(2)
    assert a.grasp_height_m == b.grasp_height_m and a._durations == b._durations
    assert a.grasp_height_m != c.grasp_height_m
    assert a._durations != c._durations
    buttons = ButtonPanel()
    leader_a, pct = a.update(_view(0.0), buttons)
    leader_b, _ = b.update(_view(0.0), buttons)
    assert leader_a == leader_b and len(leader_a) == 5 and pct == 100.0
