"""Deterministic 25 Hz tactile reflex for the follower gripper (paper §Method, App. "Implementation Notes").

The reflex is a pure step function, ``reflex_step``, plus ``ReflexController``, a thin holder of its
memory. Everything it needs arrives as arguments (config, thresholds, memory, tactile metrics, operator
intent, measured gripper state and the injected time ``t_s``): no clock, no I/O, no randomness. The
real-time loop and the offline replay tool therefore produce bit-identical outputs from the same input
sequence. ``dt`` comes only from ``t_s`` differences (0 on the first step, never negative).

Reflex mode (``ControlMode.REFLEX``). The leader gripper opening is reduced to a binary intent with
hysteresis (closed at ``<= intent_close_mm``, open at ``>= intent_open_mm``, unchanged in between).
Closing the leader arms the reflex: CLOSING approaches at ``close_speed_mm_s`` until the weaker-side
proxy F_n,min reaches ``onset_fn`` (grasp onset, the paper's 1.5), then HOLDING runs the channels in
strict priority order on every step:

1. force protection: F_n,max > ``protect_fn`` → loosen by ``protect_step_mm`` (never rate-limited);
2. slip correction: ``shear_change_px`` above the noise-derived threshold on either side → tighten by
   ``slip_step_mm``, at most ``max_slip_tighten_mm`` in total per grasp;
3. over-compression relief: F_n,max > ``relief_fn`` or a centre-of-pressure cue → loosen by
   ``relief_step_mm``;
4. hold: keep F_n,min inside [``hold_band_low``, ``hold_band_high``] (teacher band 2.41 ± 0.7).

The highest channel whose cue is present owns the step even when it is rate-limited, so a lower
channel can never act against it (a relief loosen while slip is still present, say). A correction
state (SLIP_CORRECTION, RELIEF, PROTECTION) lasts one step; the next step is HOLDING again. Channels
2–4 share ``correction_cooldown_s``: after a corrective step a channel of equal or lower priority
waits out the cooldown (so one slip event, seen on several consecutive frames, tightens once), while a
higher-priority channel may act at once. Protection is also checked while CLOSING. Opening the leader
releases: RELEASING commands ``open_position_mm`` until the measured opening is within
``release_tolerance_mm`` of it, then IDLE. A close intent during RELEASING arms again.

The controller applies its own thresholds to ``shear_change_px`` (``ReflexThresholds``) and ignores
``SideMetrics.slip`` from the tactile pipeline, so a replay of logged metrics is self-contained and
its slip decisions depend only on the logged calibration and config.

Faults. In an active state (CLOSING, HOLDING or a correction state) a sensor error, a NaN metric or a
stale frame (``t_s - metrics.t_s > stale_after_periods * period_s``) enters FAULT: the commanded
position is frozen where it is (never tighter), event ``fault:<reason>``. Arming with a bad frame
faults at once instead of closing blind. Leaving FAULT needs an explicit re-arm: a rising edge of
``OperatorIntent.rearm``. With the leader open the re-arm releases (opening needs no tactile data);
with the leader closed it resumes the grasp through CLOSING (which passes straight to HOLDING when
F_n,min is already above onset) and is refused (``rearm_refused:<reason>``) while the fault persists.
Opening the leader alone does not leave FAULT: the fault must be acknowledged. (An open intent that
arrives on the same step as the bad frame, while still active, releases: opening is never tighter.)

Start / stop input (deployment, paper Algorithm 1). ``OperatorIntent.reflex_request`` overrides the
leader latch for one step: ``"start"`` latches the intent closed (the reflex arms and closes from where
the fingers are), ``"stop"`` latches it open (the reflex releases). With a NaN leader opening, as the
arbiter passes it, the latch then holds until the next request.

Manual mode (``ControlMode.MANUAL``). ``manual_steps`` moves the commanded position by
``manual_step_mm`` per press (+ closes, − opens), clamped to the stroke; tactile data is ignored (no
corrections, no faults). Switching to manual keeps an active grasp where it is (the command is held,
not opened) and drops any reflex state, a fault included, because the operator now owns the gripper.
Switching back to reflex hands the gripper to the leader intent: a closed leader arms the reflex from
the current position (it passes to HOLDING at once if the object is already held above onset), an
open leader releases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

from controller.config_loader import require
from controller.types import (
    ControlMode,
    GripperCommand,
    GripperState,
    NoiseStats,
    OperatorIntent,
    SensorNoise,
    SideMetrics,
    TactileMetrics,
)

PIPER_STROKE_MM = 70.0
"""Full Piper gripper stroke (``GripperCtrl`` range 0–70 mm)."""

PIPER_MAX_EFFORT_NM = 5.0
"""Piper gripper effort ceiling (``GripperCtrl`` effort 0–5000 × 0.001 N·m)."""


@dataclass(frozen=True, slots=True)
class ReflexConfig:
    """Thresholds, steps and limits of the reflex. F_n values are the dimensionless tactile proxy.

    The tactile pipeline scales F_n to roughly 10 × the normal force in newtons; the paper's onset
    (1.5) and teacher band (2.41 ± 0.7) are on that scale.
    """

    period_s: float = 0.04
    """Nominal control period (25 Hz); sets the staleness horizon and the approach-step cap."""
    stale_after_periods: float = 2.0
    """A tactile frame older than this many periods is stale (fault in an active state)."""

    onset_fn: float = 1.5
    """Grasp onset on F_n,min: CLOSING → HOLDING (the paper's CQ lower bound)."""
    hold_band_low: float = 1.71
    """Hold tightens when F_n,min falls below this (teacher band 2.41 − 0.7)."""
    hold_target_fn: float = 2.41
    """Centre of the hold band (teacher stable-hold reference); documents the band, not a setpoint."""
    hold_band_high: float = 3.11
    """Hold loosens when F_n,min rises above this (teacher band 2.41 + 0.7)."""
    relief_fn: float = 3.6
    """Over-compression relief when F_n,max exceeds this."""
    protect_fn: float = 4.5
    """Force protection (highest priority) when F_n,max exceeds this."""
    relief_cop_limit: float = 0.6
    """Relief when either side's |CoP| (normalized image units, 0..√2) exceeds this."""
    relief_cop_asym_limit: float = 0.8
    """Relief when the left/right CoP difference (normalized image units) exceeds this."""
    onset_noise_factor: float = 3.0
    """``onset_fn`` must exceed this × the non-contact F_n noise p99 of both sensors."""

    close_speed_mm_s: float = 10.0
    """Approach speed while CLOSING (0.4 mm per 25 Hz step)."""
    hold_step_mm: float = 0.2
    """Hold-band correction step."""
    slip_step_mm: float = 0.5
    """Tightening step per slip correction."""
    max_slip_tighten_mm: float = 3.0
    """Cap on the total slip tightening within one grasp (reset when the reflex is armed)."""
    relief_step_mm: float = 0.3
    """Loosening step per over-compression relief."""
    protect_step_mm: float = 1.0
    """Loosening step per force-protection step (larger than relief: it must win quickly)."""
    correction_cooldown_s: float = 0.2
    """Minimum time between corrective steps of equal or lower priority (hold, relief, slip)."""

    open_position_mm: float = 70.0
    """Commanded opening when released or idle (Piper stroke 0–70 mm)."""
    min_position_mm: float = 0.0
    """Smallest opening the reflex or the buttons may command."""
    release_tolerance_mm: float = 2.0
    """RELEASING ends (→ IDLE) once the measured opening is within this of ``open_position_mm``."""
    effort_nm: float = 1.0
    """Effort (torque) limit sent with every command."""
    max_effort_nm: float = PIPER_MAX_EFFORT_NM
    """Upper bound accepted for ``effort_nm`` (never above the Piper's 5 N·m)."""

    intent_close_mm: float = 20.0
    """Leader gripper opening at or below which the intent latches closed."""
    intent_open_mm: float = 35.0
    """Leader gripper opening at or above which the intent latches open."""
    manual_step_mm: float = 2.0
    """Coarse manual-mode button step."""

    slip_noise_factor: float = 3.0
    """Slip threshold = max(``slip_min_change_px``, factor × non-contact shear-change p99)."""
    slip_min_change_px: float = 0.3
    """Floor of the slip threshold, so a very quiet sensor does not flag every flicker."""

    def validate(self) -> None:
        require(self.period_s > 0, "period_s", "must be > 0")
        require(self.stale_after_periods >= 1.0, "stale_after_periods", "must be >= 1 period")
        require(self.onset_fn > 0, "onset_fn", "must be > 0")
        require(self.hold_band_low >= self.onset_fn, "hold_band_low", "must be >= onset_fn")
        require(self.hold_target_fn >= self.hold_band_low, "hold_target_fn", "must be >= hold_band_low")
        require(self.hold_band_high >= self.hold_target_fn, "hold_band_high", "must be >= hold_target_fn")
        require(self.hold_band_high > self.hold_band_low, "hold_band_high", "must be > hold_band_low")
        require(self.relief_fn > self.hold_band_high, "relief_fn", "must be > hold_band_high")
        require(self.protect_fn > self.relief_fn, "protect_fn", "must be > relief_fn")
        require(self.relief_cop_limit > 0, "relief_cop_limit", "must be > 0")
        require(self.relief_cop_asym_limit > 0, "relief_cop_asym_limit", "must be > 0")
        require(self.onset_noise_factor >= 1.0, "onset_noise_factor", "must be >= 1")
        for name in ("close_speed_mm_s", "hold_step_mm", "slip_step_mm", "relief_step_mm",
                     "protect_step_mm", "manual_step_mm"):
            require(getattr(self, name) > 0, name, "must be > 0")
        require(self.protect_step_mm >= self.relief_step_mm, "protect_step_mm", "must be >= relief_step_mm")
        require(self.max_slip_tighten_mm >= 0, "max_slip_tighten_mm", "must be >= 0")
        require(self.correction_cooldown_s >= 0, "correction_cooldown_s", "must be >= 0")
        require(self.min_position_mm >= 0, "min_position_mm", "must be >= 0")
        require(self.open_position_mm > self.min_position_mm, "open_position_mm", "must be > min_position_mm")
        require(self.open_position_mm <= PIPER_STROKE_MM, "open_position_mm",
                f"must be <= the {PIPER_STROKE_MM:g} mm Piper stroke")
        require(0 < self.release_tolerance_mm < self.open_position_mm - self.min_position_mm,
                "release_tolerance_mm", "must be > 0 and smaller than the stroke")
        require(0 < self.max_effort_nm <= PIPER_MAX_EFFORT_NM, "max_effort_nm",
                f"must be in (0, {PIPER_MAX_EFFORT_NM:g}] N·m")
        require(0 < self.effort_nm <= self.max_effort_nm, "effort_nm", "must be in (0, max_effort_nm]")
        require(self.intent_close_mm >= 0, "intent_close_mm", "must be >= 0")
        require(self.intent_open_mm > self.intent_close_mm, "intent_open_mm", "must be > intent_close_mm")
        require(self.slip_noise_factor > 0, "slip_noise_factor", "must be > 0")
        require(self.slip_min_change_px > 0, "slip_min_change_px", "must be > 0")

    @property
    def stale_after_s(self) -> float:
        return self.stale_after_periods * self.period_s


def _check_noise(stats: NoiseStats, field: str) -> None:
    for name in ("mean", "std", "p99"):
        require(math.isfinite(getattr(stats, name)), f"{field}.{name}", "must be finite")
    require(stats.std >= 0, f"{field}.std", "must be >= 0")


@dataclass(frozen=True, slots=True)
class ReflexThresholds:
    """Per-sensor detection thresholds the reflex actually uses, derived from calibration noise."""

    slip_change_px_left: float
    """Slip when the left sensor's ``shear_change_px`` exceeds this."""
    slip_change_px_right: float
    fn_noise_p99_left: float
    """Non-contact F_n noise p99 of the left sensor (kept for logs and the onset check)."""
    fn_noise_p99_right: float

    @classmethod
    def from_noise(cls, config: ReflexConfig, left: SensorNoise, right: SensorNoise) -> ReflexThresholds:
        """Noise-statistics-driven thresholds (TactileReflex): slip = max(floor, factor × p99).

        Raises ``ConfigError`` when the noise statistics are not finite or when ``onset_fn`` lies
        inside the F_n noise (onset ≤ ``onset_noise_factor`` × p99): onset would then fire on noise.
        """
        config.validate()
        for side, noise in (("left", left), ("right", right)):
            _check_noise(noise.fn, f"{side}.fn")
            _check_noise(noise.shear_change_px, f"{side}.shear_change_px")
        fn_floor = config.onset_noise_factor * max(left.fn.p99, right.fn.p99)
        require(config.onset_fn > fn_floor, "onset_fn",
                f"{config.onset_fn:g} is inside the F_n noise (needs > {config.onset_noise_factor:g} × p99 "
                f"= {fn_floor:.4g}); recalibrate the baseline or raise onset_fn")

        def slip(noise: SensorNoise) -> float:
            return max(config.slip_min_change_px, config.slip_noise_factor * noise.shear_change_px.p99)

        return cls(slip(left), slip(right), left.fn.p99, right.fn.p99)

    @classmethod
    def default(cls, config: ReflexConfig | None = None) -> ReflexThresholds:
        """Thresholds for a noiseless sensor (slip threshold = the configured floor); tests and sim."""
        config = config or ReflexConfig()
        return cls(config.slip_min_change_px, config.slip_min_change_px, 0.0, 0.0)

    def slip_threshold(self, left: bool) -> float:
        return self.slip_change_px_left if left else self.slip_change_px_right


class ReflexState(StrEnum):
    IDLE = "idle"
    """Open, waiting for a close intent."""
    CLOSING = "closing"
    HOLDING = "holding"
    SLIP_CORRECTION = "slip_correction"
    RELIEF = "relief"
    """Over-compression relief step."""
    PROTECTION = "protection"
    RELEASING = "releasing"
    MANUAL = "manual"
    FAULT = "fault"


ACTIVE_STATES = frozenset({ReflexState.CLOSING, ReflexState.HOLDING, ReflexState.SLIP_CORRECTION,
                           ReflexState.RELIEF, ReflexState.PROTECTION})
"""States in which the reflex acts on tactile data and therefore faults on bad data."""


class CorrectiveAction(StrEnum):
    """The discrete action taken at one step (logged to CSV alongside the state)."""

    NONE = "none"
    APPROACH = "approach"
    HOLD_TIGHTEN = "hold_tighten"
    HOLD_LOOSEN = "hold_loosen"
    SLIP_TIGHTEN = "slip_tighten"
    RELIEF_LOOSEN = "relief_loosen"
    PROTECT_LOOSEN = "protect_loosen"
    RELEASE = "release"
    MANUAL_CLOSE = "manual_close"
    MANUAL_OPEN = "manual_open"
    FAULT_FREEZE = "fault_freeze"


# Channel priorities for the shared cooldown: a channel may pre-empt the cooldown of a lower one.
_PRIORITY_NONE = -1
_PRIORITY_HOLD = 0
_PRIORITY_RELIEF = 1
_PRIORITY_SLIP = 2
_PRIORITY_PROTECT = 3


@dataclass(frozen=True, slots=True)
class ReflexMemory:
    """Complete controller state between steps (the only thing ``reflex_step`` carries over)."""

    state: ReflexState
    commanded_mm: float
    """Last commanded opening; corrections step from here, FAULT freezes it."""
    intent_closed: bool
    """Hysteresis latch of the leader intent."""
    onset_reached: bool
    """F_n,min reached onset in the current grasp (HOLDING logic instead of approach)."""
    slip_tightened_mm: float
    """Slip tightening applied in the current grasp (capped by ``max_slip_tighten_mm``)."""
    last_correction_t_s: float | None
    last_correction_priority: int
    last_t_s: float | None
    fault_reason: str | None
    rearm_held: bool
    """``intent.rearm`` of the previous step: re-arm reacts to its rising edge only."""

    @classmethod
    def initial(cls, config: ReflexConfig, opening_mm: float) -> ReflexMemory:
        """IDLE with the command seeded at the measured opening (manual mode starts from there)."""
        start = opening_mm if math.isfinite(opening_mm) else config.open_position_mm
        return cls(state=ReflexState.IDLE, commanded_mm=_clamp(config, start), intent_closed=False,
                   onset_reached=False, slip_tightened_mm=0.0, last_correction_t_s=None,
                   last_correction_priority=_PRIORITY_NONE, last_t_s=None, fault_reason=None,
                   rearm_held=False)


@dataclass(frozen=True, slots=True)
class ReflexOutput:
    """What one step produces: the gripper command plus what to log."""

    command: GripperCommand
    state: ReflexState
    action: CorrectiveAction
    events: tuple[str, ...]
    intent_closed: bool


def _clamp(config: ReflexConfig, position_mm: float) -> float:
    return min(config.open_position_mm, max(config.min_position_mm, position_mm))


def latch_intent(config: ReflexConfig, closed: bool, leader_gripper_mm: float) -> bool:
    """Binary close intent with hysteresis; a NaN reading keeps the latch."""
    if leader_gripper_mm <= config.intent_close_mm:
        return True
    if leader_gripper_mm >= config.intent_open_mm:
        return False
    return closed


def fault_reason(config: ReflexConfig, metrics: TactileMetrics, t_s: float) -> str | None:
    """``sensor_error``, ``nan`` or ``stale_frame`` (checked in that order), or None when usable.

    A frame stamped later than ``t_s`` (clock skew) is not treated as stale.
    """
    if metrics.error is not None:
        return "sensor_error"
    if not metrics.valid:
        return "nan"
    if t_s - metrics.t_s > config.stale_after_s:
        return "stale_frame"
    return None


def _slip_detected(thresholds: ReflexThresholds, metrics: TactileMetrics) -> bool:
    return (metrics.left.shear_change_px > thresholds.slip_change_px_left
            or metrics.right.shear_change_px > thresholds.slip_change_px_right)


def _cop_cue(config: ReflexConfig, metrics: TactileMetrics) -> bool:
    # CoP is only meaningful with a firm two-sided contact; below the hold band a loosen would fight
    # the hold channel and a CoP shift is geometry, not compression.
    if metrics.fn_min < config.hold_band_low:
        return False
    left: SideMetrics = metrics.left
    right: SideMetrics = metrics.right
    cop_mag = max(math.hypot(left.cop_x, left.cop_y), math.hypot(right.cop_x, right.cop_y))
    if cop_mag > config.relief_cop_limit:
        return True
    return math.hypot(left.cop_x - right.cop_x, left.cop_y - right.cop_y) > config.relief_cop_asym_limit


def _may_act(config: ReflexConfig, memory: ReflexMemory, priority: int, t_s: float) -> bool:
    if memory.last_correction_t_s is None or priority > memory.last_correction_priority:
        return True
    return t_s - memory.last_correction_t_s >= config.correction_cooldown_s


def _arm(config: ReflexConfig, memory: ReflexMemory, gripper: GripperState) -> ReflexMemory:
    """Start a fresh grasp. The approach starts where the fingers are when they are already closer
    than the command (e.g. still opening), so no time is spent on empty travel."""
    start = memory.commanded_mm
    if math.isfinite(gripper.opening_mm):
        start = min(start, gripper.opening_mm)
    return replace(memory, state=ReflexState.CLOSING, commanded_mm=_clamp(config, start), onset_reached=False,
                   slip_tightened_mm=0.0, last_correction_t_s=None,
                   last_correction_priority=_PRIORITY_NONE, fault_reason=None)


def _release(config: ReflexConfig, memory: ReflexMemory, gripper: GripperState,
             events: list[str]) -> tuple[ReflexMemory, CorrectiveAction]:
    memory = replace(memory, state=ReflexState.RELEASING, commanded_mm=config.open_position_mm,
                     onset_reached=False, fault_reason=None)
    if gripper.opening_mm >= config.open_position_mm - config.release_tolerance_mm:
        memory = replace(memory, state=ReflexState.IDLE)
        events.append("released")
    return memory, CorrectiveAction.RELEASE


def _correct(memory: ReflexMemory, config: ReflexConfig, state: ReflexState, delta_mm: float,
             priority: int, t_s: float) -> ReflexMemory:
    """Apply one corrective step (+ opens, − closes) and record it for the cooldown."""
    return replace(memory, state=state, commanded_mm=_clamp(config, memory.commanded_mm + delta_mm),
                   last_correction_t_s=t_s, last_correction_priority=priority)


def _active_step(config: ReflexConfig, thresholds: ReflexThresholds, memory: ReflexMemory,
                 metrics: TactileMetrics, t_s: float, dt_s: float,
                 events: list[str]) -> tuple[ReflexMemory, CorrectiveAction]:
    """One step of CLOSING/HOLDING with good tactile data: protection > (onset|slip > relief > hold)."""
    if metrics.fn_max > config.protect_fn:
        events.append("protection")
        protected = _correct(memory, config, ReflexState.PROTECTION, config.protect_step_mm,
                             _PRIORITY_PROTECT, t_s)
        return protected, CorrectiveAction.PROTECT_LOOSEN

    if not memory.onset_reached:
        if metrics.fn_min >= config.onset_fn:
            events.append("onset")
            return replace(memory, state=ReflexState.HOLDING, onset_reached=True), CorrectiveAction.NONE
        # After a protection step the approach waits out the cooldown so the finger does not re-press
        # at once; a late step closes no more than the staleness horizon's worth.
        if not _may_act(config, memory, _PRIORITY_NONE, t_s):
            return replace(memory, state=ReflexState.CLOSING), CorrectiveAction.NONE
        step_mm = config.close_speed_mm_s * min(dt_s, config.stale_after_s)
        memory = replace(memory, state=ReflexState.CLOSING,
                         commanded_mm=_clamp(config, memory.commanded_mm - step_mm))
        return memory, CorrectiveAction.APPROACH

    holding = replace(memory, state=ReflexState.HOLDING)
    if _slip_detected(thresholds, metrics):
        if not _may_act(config, memory, _PRIORITY_SLIP, t_s):
            return holding, CorrectiveAction.NONE
        remaining_mm = config.max_slip_tighten_mm - memory.slip_tightened_mm
        target_mm = _clamp(config, memory.commanded_mm - min(config.slip_step_mm, remaining_mm))
        applied_mm = memory.commanded_mm - target_mm
        if applied_mm <= 0.0:
            events.append("slip_capped")
            return holding, CorrectiveAction.NONE
        events.append("slip")
        corrected = _correct(memory, config, ReflexState.SLIP_CORRECTION, -applied_mm, _PRIORITY_SLIP, t_s)
        return replace(corrected, slip_tightened_mm=memory.slip_tightened_mm + applied_mm), \
            CorrectiveAction.SLIP_TIGHTEN

    if metrics.fn_max > config.relief_fn or _cop_cue(config, metrics):
        if not _may_act(config, memory, _PRIORITY_RELIEF, t_s):
            return holding, CorrectiveAction.NONE
        events.append("relief")
        return (_correct(memory, config, ReflexState.RELIEF, config.relief_step_mm, _PRIORITY_RELIEF, t_s),
                CorrectiveAction.RELIEF_LOOSEN)

    fn_min = metrics.fn_min
    if fn_min < config.hold_band_low or fn_min > config.hold_band_high:
        if not _may_act(config, memory, _PRIORITY_HOLD, t_s):
            return holding, CorrectiveAction.NONE
        if fn_min < config.hold_band_low:
            return (_correct(holding, config, ReflexState.HOLDING, -config.hold_step_mm, _PRIORITY_HOLD, t_s),
                    CorrectiveAction.HOLD_TIGHTEN)
        return (_correct(holding, config, ReflexState.HOLDING, config.hold_step_mm, _PRIORITY_HOLD, t_s),
                CorrectiveAction.HOLD_LOOSEN)
    return holding, CorrectiveAction.NONE


def _manual_step(config: ReflexConfig, memory: ReflexMemory, intent: OperatorIntent,
                 events: list[str]) -> tuple[ReflexMemory, CorrectiveAction]:
    if memory.state is not ReflexState.MANUAL:
        events.append("mode:manual")
    steps = intent.manual_steps
    position = _clamp(config, memory.commanded_mm - steps * config.manual_step_mm)
    action = CorrectiveAction.NONE
    if steps > 0:
        action = CorrectiveAction.MANUAL_CLOSE
    elif steps < 0:
        action = CorrectiveAction.MANUAL_OPEN
    memory = replace(memory, state=ReflexState.MANUAL, commanded_mm=position, onset_reached=False,
                     fault_reason=None)
    return memory, action


def reflex_step(config: ReflexConfig, thresholds: ReflexThresholds, memory: ReflexMemory,
                metrics: TactileMetrics, intent: OperatorIntent, gripper: GripperState,
                t_s: float) -> tuple[ReflexMemory, ReflexOutput]:
    """Advance the reflex by one control step. Pure: the same arguments always give the same result."""
    dt_s = 0.0 if memory.last_t_s is None else max(0.0, t_s - memory.last_t_s)
    intent_closed = latch_intent(config, memory.intent_closed, intent.leader_gripper_mm)
    if intent.reflex_request == "start":
        intent_closed = True
    elif intent.reflex_request == "stop":
        intent_closed = False
    rearm_edge = intent.rearm and not memory.rearm_held
    memory = replace(memory, intent_closed=intent_closed, last_t_s=t_s, rearm_held=intent.rearm)
    events: list[str] = []

    if intent.mode is ControlMode.MANUAL:
        memory, action = _manual_step(config, memory, intent, events)
    else:
        memory, action = _reflex_mode_step(config, thresholds, memory, metrics, gripper, t_s, dt_s,
                                           rearm_edge, events)

    command = GripperCommand(position_mm=_clamp(config, memory.commanded_mm),
                             effort_nm=min(config.effort_nm, config.max_effort_nm))
    output = ReflexOutput(command=command, state=memory.state, action=action, events=tuple(events),
                          intent_closed=intent_closed)
    return memory, output


def _reflex_mode_step(config: ReflexConfig, thresholds: ReflexThresholds, memory: ReflexMemory,
                      metrics: TactileMetrics, gripper: GripperState, t_s: float, dt_s: float,
                      rearm_edge: bool, events: list[str]) -> tuple[ReflexMemory, CorrectiveAction]:
    reason = fault_reason(config, metrics, t_s)
    state = memory.state

    if state is ReflexState.MANUAL:
        events.append("mode:reflex")
        state = ReflexState.RELEASING if not memory.intent_closed else ReflexState.IDLE

    if state is ReflexState.FAULT:
        if not rearm_edge:
            return memory, CorrectiveAction.FAULT_FREEZE
        if not memory.intent_closed:
            events.append("rearmed")
            return _release(config, memory, gripper, events)
        if reason is not None:
            events.append(f"rearm_refused:{reason}")
            return memory, CorrectiveAction.FAULT_FREEZE
        events.append("rearmed")
        state = ReflexState.IDLE  # falls through to arming below

    if state in (ReflexState.IDLE, ReflexState.RELEASING):
        if not memory.intent_closed:
            if state is ReflexState.IDLE:
                return replace(memory, state=ReflexState.IDLE,
                               commanded_mm=config.open_position_mm), CorrectiveAction.NONE
            return _release(config, memory, gripper, events)
        events.append("armed")
        memory = _arm(config, memory, gripper)
        state = ReflexState.CLOSING

    # Active states from here on.
    if not memory.intent_closed:
        events.append("disarmed")
        return _release(config, memory, gripper, events)
    if reason is not None:
        events.append(f"fault:{reason}")
        return replace(memory, state=ReflexState.FAULT, fault_reason=reason), CorrectiveAction.FAULT_FREEZE
    return _active_step(config, thresholds, memory, metrics, t_s, dt_s, events)


class ReflexController:
    """Holds the reflex memory between steps; used by the real-time loop and by replay alike."""

    def __init__(self, config: ReflexConfig, thresholds: ReflexThresholds,
                 initial_opening_mm: float = PIPER_STROKE_MM) -> None:
        config.validate()
        self._config = config
        self._thresholds = thresholds
        self._memory = ReflexMemory.initial(config, initial_opening_mm)

    @property
    def config(self) -> ReflexConfig:
        return self._config

    @property
    def thresholds(self) -> ReflexThresholds:
        return self._thresholds

    @property
    def memory(self) -> ReflexMemory:
        return self._memory

    @property
    def state(self) -> ReflexState:
        return self._memory.state

    def step(self, metrics: TactileMetrics, intent: OperatorIntent, gripper_state: GripperState,
             t_s: float) -> ReflexOutput:
        self._memory, output = reflex_step(self._config, self._thresholds, self._memory, metrics, intent,
                                           gripper_state, t_s)
        return output

    def reset(self, opening_mm: float = PIPER_STROKE_MM) -> None:
        """Back to IDLE with the command seeded at ``opening_mm``; all grasp and fault state dropped."""
        self._memory = ReflexMemory.initial(self._config, opening_mm)


__all__ = [
    "ACTIVE_STATES",
    "PIPER_MAX_EFFORT_NM",
    "PIPER_STROKE_MM",
    "CorrectiveAction",
    "ReflexConfig",
    "ReflexController",
    "ReflexMemory",
    "ReflexOutput",
    "ReflexState",
    "ReflexThresholds",
    "fault_reason",
    "latch_intent",
    "reflex_step",
]
