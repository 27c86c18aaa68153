"""Tests of the deterministic tactile reflex (controller.reflex)."""

from __future__ import annotations

import dataclasses
import math
import random
import tomllib
from pathlib import Path

import pytest

from controller.arbiter import ArbiterConfig
from controller.config_loader import ConfigError, from_mapping, load_toml
from controller.reflex import (
    CorrectiveAction,
    ReflexConfig,
    ReflexController,
    ReflexMemory,
    ReflexState,
    ReflexThresholds,
    reflex_step,
)
from controller.types import (
    ControlMode,
    GripperState,
    NoiseStats,
    OperatorIntent,
    SensorNoise,
    SideMetrics,
    TactileMetrics,
)

CFG = ReflexConfig()
THR = ReflexThresholds.default(CFG)
PERIOD = CFG.period_s
DEFAULTS_TOML = Path(__file__).resolve().parents[1] / "controller" / "reflex_defaults.toml"


def side(fn: float = 0.0, *, shear_change_px: float = 0.0, cop: tuple[float, float] = (0.0, 0.0),
         t_s: float = 0.0, error: str | None = None, slip: bool = False) -> SideMetrics:
    return SideMetrics(fn=fn, contact_area=0.2 if fn > 0 else 0.0, cop_x=cop[0], cop_y=cop[1],
                       shear_x_px=0.0, shear_y_px=0.0, shear_change_px=shear_change_px, slip=slip,
                       seq=0, t_s=t_s, error=error)


def tm(fn_left: float = 0.0, fn_right: float | None = None, *, t_s: float = 0.0, shear_left: float = 0.0,
       shear_right: float = 0.0, cop_left: tuple[float, float] = (0.0, 0.0),
       cop_right: tuple[float, float] = (0.0, 0.0)) -> TactileMetrics:
    fn_right = fn_left if fn_right is None else fn_right
    return TactileMetrics(side(fn_left, shear_change_px=shear_left, cop=cop_left, t_s=t_s),
                          side(fn_right, shear_change_px=shear_right, cop=cop_right, t_s=t_s))


def reflex(leader_mm: float, rearm: bool = False) -> OperatorIntent:
    return OperatorIntent(mode=ControlMode.REFLEX, leader_gripper_mm=leader_mm, rearm=rearm)


def manual(steps: int, leader_mm: float = 70.0) -> OperatorIntent:
    return OperatorIntent(mode=ControlMode.MANUAL, leader_gripper_mm=leader_mm, manual_steps=steps)


CLOSE = reflex(0.0)
OPEN = reflex(70.0)


class Rig:
    """Drives a ReflexController on a 25 Hz injected clock; the gripper reads back the command."""

    def __init__(self, config: ReflexConfig = CFG, thresholds: ReflexThresholds = THR,
                 opening_mm: float = 70.0) -> None:
        self.ctl = ReflexController(config, thresholds, initial_opening_mm=opening_mm)
        self.t = 0.0
        self.opening = opening_mm
        self.outputs = []

    def step(self, intent: OperatorIntent, metrics: TactileMetrics | None = None, *,
             dt: float = PERIOD, frame_age_s: float = 0.0, opening_mm: float | None = None):
        if self.outputs:
            self.t += dt
        if metrics is None:
            metrics = tm(0.0)
        # Re-stamp the frame relative to the step time unless the test built a failed frame.
        if metrics.left.error is None and metrics.right.error is None and math.isfinite(metrics.left.t_s):
            stamp = self.t - frame_age_s
            metrics = TactileMetrics(dataclasses.replace(metrics.left, t_s=stamp),
                                     dataclasses.replace(metrics.right, t_s=stamp))
        if opening_mm is not None:
            self.opening = opening_mm
        out = self.ctl.step(metrics, intent, GripperState(self.opening, 0.5, self.t), self.t)
        self.opening = out.command.position_mm
        self.outputs.append(out)
        return out


def holding_rig(fn: float = 2.41, *, config: ReflexConfig = CFG) -> Rig:
    """A rig already in HOLDING at about 58 mm (room to loosen), past any cooldown."""
    rig = Rig(config)
    for _ in range(30):
        rig.step(CLOSE, tm(0.0))
    out = rig.step(CLOSE, tm(fn))
    assert out.state is ReflexState.HOLDING and "onset" in out.events
    rig.step(CLOSE, tm(fn), dt=1.0)  # settle: inside-band frame, clock past cooldown
    return rig


# ---------------------------------------------------------------- intent, arming, closing, onset


def test_idle_commands_open_and_ignores_tactile() -> None:
    rig = Rig(opening_mm=40.0)
    out = rig.step(OPEN, tm(5.0, shear_left=9.0))
    assert out.state is ReflexState.IDLE
    assert out.action is CorrectiveAction.NONE
    assert out.command.position_mm == CFG.open_position_mm
    assert out.command.effort_nm == CFG.effort_nm


def test_close_intent_arms_with_hysteresis() -> None:
    rig = Rig()
    # Wobbling between intent_close_mm (20) and intent_open_mm (35) from open never arms.
    for leader in (34.0, 21.0, 30.0, 20.5, 34.9):
        out = rig.step(reflex(leader))
        assert out.state is ReflexState.IDLE and not out.intent_closed
    out = rig.step(reflex(20.0))
    assert out.state is ReflexState.CLOSING and out.intent_closed
    assert out.events == ("armed",)
    # Once closed, wobbling inside the band never releases.
    for leader in (21.0, 34.9, 25.0, 30.0):
        out = rig.step(reflex(leader))
        assert out.state is ReflexState.CLOSING and out.intent_closed
    out = rig.step(reflex(35.0))
    assert out.state is ReflexState.RELEASING and not out.intent_closed
    assert "disarmed" in out.events


def test_nan_leader_reading_keeps_latch() -> None:
    rig = Rig()
    rig.step(CLOSE)
    out = rig.step(reflex(float("nan")))
    assert out.intent_closed and out.state is ReflexState.CLOSING


def test_closing_approaches_at_close_speed_and_first_step_has_zero_dt() -> None:
    ctl = ReflexController(CFG, THR, initial_opening_mm=70.0)
    first = ctl.step(tm(0.0, t_s=5.0), CLOSE, GripperState(70.0, 0.0, 5.0), 5.0)
    assert first.state is ReflexState.CLOSING and first.action is CorrectiveAction.APPROACH
    assert first.command.position_mm == 70.0  # dt = 0 on the first step
    second = ctl.step(tm(0.0, t_s=5.04), CLOSE, GripperState(70.0, 0.0, 5.04), 5.04)
    assert second.command.position_mm == pytest.approx(70.0 - CFG.close_speed_mm_s * 0.04)
    third = ctl.step(tm(0.0, t_s=5.1), CLOSE, GripperState(69.0, 0.0, 5.1), 5.1)
    expected = second.command.position_mm - CFG.close_speed_mm_s * 0.06
    assert third.command.position_mm == pytest.approx(expected)


def test_clock_going_backwards_gives_zero_dt() -> None:
    ctl = ReflexController(CFG, THR)
    ctl.step(tm(0.0, t_s=1.0), CLOSE, GripperState(70.0, 0.0, 1.0), 1.0)
    before = ctl.memory.commanded_mm
    out = ctl.step(tm(0.0, t_s=0.9), CLOSE, GripperState(70.0, 0.0, 0.9), 0.9)
    assert out.command.position_mm == before


def test_late_step_approach_is_capped_at_staleness_horizon() -> None:
    rig = Rig()
    rig.step(CLOSE)
    before = rig.ctl.memory.commanded_mm
    out = rig.step(CLOSE, dt=1.0)  # loop stalled 1 s, but the frame itself is fresh
    assert out.action is CorrectiveAction.APPROACH
    assert before - out.command.position_mm == pytest.approx(CFG.close_speed_mm_s * CFG.stale_after_s)


def test_arming_starts_approach_from_measured_opening_when_closer() -> None:
    rig = Rig()
    rig.step(OPEN)
    out = rig.step(CLOSE, opening_mm=50.0)  # fingers still on their way out
    assert out.state is ReflexState.CLOSING
    assert out.command.position_mm == pytest.approx(50.0 - CFG.close_speed_mm_s * PERIOD)


def test_closing_until_weaker_side_reaches_onset_then_holding() -> None:
    rig = Rig()
    rig.step(CLOSE)
    out = rig.step(CLOSE, tm(3.0, 1.4))  # one side pressed, weaker side below onset
    assert out.state is ReflexState.CLOSING and out.action is CorrectiveAction.APPROACH
    out = rig.step(CLOSE, tm(3.0, 1.5))
    assert out.state is ReflexState.HOLDING and out.events == ("onset",)
    assert out.action is CorrectiveAction.NONE
    onset_position = out.command.position_mm
    out = rig.step(CLOSE, tm(2.4))
    assert out.state is ReflexState.HOLDING and out.command.position_mm == onset_position


def test_closing_clamps_at_min_position() -> None:
    rig = Rig(opening_mm=0.3)
    rig.step(CLOSE)
    for _ in range(5):
        out = rig.step(CLOSE)
    assert out.command.position_mm == CFG.min_position_mm
    assert out.state is ReflexState.CLOSING


# ---------------------------------------------------------------- holding band


def test_holding_tightens_below_band_loosens_above_and_rests_inside() -> None:
    rig = holding_rig()
    base = rig.ctl.memory.commanded_mm
    out = rig.step(CLOSE, tm(1.6))
    assert out.action is CorrectiveAction.HOLD_TIGHTEN and out.state is ReflexState.HOLDING
    assert out.command.position_mm == pytest.approx(base - CFG.hold_step_mm)
    # Within the cooldown the hold channel waits even though the cue persists.
    out = rig.step(CLOSE, tm(1.6))
    assert out.action is CorrectiveAction.NONE
    assert out.command.position_mm == pytest.approx(base - CFG.hold_step_mm)
    out = rig.step(CLOSE, tm(3.3), dt=CFG.correction_cooldown_s)
    assert out.action is CorrectiveAction.HOLD_LOOSEN
    assert out.command.position_mm == pytest.approx(base)
    for fn in (1.72, 2.41, 3.10):
        out = rig.step(CLOSE, tm(fn), dt=1.0)
        assert out.action is CorrectiveAction.NONE and out.command.position_mm == pytest.approx(base)


# ---------------------------------------------------------------- slip


def test_slip_tightens_once_per_cooldown_and_returns_to_holding() -> None:
    rig = holding_rig()
    base = rig.ctl.memory.commanded_mm
    out = rig.step(CLOSE, tm(2.4, shear_right=1.0))
    assert out.state is ReflexState.SLIP_CORRECTION and out.action is CorrectiveAction.SLIP_TIGHTEN
    assert out.events == ("slip",)
    assert out.command.position_mm == pytest.approx(base - CFG.slip_step_mm)
    for _ in range(3):  # the same slip event seen on the next frames: no extra tightening
        out = rig.step(CLOSE, tm(2.4, shear_right=1.0))
        assert out.state is ReflexState.HOLDING and out.action is CorrectiveAction.NONE
    assert out.command.position_mm == pytest.approx(base - CFG.slip_step_mm)
    out = rig.step(CLOSE, tm(2.4, shear_left=1.0), dt=CFG.correction_cooldown_s)
    assert out.action is CorrectiveAction.SLIP_TIGHTEN
    out = rig.step(CLOSE, tm(2.4))
    assert out.state is ReflexState.HOLDING


def test_slip_tightening_is_capped_per_grasp_and_reset_on_rearm() -> None:
    rig = holding_rig()
    base = rig.ctl.memory.commanded_mm
    actions = [rig.step(CLOSE, tm(2.4, shear_left=2.0), dt=1.0) for _ in range(10)]
    tightened = [o for o in actions if o.action is CorrectiveAction.SLIP_TIGHTEN]
    assert len(tightened) == math.ceil(CFG.max_slip_tighten_mm / CFG.slip_step_mm)
    assert base - rig.ctl.memory.commanded_mm == pytest.approx(CFG.max_slip_tighten_mm)
    assert "slip_capped" in actions[-1].events and actions[-1].action is CorrectiveAction.NONE
    assert rig.ctl.memory.slip_tightened_mm == pytest.approx(CFG.max_slip_tighten_mm)
    # A new grasp starts with a fresh allowance.
    rig.step(OPEN, opening_mm=70.0)
    rig.step(CLOSE, tm(2.4))
    assert rig.ctl.memory.slip_tightened_mm == 0.0


def test_slip_uses_own_threshold_not_pipeline_flag() -> None:
    rig = holding_rig()
    flagged = TactileMetrics(side(2.4, shear_change_px=0.1, slip=True), side(2.4, slip=True))
    out = rig.step(CLOSE, flagged)
    assert out.action is CorrectiveAction.NONE
    unflagged = TactileMetrics(side(2.4, shear_change_px=THR.slip_change_px_left + 0.01), side(2.4))
    out = rig.step(CLOSE, unflagged)
    assert out.action is CorrectiveAction.SLIP_TIGHTEN


def test_slip_threshold_per_side_from_noise() -> None:
    def noise(shear_p99: float, fn_p99: float = 0.05) -> SensorNoise:
        stats = NoiseStats(0.0, 0.01, 0.02)
        return SensorNoise(fn=NoiseStats(0.0, 0.02, fn_p99), contact_area=stats, cop=stats,
                           shear_mag_px=stats, shear_change_px=NoiseStats(0.05, 0.05, shear_p99))

    thr = ReflexThresholds.from_noise(CFG, noise(0.02), noise(0.2))
    assert thr.slip_change_px_left == CFG.slip_min_change_px  # floor wins on the quiet sensor
    assert thr.slip_change_px_right == pytest.approx(CFG.slip_noise_factor * 0.2)
    rig = holding_rig()
    rig.ctl = ReflexController(CFG, thr)
    rig.step(CLOSE, tm(2.4))
    rig.step(CLOSE, tm(2.4))
    rig.step(CLOSE, tm(2.4), dt=1.0)
    out = rig.step(CLOSE, tm(2.4, shear_right=0.5))  # above the left floor, below the right threshold
    assert out.action is CorrectiveAction.NONE
    out = rig.step(CLOSE, tm(2.4, shear_left=0.5))
    assert out.action is CorrectiveAction.SLIP_TIGHTEN

    with pytest.raises(ConfigError) as exc:
        ReflexThresholds.from_noise(CFG, noise(0.02, fn_p99=0.6), noise(0.02))
    assert exc.value.field == "onset_fn"
    with pytest.raises(ConfigError) as exc:
        ReflexThresholds.from_noise(CFG, noise(float("nan")), noise(0.02))
    assert exc.value.field == "left.shear_change_px.p99"


# ---------------------------------------------------------------- relief and protection


def test_relief_on_over_force() -> None:
    rig = holding_rig()
    base = rig.ctl.memory.commanded_mm
    out = rig.step(CLOSE, tm(2.4, 3.7))
    assert out.state is ReflexState.RELIEF and out.action is CorrectiveAction.RELIEF_LOOSEN
    assert out.events == ("relief",)
    assert out.command.position_mm == pytest.approx(base + CFG.relief_step_mm)
    out = rig.step(CLOSE, tm(2.4, 3.7))
    assert out.state is ReflexState.HOLDING and out.action is CorrectiveAction.NONE


@pytest.mark.parametrize(("cop_left", "cop_right"), [
    ((0.65, 0.0), (0.0, 0.0)),      # |CoP| of one side beyond relief_cop_limit
    ((0.0, 0.45), (0.0, -0.45)),    # both inside the limit, but 0.9 apart
])
def test_relief_on_cop_cue(cop_left: tuple[float, float], cop_right: tuple[float, float]) -> None:
    rig = holding_rig()
    out = rig.step(CLOSE, tm(2.4, cop_left=cop_left, cop_right=cop_right))
    assert out.action is CorrectiveAction.RELIEF_LOOSEN and out.state is ReflexState.RELIEF


def test_cop_cue_ignored_below_hold_band() -> None:
    rig = holding_rig()
    out = rig.step(CLOSE, tm(1.6, cop_left=(0.9, 0.0)))
    assert out.action is CorrectiveAction.HOLD_TIGHTEN


def test_cop_within_limits_is_no_cue() -> None:
    rig = holding_rig()
    out = rig.step(CLOSE, tm(2.4, cop_left=(0.3, 0.2), cop_right=(0.1, -0.2)))
    assert out.action is CorrectiveAction.NONE


def test_protection_above_protect_fn_is_immediate_and_not_rate_limited() -> None:
    rig = holding_rig()
    base = rig.ctl.memory.commanded_mm
    out = rig.step(CLOSE, tm(2.4, 4.6))
    assert out.state is ReflexState.PROTECTION and out.action is CorrectiveAction.PROTECT_LOOSEN
    assert out.events == ("protection",)
    out = rig.step(CLOSE, tm(2.4, 4.6))
    assert out.action is CorrectiveAction.PROTECT_LOOSEN
    assert out.command.position_mm == pytest.approx(base + 2 * CFG.protect_step_mm)
    out = rig.step(CLOSE, tm(2.4))
    assert out.state is ReflexState.HOLDING


def test_protection_while_closing_pauses_approach_for_cooldown() -> None:
    rig = Rig()
    for _ in range(10):
        rig.step(CLOSE)
    before = rig.ctl.memory.commanded_mm
    out = rig.step(CLOSE, tm(4.8, 0.5))  # one finger jammed hard before the other touches
    assert out.state is ReflexState.PROTECTION
    assert out.command.position_mm == pytest.approx(before + CFG.protect_step_mm)
    out = rig.step(CLOSE, tm(1.0, 0.5))
    assert out.state is ReflexState.CLOSING and out.action is CorrectiveAction.NONE
    out = rig.step(CLOSE, tm(1.0, 0.5), dt=CFG.correction_cooldown_s)
    assert out.action is CorrectiveAction.APPROACH


# ---------------------------------------------------------------- channel priority


def test_priority_protection_beats_slip_relief_and_hold() -> None:
    rig = holding_rig()
    out = rig.step(CLOSE, tm(1.6, 4.8, shear_left=3.0, cop_left=(0.9, 0.0)))
    assert out.action is CorrectiveAction.PROTECT_LOOSEN and out.events == ("protection",)


def test_priority_slip_beats_relief_and_hold() -> None:
    rig = holding_rig()
    out = rig.step(CLOSE, tm(3.2, 3.9, shear_right=3.0, cop_left=(0.9, 0.0)))
    assert out.action is CorrectiveAction.SLIP_TIGHTEN and out.events == ("slip",)


def test_priority_relief_beats_hold() -> None:
    rig = holding_rig()
    out = rig.step(CLOSE, tm(3.2, 3.9))  # F_n,min above band (hold would loosen) and F_n,max over relief
    assert out.action is CorrectiveAction.RELIEF_LOOSEN
    assert out.command.position_mm == pytest.approx(rig.outputs[-2].command.position_mm + CFG.relief_step_mm)


def test_rate_limited_slip_still_blocks_lower_channels() -> None:
    rig = holding_rig()
    rig.step(CLOSE, tm(2.4, shear_left=3.0))
    after_slip = rig.ctl.memory.commanded_mm
    out = rig.step(CLOSE, tm(2.4, 3.9, shear_left=3.0))  # slip persists in cooldown, relief cue too
    assert out.action is CorrectiveAction.NONE and out.command.position_mm == after_slip


def test_higher_channel_preempts_cooldown_of_lower_one() -> None:
    rig = holding_rig()
    out = rig.step(CLOSE, tm(1.6))
    assert out.action is CorrectiveAction.HOLD_TIGHTEN
    out = rig.step(CLOSE, tm(2.4, shear_left=3.0))
    assert out.action is CorrectiveAction.SLIP_TIGHTEN
    out = rig.step(CLOSE, tm(2.4, 3.9))  # relief is lower than slip: waits
    assert out.action is CorrectiveAction.NONE


# ---------------------------------------------------------------- release


def test_release_until_measured_opening_near_open_then_idle() -> None:
    rig = holding_rig()
    out = rig.step(OPEN, tm(2.4), opening_mm=40.0)
    assert out.state is ReflexState.RELEASING and out.action is CorrectiveAction.RELEASE
    assert out.command.position_mm == CFG.open_position_mm
    out = rig.step(OPEN, opening_mm=60.0)
    assert out.state is ReflexState.RELEASING and out.events == ()
    out = rig.step(OPEN, opening_mm=CFG.open_position_mm - CFG.release_tolerance_mm)
    assert out.state is ReflexState.IDLE and out.events == ("released",)
    out = rig.step(OPEN)
    assert out.state is ReflexState.IDLE and out.events == ()


def test_close_intent_during_releasing_arms_again() -> None:
    rig = holding_rig()
    rig.step(OPEN, opening_mm=30.0)
    out = rig.step(CLOSE, opening_mm=35.0)
    assert out.state is ReflexState.CLOSING and out.events == ("armed",)
    assert out.command.position_mm == pytest.approx(35.0 - CFG.close_speed_mm_s * PERIOD)


# ---------------------------------------------------------------- faults


def _stale(rig: Rig):
    return rig.step(CLOSE, tm(2.4), frame_age_s=CFG.stale_after_s + 0.01)


def _sensor_error(rig: Rig):
    return rig.step(CLOSE, TactileMetrics(side(2.4), SideMetrics.failed("camera timeout", t_s=rig.t)))


def _nan(rig: Rig):
    return rig.step(CLOSE, tm(2.4, float("nan")))


FAULTS = [(_stale, "stale_frame"), (_sensor_error, "sensor_error"), (_nan, "nan")]


@pytest.mark.parametrize(("inject", "reason"), FAULTS)
@pytest.mark.parametrize("during", ["closing", "holding"])
def test_fault_entry_freezes_command_and_never_closes(inject, reason: str, during: str) -> None:
    rig = holding_rig() if during == "holding" else Rig()
    if during == "closing":
        rig.step(CLOSE)
        rig.step(CLOSE)
    frozen = rig.ctl.memory.commanded_mm
    out = inject(rig)
    assert out.state is ReflexState.FAULT and out.events == (f"fault:{reason}",)
    assert out.action is CorrectiveAction.FAULT_FREEZE
    assert out.command.position_mm == frozen
    assert rig.ctl.memory.fault_reason == reason
    # Good data, close intent, even protection- or slip-level cues: still no movement without re-arm.
    for metrics in (tm(0.0), tm(1.0), tm(2.4, shear_left=5.0), tm(4.9)):
        out = rig.step(CLOSE, metrics)
        assert out.state is ReflexState.FAULT and out.command.position_mm == frozen


def test_stale_boundary_is_stale_after_periods() -> None:
    rig = holding_rig()
    out = rig.step(CLOSE, tm(2.4), frame_age_s=CFG.stale_after_s - 1e-6)
    assert out.state is ReflexState.HOLDING
    out = _stale(rig)
    assert out.state is ReflexState.FAULT


def test_arming_with_bad_frame_faults_instead_of_closing() -> None:
    rig = Rig()
    rig.step(OPEN)
    out = _nan(rig)
    assert out.events == ("armed", "fault:nan")
    assert out.state is ReflexState.FAULT and out.command.position_mm == CFG.open_position_mm


def test_bad_frames_do_not_fault_idle_or_releasing() -> None:
    rig = Rig()
    out = rig.step(OPEN, TactileMetrics(side(0.0), SideMetrics.failed("camera timeout")))
    assert out.state is ReflexState.IDLE
    rig = holding_rig()
    rig.step(OPEN, opening_mm=30.0)
    out = rig.step(OPEN, tm(float("nan")), opening_mm=40.0)
    assert out.state is ReflexState.RELEASING


def test_opening_leader_alone_does_not_leave_fault() -> None:
    rig = holding_rig()
    frozen = rig.ctl.memory.commanded_mm
    _nan(rig)
    out = rig.step(OPEN, tm(2.4))
    assert out.state is ReflexState.FAULT and out.command.position_mm == frozen


def test_rearm_resumes_grasp_when_data_is_good() -> None:
    rig = holding_rig()
    _stale(rig)
    out = rig.step(reflex(0.0, rearm=True), tm(2.4))
    assert out.events == ("rearmed", "armed", "onset")
    assert out.state is ReflexState.HOLDING


def test_rearm_refused_while_fault_persists_and_needs_rising_edge() -> None:
    rig = holding_rig()
    frozen = rig.ctl.memory.commanded_mm
    _sensor_error(rig)
    failed = TactileMetrics(side(2.4), SideMetrics.failed("camera timeout", t_s=rig.t))
    out = rig.step(reflex(0.0, rearm=True), failed)
    assert out.events == ("rearm_refused:sensor_error",) and out.state is ReflexState.FAULT
    # Holding the button is not a new acknowledgement, even once the sensor is back.
    out = rig.step(reflex(0.0, rearm=True), tm(1.0))
    assert out.state is ReflexState.FAULT and out.command.position_mm == frozen
    rig.step(reflex(0.0, rearm=False), tm(1.0))
    out = rig.step(reflex(0.0, rearm=True), tm(1.0))
    assert out.events == ("rearmed", "armed") and out.state is ReflexState.CLOSING


def test_rearm_with_open_leader_releases_even_with_bad_data() -> None:
    rig = holding_rig()
    _nan(rig)
    out = rig.step(reflex(70.0, rearm=True), tm(float("nan")), opening_mm=40.0)
    assert out.events == ("rearmed",) and out.state is ReflexState.RELEASING
    assert out.command.position_mm == CFG.open_position_mm


# ---------------------------------------------------------------- manual mode


def test_manual_steps_move_by_button_step_and_clamp() -> None:
    rig = Rig(opening_mm=40.0)
    out = rig.step(manual(0))
    assert out.state is ReflexState.MANUAL and out.events == ("mode:manual",)
    assert out.command.position_mm == 40.0  # manual mode starts where the gripper is
    out = rig.step(manual(3))
    assert out.action is CorrectiveAction.MANUAL_CLOSE
    assert out.command.position_mm == pytest.approx(40.0 - 3 * CFG.manual_step_mm)
    out = rig.step(manual(-1))
    assert out.action is CorrectiveAction.MANUAL_OPEN
    assert out.command.position_mm == pytest.approx(40.0 - 2 * CFG.manual_step_mm)
    out = rig.step(manual(100))
    assert out.command.position_mm == CFG.min_position_mm
    out = rig.step(manual(-100))
    assert out.command.position_mm == CFG.open_position_mm


def test_manual_mode_ignores_tactile_signals() -> None:
    rig = Rig(opening_mm=30.0)
    cues = [tm(4.9), tm(2.4, shear_left=9.0), tm(3.9, cop_left=(0.9, 0.0)), tm(0.5),
            tm(float("nan")), tm(2.4, t_s=-100.0)]
    for metrics in cues:
        out = rig.step(manual(0, leader_mm=0.0), metrics)
        assert out.state is ReflexState.MANUAL and out.action is CorrectiveAction.NONE
        assert out.command.position_mm == 30.0
    stale = TactileMetrics(side(2.4, t_s=-100.0), side(2.4, t_s=-100.0))
    out = rig.ctl.step(stale, manual(0), GripperState(30.0, 0.0, rig.t + 0.04), rig.t + 0.04)
    assert out.state is ReflexState.MANUAL and out.events == ()


def test_switch_to_manual_keeps_grasp_and_back_to_reflex_resumes() -> None:
    rig = holding_rig()
    held = rig.ctl.memory.commanded_mm
    out = rig.step(manual(0, leader_mm=0.0), tm(2.4))
    assert out.events == ("mode:manual",) and out.command.position_mm == held
    out = rig.step(manual(1, leader_mm=0.0), tm(2.4))
    assert out.command.position_mm == pytest.approx(held - CFG.manual_step_mm)
    out = rig.step(CLOSE, tm(2.4))
    assert out.events == ("mode:reflex", "armed", "onset") and out.state is ReflexState.HOLDING
    assert out.command.position_mm == pytest.approx(held - CFG.manual_step_mm)


def test_switch_back_to_reflex_with_open_leader_releases() -> None:
    rig = Rig(opening_mm=30.0)
    rig.step(manual(0))
    out = rig.step(OPEN, opening_mm=30.0)
    assert out.events == ("mode:reflex",) and out.state is ReflexState.RELEASING
    assert out.command.position_mm == CFG.open_position_mm


def test_manual_mode_clears_fault() -> None:
    rig = holding_rig()
    frozen = rig.ctl.memory.commanded_mm
    _nan(rig)
    out = rig.step(manual(0, leader_mm=0.0), tm(float("nan")))
    assert out.state is ReflexState.MANUAL and out.command.position_mm == frozen
    assert rig.ctl.memory.fault_reason is None


# ---------------------------------------------------------------- determinism and bounds


def _random_sequence(seed: int, n: int = 600):
    rng = random.Random(seed)
    t = 0.0
    steps = []
    for _ in range(n):
        t += rng.choice((0.04, 0.04, 0.04, 0.03, 0.06, 0.2))
        mode = ControlMode.MANUAL if rng.random() < 0.08 else ControlMode.REFLEX
        intent = OperatorIntent(mode=mode, leader_gripper_mm=rng.choice((0.0, 10.0, 27.0, 40.0, 70.0)),
                                manual_steps=rng.randint(-3, 3), rearm=rng.random() < 0.1)
        fn_l, fn_r = rng.uniform(0, 5.2), rng.uniform(0, 5.2)
        age = rng.choice((0.0, 0.0, 0.0, 0.0, 0.1))
        left = side(fn_l, shear_change_px=rng.uniform(0, 0.6), cop=(rng.uniform(-1, 1), rng.uniform(-1, 1)),
                    t_s=t - age)
        right = side(fn_r, shear_change_px=rng.uniform(0, 0.6), cop=(rng.uniform(-1, 1), 0.0), t_s=t - age)
        roll = rng.random()
        if roll < 0.02:
            right = SideMetrics.failed("camera timeout", t_s=t)
        elif roll < 0.04:
            left = dataclasses.replace(left, fn=float("nan"))
        steps.append((TactileMetrics(left, right), intent, GripperState(rng.uniform(0, 70), 0.4, t), t))
    return steps


def _run(steps) -> list:
    ctl = ReflexController(CFG, THR)
    return [ctl.step(*step) for step in steps]


def test_same_inputs_give_identical_outputs() -> None:
    steps = _random_sequence(7)
    first, second = _run(steps), _run(steps)
    assert first == second
    assert [o.command.position_mm.hex() for o in first] == [o.command.position_mm.hex() for o in second]
    # The pure function and the class agree step for step.
    memory = ReflexMemory.initial(CFG, 70.0)
    for step, expected in zip(steps, first, strict=True):
        memory, out = reflex_step(CFG, THR, memory, *step)
        assert out == expected
    # The random sequence actually exercised the machine.
    states = {o.state for o in first}
    assert {ReflexState.CLOSING, ReflexState.HOLDING, ReflexState.FAULT, ReflexState.MANUAL,
            ReflexState.RELEASING} <= states


def test_reset_restores_initial_behaviour() -> None:
    steps = _random_sequence(3, n=200)
    ctl = ReflexController(CFG, THR)
    first = [ctl.step(*s) for s in steps]
    ctl.reset(70.0)
    assert ctl.state is ReflexState.IDLE
    assert [ctl.step(*s) for s in steps] == first


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_commands_always_within_stroke_and_effort(seed: int) -> None:
    for out in _run(_random_sequence(seed)):
        assert CFG.min_position_mm <= out.command.position_mm <= CFG.open_position_mm
        assert 0 < out.command.effort_nm <= CFG.max_effort_nm


# ---------------------------------------------------------------- configuration


@pytest.mark.parametrize(("overrides", "field"), [
    ({"period_s": -0.04}, "period_s"),
    ({"period_s": 0.0}, "period_s"),
    ({"stale_after_periods": 0.5}, "stale_after_periods"),
    ({"onset_fn": 2.0}, "hold_band_low"),
    ({"hold_band_low": 2.5}, "hold_target_fn"),
    ({"hold_band_high": 2.0}, "hold_band_high"),
    ({"relief_fn": 3.0}, "relief_fn"),
    ({"protect_fn": 3.5}, "protect_fn"),
    ({"slip_step_mm": -0.5}, "slip_step_mm"),
    ({"max_slip_tighten_mm": -1.0}, "max_slip_tighten_mm"),
    ({"protect_step_mm": 0.1}, "protect_step_mm"),
    ({"open_position_mm": 80.0}, "open_position_mm"),
    ({"min_position_mm": 70.0}, "open_position_mm"),
    ({"effort_nm": 6.0}, "effort_nm"),
    ({"max_effort_nm": 6.0}, "max_effort_nm"),
    ({"intent_close_mm": 40.0}, "intent_open_mm"),
    ({"correction_cooldown_s": -0.1}, "correction_cooldown_s"),
    ({"slip_min_change_px": 0.0}, "slip_min_change_px"),
])
def test_config_validation_names_the_field(overrides: dict, field: str) -> None:
    with pytest.raises(ConfigError) as exc:
        from_mapping(ReflexConfig, overrides, "reflex")
    assert exc.value.field == f"reflex.{field}"
    with pytest.raises(ConfigError):
        ReflexController(dataclasses.replace(CFG, **overrides), THR)


def test_config_unknown_key_and_wrong_type_rejected() -> None:
    with pytest.raises(ConfigError) as exc:
        from_mapping(ReflexConfig, {"onset_fm": 1.5}, "reflex")
    assert exc.value.field == "reflex.onset_fm"
    with pytest.raises(ConfigError) as exc:
        from_mapping(ReflexConfig, {"onset_fn": "1.5"}, "reflex")
    assert exc.value.field == "reflex.onset_fn"


def test_default_config_is_valid_and_matches_paper_scale() -> None:
    CFG.validate()
    assert CFG.period_s == pytest.approx(1 / 25)
    assert (CFG.onset_fn, CFG.hold_target_fn) == (1.5, 2.41)
    assert CFG.hold_band_low == pytest.approx(2.41 - 0.7)
    assert CFG.hold_band_high == pytest.approx(2.41 + 0.7)


def test_defaults_toml_parses_and_lists_every_key() -> None:
    assert load_toml(ReflexConfig, DEFAULTS_TOML, "reflex") == ReflexConfig()
    assert load_toml(ArbiterConfig, DEFAULTS_TOML, "arbiter") == ArbiterConfig()
    data = tomllib.loads(DEFAULTS_TOML.read_text(encoding="utf-8"))
    assert set(data["reflex"]) == {f.name for f in dataclasses.fields(ReflexConfig)}
    assert set(data["arbiter"]) == {f.name for f in dataclasses.fields(ArbiterConfig)}
