"""Simulated operators: a scripted leader-arm pick-and-place and a human manual-mode button model.

``ScriptedOperator`` moves the SO101 leader through approach → descend → grasp → lift → transport →
place → release → retreat. Waypoints are solved with the Piper IK, mapped back through the teleop
mapping to leader joints and joined by minimum-jerk segments; timing, aim and heights vary with the
seed, and a small physiological tremor rides on the hand. The grasp and release phases depend on the
mode:

* reflex mode — the operator closes the leader gripper (the binary intent) and lifts once the GUI
  shows the reflex holding for a moment; at the place pose they open it again;
* manual mode — the gripper buttons own the gripper: ``HumanButtonModel``
  (``controller.sim.human_model``, re-exported here) presses them.

``HumanButtonModel`` is the delayed human loop the paper identifies as the collection bottleneck: it
perceives the GUI's F_n and the camera with a perception–reaction delay, decides after a decision
time, presses coarse fixed-step buttons, and overshoots because presses keep coming while its
perception lags. Its parameters (``HumanModelConfig``) are textbook human-performance numbers, not
fitted to any outcome table; docs/simulation.md gives the sources of each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from controller.config_loader import require
from controller.hardware.interfaces import JointLimits
from controller.sim.human_model import HumanButtonModel, HumanModelConfig, OperatorView
from controller.sim.kinematics import IKError, solve_ik, tcp_pose
from controller.sim.scenario import Scenario
from controller.teleop import ButtonPanel, TeleopConfig, leader_for
from controller.types import ControlMode

__all__ = [
    "CARRY_PHASES",
    "PHASE_DURATIONS",
    "HumanButtonModel",
    "HumanModelConfig",
    "OperatorConfig",
    "OperatorTiming",
    "OperatorView",
    "PathVariation",
    "Phase",
    "ScriptedOperator",
]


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
