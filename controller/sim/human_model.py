"""``HumanButtonModel``: the simulated human pressing the manual-mode gripper buttons.

The delayed human loop the paper identifies as the collection bottleneck: it perceives the GUI's F_n
and the camera with a perception–reaction delay, decides after a decision time, presses coarse
fixed-step buttons, and overshoots because presses keep coming while its perception lags. Its
parameters (``HumanModelConfig``) are textbook human-performance numbers, not fitted to any outcome
table; docs/simulation.md gives the sources of each. ``OperatorView`` is what any simulated operator
sees each tick. Split out of ``controller.sim.operators``, which re-exports these names.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from controller.config_loader import require
from controller.teleop import ButtonPanel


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
