"""Simulated operators: a scripted leader-arm pick-and-place and a human manual-mode button model.

``ScriptedOperator`` moves the SO101 leader through approach → descend → grasp → lift → transport →
place → release → retreat. Waypoints are solved with the Piper IK, mapped back through the teleop
mapping to leader joints and joined by minimum-jerk segments; timing, aim and heights vary with the
seed, and a small physiological tremor rides on the hand. The grasp and release phases depend on the
mode:

* reflex mode — the operator closes the leader gripper (the binary intent) and lifts once the GUI
  shows the reflex holding for a moment; at the place pose they open it again;
* manual mode — the gripper buttons own the gripper: ``HumanButtonModel`` presses them.

``HumanButtonModel`` is the delayed human loop the paper identifies as the collection bottleneck: it
perceives the GUI's F_n and the camera with a perception–reaction delay, decides after a decision
time, presses coarse fixed-step buttons, and overshoots because presses keep coming while its
perception lags. Its parameters (``HumanModelConfig``) are textbook human-performance numbers, not
fitted to any outcome table; docs/simulation.md gives the sources of each.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from controller.config_loader import require
from controller.hardware.interfaces import JointLimits
from controller.sim.kinematics import IKError, solve_ik, tcp_pose
from controller.sim.scenario import Scenario
from controller.teleop import ButtonPanel, TeleopConfig, leader_for
from controller.types import ControlMode


class Phase(StrEnum):
    APPROACH = "approach"
    DESCEND = "descend"
    SETTLE = "settle"
    GRASP = "grasp"
    LIFT = "lift"
    TRANSPORT = "transport"
    PLACE = "place"
    SET_DOWN = "set_down"
    RELEASE = "release"
    RETREAT = "retreat"
    DONE = "done"


CARRY_PHASES = frozenset({Phase.LIFT, Phase.TRANSPORT, Phase.PLACE})


PHASE_DURATIONS = (
    "approach_s", "descend_s", "settle_s", "confirm_hold_s", "lift_s", "transport_s", "place_s",
    "set_down_s", "retreat_s",
)
"""The fields of ``OperatorTiming``: (low, high) ranges in seconds, each drawn once per episode."""


@dataclass(frozen=True, slots=True)
class OperatorView:
    """What the operator can perceive at one instant: the GUI plus what the cameras/eyes show."""

    t_s: float
    fn_min: float
    """GUI F_n,min (NaN when the GUI has nothing yet)."""
    fn_max: float
    slip: bool
    """GUI slip indicator."""
    reflex_state: str
    gripper_opening_mm: float
    cup_gap_mm: float
    """Free gap between each finger and the cup wall at the pads (NaN when the pads are not at it)."""
    dent_visible: bool
    migration_mm: float
    tilt_deg: float
    grasp_height_m: float | None
    """Height of the grasp line above the cup's bottom (None when not grasped)."""
    cup_diameter_mm: float
    """Wall diameter at the pads (what the operator must open beyond to let go)."""
    rim_diameter_mm: float
    """The fingers must clear the rim on the way up after letting go."""

    def released_at(self, margin_mm: float) -> float:
        """Opening at which the operator sees the cup free and the fingers clear of the rim."""
        return max(self.cup_diameter_mm + margin_mm, self.rim_diameter_mm + 2.0)


@dataclass(frozen=True, slots=True)
class OperatorTiming:
    """Uniform ranges (s) of the phase durations; each episode draws its own."""

    approach_s: tuple[float, float] = (1.3, 2.0)
    descend_s: tuple[float, float] = (0.9, 1.4)
    settle_s: tuple[float, float] = (0.15, 0.35)
    confirm_hold_s: tuple[float, float] = (0.4, 0.8)
    """Reflex mode: how long the operator watches the reflex hold before lifting."""
    lift_s: tuple[float, float] = (0.7, 1.1)
    transport_s: tuple[float, float] = (1.3, 2.0)
    place_s: tuple[float, float] = (0.9, 1.4)
    set_down_s: tuple[float, float] = (0.2, 0.4)
    retreat_s: tuple[float, float] = (0.6, 0.9)
    grasp_timeout_s: float = 8.0
    release_timeout_s: float = 4.0

    def validate(self) -> None:
        for name in PHASE_DURATIONS:
            lo, hi = getattr(self, name)
            require(0 < lo <= hi, name, "needs 0 < low <= high")
        require(self.grasp_timeout_s > 0, "grasp_timeout_s", "must be > 0")
        require(self.release_timeout_s > 0, "release_timeout_s", "must be > 0")


@dataclass(frozen=True, slots=True)
class PathVariation:
    """How the hand's path varies between episodes (metres; uniform half-ranges or s.d.)."""

    grasp_height_m: tuple[float, float] = (0.036, 0.050)
    """Pad centre above the table at the grasp."""
    aim_across_sd_m: float = 0.0025
    """Aim error across the pads (shifts the patch on the sensor)."""
    aim_along_sd_m: float = 0.0008
    """Aim error along the closing axis (the fingers must clear the rim)."""
    lift_m: tuple[float, float] = (0.05, 0.08)
    arc_m: tuple[float, float] = (0.0, 0.03)
    place_aim_sd_m: float = 0.004
    touch_press_m: tuple[float, float] = (-0.002, 0.0025)
    """How far below (+) or above (−) the first table contact the hand stops when setting down."""
    pitch_deg: tuple[float, float] = (12.0, 18.0)
    """Tool pitch about the closing axis (the Piper wrist cannot point straight down everywhere)."""
    tremor_rad: float = 0.0015
    """Amplitude of physiological tremor on each leader joint (≈0.5 mm at the hand)."""

    def validate(self) -> None:
        require(
            0.0 < self.grasp_height_m[0] <= self.grasp_height_m[1], "grasp_height_m", "needs 0 < low <= high"
        )
        for name in ("aim_across_sd_m", "aim_along_sd_m", "place_aim_sd_m", "tremor_rad"):
            require(getattr(self, name) >= 0, name, "must be >= 0")


@dataclass(frozen=True, slots=True)
class HumanModelConfig:
    """The manual-mode operator: perception, reaction, decision and button execution.

    Ranges are uniform draws per episode (one operator's state of the day); every individual event
    adds ``jitter_s`` of Gaussian timing noise.
    """

    reaction_s: tuple[float, float] = (0.20, 0.30)
    """Simple visual reaction time (≈200–300 ms for an expected visual stimulus)."""
    decision_s: tuple[float, float] = (0.25, 0.50)
    """Extra time to read a number off the GUI and pick a button (a two-choice decision)."""
    jitter_s: float = 0.04
    press_interval_s: tuple[float, float] = (0.18, 0.28)
    """Interval of deliberate repeated presses (≈4–5 presses/s)."""
    gui_latency_s: float = 0.1
    """GUI refresh and display lag on top of the tactile pipeline."""
    fn_reading_noise: float = 0.15
    """Relative error reading F_n off a live, flickering number or bar."""
    gap_judgement_mm: tuple[float, float] = (1.0, 2.0)
    """S.d. of judging the finger–wall gap on the camera (a translucent wall is hard to see)."""
    opaque_gap_factor: float = 0.6
    """An opaque cup with crisp edges (the paper cup) is judged this much more precisely."""
    careful_gap_mm: float = 3.0
    """Below this judged gap the operator stops rapid pressing and presses one step at a time."""
    contact_fn: float = 1.5
    """The GUI's contact line (the reflex's onset): below it the grasp looks too weak."""
    high_fn: float = 4.5
    """The GUI's protection line: above it the grasp looks too hard."""
    settle_look_s: tuple[float, float] = (0.4, 0.8)
    """Watching the result of a press before judging it."""
    max_corrections: int = 3
    """After this many corrections the operator accepts the grasp and lifts."""
    monitor_refractory_s: float = 1.0
    """During the carry, at most one corrective press per this interval."""
    migration_seen_mm: float = 1.5
    """Migration of the cup in the fingers that a person notices on the video unprompted."""
    tilt_seen_deg: float = 3.0
    slip_cue_s: float = 1.0
    """A GUI slip flag makes the operator look closely at the video for this long."""
    cued_migration_seen_mm: float = 0.75
    """Migration noticed while looking for it after a slip flag (a cued search finds half the change)."""
    cued_tilt_seen_deg: float = 1.5
    release_margin_mm: float = 8.0
    """Opening beyond the wall diameter at which the operator sees the cup free."""

    def validate(self) -> None:
        for name in ("reaction_s", "decision_s", "press_interval_s", "gap_judgement_mm", "settle_look_s"):
            lo, hi = getattr(self, name)
            require(0 < lo <= hi, name, "needs 0 < low <= high")
        require(self.jitter_s >= 0, "jitter_s", "must be >= 0")
        require(self.gui_latency_s >= 0, "gui_latency_s", "must be >= 0")
        require(0 <= self.fn_reading_noise < 1, "fn_reading_noise", "must be in [0, 1)")
        require(0 < self.opaque_gap_factor <= 1, "opaque_gap_factor", "must be in (0, 1]")
        require(self.careful_gap_mm > 0, "careful_gap_mm", "must be > 0")
        require(0 < self.contact_fn < self.high_fn, "high_fn", "must exceed contact_fn > 0")
        require(self.max_corrections >= 0, "max_corrections", "must be >= 0")
        require(self.monitor_refractory_s >= 0, "monitor_refractory_s", "must be >= 0")
        require(self.slip_cue_s >= 0, "slip_cue_s", "must be >= 0")
        require(0 < self.cued_migration_seen_mm <= self.migration_seen_mm, "cued_migration_seen_mm",
                "must be in (0, migration_seen_mm]")
        require(0 < self.cued_tilt_seen_deg <= self.tilt_seen_deg, "cued_tilt_seen_deg",
                "must be in (0, tilt_seen_deg]")
        require(self.release_margin_mm > 0, "release_margin_mm", "must be > 0")


def _min_jerk(s: float) -> float:
    s = min(1.0, max(0.0, s))
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


@dataclass(slots=True)
class _Segment:
    t0: float
    duration: float
    points: list[tuple[float, ...]]
    """Joint-space via points (first = start); traversed at even spacing with one min-jerk profile."""

    def at(self, t: float) -> tuple[float, ...]:
        s = _min_jerk((t - self.t0) / self.duration) if self.duration > 0 else 1.0
        n = len(self.points) - 1
        x = s * n
        i = min(n - 1, int(x))
        f = x - i
        a, b = self.points[i], self.points[i + 1]
        return tuple(av + f * (bv - av) for av, bv in zip(a, b, strict=True))

    def done(self, t: float) -> bool:
        return t >= self.t0 + self.duration


class HumanButtonModel:
    """Presses the manual-mode gripper buttons like a person watching the GUI and the camera."""

    def __init__(self, config: HumanModelConfig, rng: np.random.Generator, opaque_cup: bool) -> None:
        config.validate()
        self.config = config
        self._rng = rng
        self.reaction_s = float(rng.uniform(*config.reaction_s))
        self.decision_s = float(rng.uniform(*config.decision_s))
        self.press_interval_s = float(rng.uniform(*config.press_interval_s))
        gap_sd = float(rng.uniform(*config.gap_judgement_mm))
        self.gap_sd_mm = gap_sd * (config.opaque_gap_factor if opaque_cup else 1.0)
        self._history: deque[OperatorView] = deque(maxlen=120)
        self.state = "idle"
        self._next_s = 0.0
        self.corrections = 0
        self.satisfied = False
        self._last_monitor_press_s = -math.inf
        self._pending: list[tuple[float, int]] = []
        self._seen_migration_mm = 0.0
        self._seen_tilt_deg = 0.0
        self._monitor_since_s = math.inf
        self._cued_until_s = -math.inf
        self.presses = 0

    # --- perception ------------------------------------------------------------------------------

    def _jitter(self) -> float:
        return abs(float(self._rng.normal(0.0, self.config.jitter_s)))

    def _seen(self, now_s: float, delay_s: float) -> OperatorView | None:
        """The newest view at least ``delay_s`` old (what the brain is working on now)."""
        cutoff = now_s - delay_s
        for view in reversed(self._history):
            if view.t_s <= cutoff:
                return view
        return None

    def _read_fn(self, view: OperatorView) -> float:
        if not math.isfinite(view.fn_min):
            return 0.0
        return max(0.0, view.fn_min * (1.0 + float(self._rng.normal(0.0, self.config.fn_reading_noise))))

    # --- actions ---------------------------------------------------------------------------------

    def _press(self, buttons: ButtonPanel, steps: int) -> None:
        if steps > 0:
            buttons.press_close(steps)
        elif steps < 0:
            buttons.press_open(-steps)
        self.presses += abs(steps)

    def _schedule(self, at_s: float, steps: int) -> None:
        self._pending.append((at_s, steps))

    def _flush(self, now_s: float, buttons: ButtonPanel) -> None:
        due = [p for p in self._pending if p[0] <= now_s]
        if due:
            self._pending = [p for p in self._pending if p[0] > now_s]
            for _, steps in due:
                self._press(buttons, steps)

    # --- phases ----------------------------------------------------------------------------------

    def start_grasp(self, now_s: float) -> None:
        self.state = "close_fast"
        self._next_s = now_s + self.reaction_s + self._jitter()
        self.corrections = 0
        self.satisfied = False

    def start_release(self, now_s: float) -> None:
        self.state = "release"
        self._pending.clear()
        self._next_s = now_s + self.reaction_s + self._jitter()

    def start_monitor(self, view: OperatorView) -> None:
        """The lift begins: watch the carry. What the GUI showed before this moment (the grasp on
        the table) is no longer the question and is not acted on."""
        self.state = "monitor"
        self._seen_migration_mm = view.migration_mm
        self._seen_tilt_deg = view.tilt_deg
        self._monitor_since_s = view.t_s
        self._cued_until_s = -math.inf

    def update(self, view: OperatorView, buttons: ButtonPanel) -> None:
        """Observe ``view`` and press buttons as the person would at ``view.t_s``."""
        self._history.append(view)
        now = view.t_s
        self._flush(now, buttons)
        cfg = self.config
        state = self.state
        if state == "close_fast" and now >= self._next_s:
            seen = self._seen(now, self.reaction_s)
            gap = math.nan if seen is None else seen.cup_gap_mm
            judged = gap + float(self._rng.normal(0.0, self.gap_sd_mm)) if math.isfinite(gap) else math.inf
            if judged > cfg.careful_gap_mm:
                self._press(buttons, 1)
                self._next_s = now + self.press_interval_s + self._jitter()
            else:
                self.state = "careful"
                self._next_s = now + self.decision_s + self._jitter()
        elif state == "careful" and now >= self._next_s:
            seen = self._seen(now, self.reaction_s + cfg.gui_latency_s)
            if seen is not None and self._read_fn(seen) < cfg.contact_fn and not seen.dent_visible:
                self._press(buttons, 1)
                self._next_s = (
                    now + float(self._rng.uniform(*cfg.settle_look_s)) + self.decision_s + self._jitter()
                )
            else:
                self.state = "adjust"
                self._next_s = now + float(self._rng.uniform(*cfg.settle_look_s))
        elif state == "adjust" and now >= self._next_s:
            seen = self._seen(now, self.reaction_s + cfg.gui_latency_s)
            if seen is None:
                return
            fn = self._read_fn(seen)
            if self.corrections >= cfg.max_corrections:
                self.satisfied = True
                self.state = "wait"
            elif seen.dent_visible or fn > cfg.high_fn:
                self._press(buttons, -1)
                self.corrections += 1
                self._next_s = (
                    now + float(self._rng.uniform(*cfg.settle_look_s)) + self.decision_s + self._jitter()
                )
            elif fn < cfg.contact_fn:
                self._press(buttons, 1)
                self.corrections += 1
                self._next_s = (
                    now + float(self._rng.uniform(*cfg.settle_look_s)) + self.decision_s + self._jitter()
                )
            else:
                self.satisfied = True
                self.state = "wait"
        elif state == "monitor":
            self._monitor(now, cfg)
        elif state == "release" and now >= self._next_s:
            seen = self._seen(now, self.reaction_s)
            if seen is not None and seen.gripper_opening_mm < seen.released_at(cfg.release_margin_mm):
                self._press(buttons, -1)
                self._next_s = now + self.press_interval_s + self._jitter()
            elif seen is not None:
                self.state = "released"

    def _monitor(self, now: float, cfg: HumanModelConfig) -> None:
        if now - self._last_monitor_press_s < cfg.monitor_refractory_s or self._pending:
            return
        seen = self._seen(now, self.reaction_s + cfg.gui_latency_s)
        if seen is None or seen.t_s < self._monitor_since_s:
            return  # still perceiving the moment before the lift
        act_at = now + self.decision_s + self._jitter()
        if seen.dent_visible:
            self._schedule(act_at, -1)
            self._last_monitor_press_s = act_at
            return
        # A slip flag is a cue, not an order: the operator looks at the video and closes only when
        # the cup visibly moves in the fingers (a cued look notices a smaller movement).
        if seen.slip:
            self._cued_until_s = seen.t_s + cfg.slip_cue_s
        cued = seen.t_s <= self._cued_until_s
        migration_mm = cfg.cued_migration_seen_mm if cued else cfg.migration_seen_mm
        tilt_deg = cfg.cued_tilt_seen_deg if cued else cfg.tilt_seen_deg
        moved = (
            seen.migration_mm - self._seen_migration_mm > migration_mm
            or seen.tilt_deg - self._seen_tilt_deg > tilt_deg
        )
        if moved:
            self._schedule(act_at, 1)
            self._last_monitor_press_s = act_at
            self._seen_migration_mm = seen.migration_mm
            self._seen_tilt_deg = seen.tilt_deg


@dataclass(frozen=True, slots=True)
class OperatorConfig:
    timing: OperatorTiming = field(default_factory=OperatorTiming)
    path: PathVariation = field(default_factory=PathVariation)
    human: HumanModelConfig = field(default_factory=HumanModelConfig)
    leader_closed_pct: float = 8.0
    """Leader gripper squeezed shut (reflex mode: ≤ 20 mm latches the close intent)."""
    gripper_motion_s: float = 0.35
    """How long the hand takes to squeeze or open the leader gripper."""

    def validate(self) -> None:
        self.timing.validate()
        self.path.validate()
        self.human.validate()
        require(0 <= self.leader_closed_pct <= 100, "leader_closed_pct", "must be 0..100")
        require(self.gripper_motion_s > 0, "gripper_motion_s", "must be > 0")


def _grasp_rotation(azimuth: float, pitch: float) -> np.ndarray:
    """Closing axis horizontal and tangential to the base; approach tilted outwards by ``pitch``."""
    y = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
    z = np.array([math.cos(azimuth) * math.sin(pitch), math.sin(azimuth) * math.sin(pitch), -math.cos(pitch)])
    x = np.cross(y, z)
    return np.column_stack([x, y, z])


class ScriptedOperator:
    """Drives the simulated leader (and, in manual mode, the gripper buttons) through one episode."""

    def __init__(
        self,
        scenario: Scenario,
        mode: ControlMode,
        teleop: TeleopConfig,
        limits: JointLimits,
        start_joints_rad: tuple[float, ...],
        rng: np.random.Generator,
        config: OperatorConfig | None = None,
        human_rng: np.random.Generator | None = None,
    ) -> None:
        """``rng`` draws the hand's path and timing (the scene: ``Stream.OPERATOR_PATH``, the same in
        every mode); ``human_rng`` the manual-mode human's noise (``Stream.OPERATOR_NOISE``; default:
        a stream split off ``rng``)."""
        self.config = config or OperatorConfig()
        self.config.validate()
        self.scenario = scenario
        self.mode = mode
        self.teleop = teleop
        self.limits = limits
        self._rng = rng
        cfg, path, timing = self.config, self.config.path, self.config.timing
        self._durations = {
            name: float(rng.uniform(*getattr(timing, name)))
            for name in PHASE_DURATIONS
        }
        self.grasp_height_m = float(rng.uniform(*path.grasp_height_m))
        self._aim_across = float(np.clip(rng.normal(0.0, path.aim_across_sd_m), -0.006, 0.006))
        self._aim_along = float(np.clip(rng.normal(0.0, path.aim_along_sd_m), -0.0018, 0.0018))
        self._lift = float(rng.uniform(*path.lift_m))
        self._arc = float(rng.uniform(*path.arc_m))
        self._place_aim = (
            float(np.clip(rng.normal(0.0, path.place_aim_sd_m), -0.01, 0.01)),
            float(np.clip(rng.normal(0.0, path.place_aim_sd_m), -0.01, 0.01)),
        )
        self._touch_press = float(rng.uniform(*path.touch_press_m))
        self._tremor = [
            (
                float(rng.uniform(1.5, 4.0)),
                float(rng.uniform(0, 2 * math.pi)),
                float(rng.uniform(4.0, 7.0)),
                float(rng.uniform(0, 2 * math.pi)),
            )
            for _ in range(5)
        ]
        if human_rng is None:
            human_rng = np.random.default_rng(int(rng.integers(2**63)))
        self.human = HumanButtonModel(cfg.human, human_rng, opaque_cup=scenario.cup.opacity >= 1.0)
        self.phase = Phase.APPROACH
        self._phase_t0 = 0.0
        self._q = tuple(start_joints_rad)
        self._segment: _Segment | None = None
        self._gripper_pct = 100.0
        self._gripper_from = 100.0
        self._gripper_to = 100.0
        self._gripper_t0 = 0.0
        self._held_since: float | None = None
        self.phase_log: list[tuple[float, Phase]] = []
        self._pitch = 0.0
        self._waypoints = self._plan(start_joints_rad)
        self.place_started = False
        """True from the moment transport towards the place spot begins (Experiment 3 trigger)."""

    # --- planning ----------------------------------------------------------------------------------

    def _solve(self, position: tuple[float, float, float], seed: tuple[float, ...]) -> tuple[float, ...]:
        azimuth = math.atan2(position[1], position[0])
        rotation = _grasp_rotation(azimuth, self._pitch)
        return solve_ik(position, rotation, seed, self.limits.lower_rad, self.limits.upper_rad)

    def _plan(self, start: tuple[float, ...]) -> dict[str, list[tuple[float, ...]]]:
        sc = self.scenario
        az = math.atan2(sc.cup_y_m, sc.cup_x_m)
        # Aim errors in the tool frame: across the pads (x_t, radial) and along the closing axis (y_t).
        ax = self._aim_across * math.cos(az) - self._aim_along * math.sin(az)
        ay = self._aim_across * math.sin(az) + self._aim_along * math.cos(az)
        gx, gy, gz = sc.cup_x_m + ax, sc.cup_y_m + ay, self.grasp_height_m
        px, py = sc.place_x_m + self._place_aim[0], sc.place_y_m + self._place_aim[1]
        top = gz + self._lift
        pitches = [self._rng.uniform(*self.config.path.pitch_deg), *np.linspace(10.0, 25.0, 7)]
        last_error: IKError | None = None
        for pitch_deg in pitches:
            self._pitch = math.radians(float(pitch_deg))
            try:
                pre = self._solve((gx, gy, gz + 0.07), start)
                descend = [self._solve((gx, gy, gz + 0.07 * f), pre) for f in (0.66, 0.33, 0.0)]
                lift = [self._solve((gx, gy, gz + self._lift * f), descend[-1]) for f in (0.5, 1.0)]
                mx, my = 0.5 * (gx + px), 0.5 * (gy + py)
                transport = [
                    self._solve((mx, my, top + self._arc), lift[-1]),
                    self._solve((px, py, top), lift[-1]),
                ]
                return {"pre": [pre], "descend": descend, "lift": lift, "transport": transport}
            except IKError as exc:
                last_error = exc
        raise IKError(f"no reachable grasp path for this scenario: {last_error}")

    # --- helpers -----------------------------------------------------------------------------------

    def _start_segment(self, t: float, points: list[tuple[float, ...]], duration: float) -> None:
        self._segment = _Segment(t, duration, [self._q, *points])

    def _enter(self, phase: Phase, t: float) -> None:
        self.phase = phase
        self._phase_t0 = t
        self.phase_log.append((t, phase))

    def _squeeze_leader(self, t: float, closed: bool) -> None:
        self._gripper_from = self._gripper_pct
        self._gripper_to = self.config.leader_closed_pct if closed else 100.0
        self._gripper_t0 = t

    def _leader_gripper(self, t: float) -> float:
        s = _min_jerk((t - self._gripper_t0) / self.config.gripper_motion_s)
        self._gripper_pct = self._gripper_from + s * (self._gripper_to - self._gripper_from)
        return self._gripper_pct

    def _tremor_offsets(self, t: float) -> tuple[float, ...]:
        amp = self.config.path.tremor_rad
        return tuple(
            amp * (0.7 * math.sin(2 * math.pi * f1 * t + p1) + 0.3 * math.sin(2 * math.pi * f2 * t + p2))
            for f1, p1, f2, p2 in self._tremor
        )

    # --- the episode -----------------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    def update(self, view: OperatorView, buttons: ButtonPanel) -> tuple[tuple[float, ...], float]:
        """Advance the script to ``view.t_s``; returns the leader's arm joints (rad) and gripper (%)."""
        t = view.t_s
        d = self._durations
        manual = self.mode is ControlMode.MANUAL
        phase = self.phase
        if phase is Phase.APPROACH and self._segment is None:
            self._enter(Phase.APPROACH, t)
            self._start_segment(t, self._waypoints["pre"], d["approach_s"])
        elif phase is Phase.APPROACH and self._segment is not None and self._segment.done(t):
            self._enter(Phase.DESCEND, t)
            self._start_segment(t, self._waypoints["descend"], d["descend_s"])
        elif phase is Phase.DESCEND and self._segment is not None and self._segment.done(t):
            self._enter(Phase.SETTLE, t)
        elif phase is Phase.SETTLE and t - self._phase_t0 >= d["settle_s"]:
            self._enter(Phase.GRASP, t)
            if manual:
                self.human.start_grasp(t)
            else:
                self._squeeze_leader(t, closed=True)
        elif phase is Phase.GRASP:
            timed_out = t - self._phase_t0 >= self.config.timing.grasp_timeout_s
            if manual:
                ready = self.human.satisfied
            else:
                holding = view.reflex_state in ("holding", "slip_correction", "relief", "protection")
                if holding and self._held_since is None:
                    self._held_since = t
                elif not holding:
                    self._held_since = None
                ready = self._held_since is not None and t - self._held_since >= d["confirm_hold_s"]
            if ready or timed_out:
                self._enter(Phase.LIFT, t)
                self._start_segment(t, self._waypoints["lift"], d["lift_s"])
                if manual:
                    self.human.start_monitor(view)
        elif phase is Phase.LIFT and self._segment is not None and self._segment.done(t):
            self._enter(Phase.TRANSPORT, t)
            self.place_started = True
            self._start_segment(t, self._waypoints["transport"], d["transport_s"])
        elif phase is Phase.TRANSPORT and self._segment is not None and self._segment.done(t):
            self._enter(Phase.PLACE, t)
            self._start_segment(t, self._place_points(view), d["place_s"])
        elif phase is Phase.PLACE and self._segment is not None and self._segment.done(t):
            self._enter(Phase.SET_DOWN, t)
        elif phase is Phase.SET_DOWN and t - self._phase_t0 >= d["set_down_s"]:
            self._enter(Phase.RELEASE, t)
            if manual:
                self.human.start_release(t)
            else:
                self._squeeze_leader(t, closed=False)
        elif phase is Phase.RELEASE:
            if manual:
                released = self.human.state == "released"
            else:
                released = view.gripper_opening_mm >= view.released_at(self.config.human.release_margin_mm)
            if released or t - self._phase_t0 >= self.config.timing.release_timeout_s:
                self._enter(Phase.RETREAT, t)
                self._start_segment(t, self._retreat_points(), d["retreat_s"])
        elif phase is Phase.RETREAT and self._segment is not None and self._segment.done(t):
            self._enter(Phase.DONE, t)

        if manual:
            self.human.update(view, buttons)
        if self._segment is not None:
            self._q = self._segment.at(t)
        tremor = self._tremor_offsets(t)
        leader = leader_for(self.teleop, self._q)
        leader = tuple(v + e for v, e in zip(leader, tremor, strict=True))
        pct = self._leader_gripper(t) if not manual else 100.0
        return leader, pct

    def _place_points(self, view: OperatorView) -> list[tuple[float, ...]]:
        """Descend so that the cup's bottom meets the table, judged from where it hangs now."""
        sc = self.scenario
        h = view.grasp_height_m if view.grasp_height_m is not None else self.grasp_height_m
        # The cup hangs upright with the pad centre (the TCP) h above its bottom; the hand stops a
        # little below (presses) or above the first table contact.
        z_touch = h - self._touch_press
        px, py = sc.place_x_m + self._place_aim[0], sc.place_y_m + self._place_aim[1]
        above = self._q
        points = []
        for f in (0.5, 1.0):
            z = (1 - f) * float(tcp_pose(above).position_m[2]) + f * z_touch
            points.append(self._solve((px, py, z), points[-1] if points else above))
        return points

    def _retreat_points(self) -> list[tuple[float, ...]]:
        p = tcp_pose(self._q).position_m
        return [self._solve((float(p[0]), float(p[1]), float(p[2]) + 0.06), self._q)]
