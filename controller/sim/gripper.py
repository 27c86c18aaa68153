"""Piper parallel gripper: position servo with first-order lag, speed limit and an effort limit.

The opening follows the commanded target through a first-order lag (``time_constant_s``) capped at
``max_speed_mm_s``. The effort limit caps the finger force at ``effort_nm / effort_lever_m``: when the
object pushes back harder than that, the fingers stop where they are, so the measured opening
saturates at the object's wall. With the thin plastic cup this only matters for very small efforts:
at the reflex's 1 N·m the limit is 20 N, far above the cup's sub-newton range, and the position servo
squeezes the compliant wall to whatever the command asks for — which is exactly why the gripper
needs a tactile reflex and not an effort setting.

Effort feedback is the motor's: contact force × lever plus a drive-friction term while moving and
seeded noise. At 0.25 N of grip it reads ~0.01 N·m, below its noise — the Piper's effort channel
cannot see a fragile grasp (documented in docs/simulation.md).

Drive imperfections (``docs/simulation.md``, "Gripper"): the servo ignores a position error inside
its ``deadband_mm``; the fingers sit within ``backlash_mm`` of the drive (a wall pushing back takes
the play up on the opening side); the zero of this gripper is off by ``zero_error_mm`` (drawn once
per episode: the zero is re-found at every enable). The encoder reads the *drive*, so the reported
opening differs from the true finger opening by the zero error and the play.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.config_loader import require


@dataclass(frozen=True, slots=True)
class GripperConfig:
    stroke_mm: float = 70.0
    time_constant_s: float = 0.05
    max_speed_mm_s: float = 120.0
    effort_lever_m: float = 0.05
    """Finger force per unit motor effort: 2 N·m ↔ 40 N clamping force."""
    drive_friction_nm: float = 0.04
    """Effort the drive reports while moving (gearbox and rail friction)."""
    effort_noise_nm: float = 0.01
    position_noise_mm: float = 0.02
    deadband_mm: float = 0.02
    """Position error the servo leaves uncorrected (a few encoder counts of the drive)."""
    backlash_mm: float = 0.1
    """Play between the drive and the fingers, on the opening."""
    zero_error_mm: float = 0.1
    """± uniform error of the opening's zero, drawn per episode."""

    @classmethod
    def ideal(cls) -> GripperConfig:
        """No deadband, play or zero error (for mechanism tests)."""
        return cls(deadband_mm=0.0, backlash_mm=0.0, zero_error_mm=0.0)

    def validate(self) -> None:
        require(self.stroke_mm > 0, "stroke_mm", "must be > 0")
        require(self.time_constant_s > 0, "time_constant_s", "must be > 0")
        require(self.max_speed_mm_s > 0, "max_speed_mm_s", "must be > 0")
        require(self.effort_lever_m > 0, "effort_lever_m", "must be > 0")
        require(self.drive_friction_nm >= 0, "drive_friction_nm", "must be >= 0")
        require(self.effort_noise_nm >= 0, "effort_noise_nm", "must be >= 0")
        require(self.position_noise_mm >= 0, "position_noise_mm", "must be >= 0")
        require(0 <= self.deadband_mm <= 1.0, "deadband_mm", "must be in [0, 1] mm")
        require(0 <= self.backlash_mm <= 2.0, "backlash_mm", "must be in [0, 2] mm")
        require(0 <= self.zero_error_mm <= 2.0, "zero_error_mm", "must be in [0, 2] mm")


class GripperSim:
    """Opening of the two fingers (symmetric about the TCP) behind a drive with play.

    ``drive_mm`` is where the servo's drive stands (what the encoder reports); ``opening_mm`` the true
    distance between the fingers, which the cup feels.
    """

    def __init__(
        self, config: GripperConfig, rng: np.random.Generator, initial_mm: float | None = None
    ) -> None:
        config.validate()
        self.config = config
        self._rng = rng
        self.zero_offset_mm = (
            float(rng.uniform(-config.zero_error_mm, config.zero_error_mm)) if config.zero_error_mm else 0.0
        )
        start = config.stroke_mm if initial_mm is None else initial_mm
        self.drive_mm = start
        self.opening_mm = self._clamp(start + self.zero_offset_mm + 0.5 * config.backlash_mm)
        self.velocity_mm_s = 0.0
        self.target_mm = self.drive_mm
        self.effort_limit_nm = 1.0
        self.enabled = True
        self.blocked = False
        """The effort limit stopped the fingers on the last step."""

    def _clamp(self, opening_mm: float) -> float:
        return min(max(opening_mm, 0.0), self.config.stroke_mm)

    def command(self, target_mm: float, effort_nm: float) -> None:
        self.target_mm = min(max(target_mm, 0.0), self.config.stroke_mm)
        self.effort_limit_nm = max(0.0, effort_nm)

    def hold_here(self) -> None:
        """Make the current drive position the target (enable, e-stop)."""
        self.target_mm = self.drive_mm

    @property
    def force_limit_n(self) -> float:
        return self.effort_limit_nm / self.config.effort_lever_m

    def _fingers_for(self, drive_mm: float, loaded: bool) -> float:
        """Finger opening for a drive position: dragged along at the ends of the play; a wall that
        pushes back holds the fingers at the opening end of it."""
        cfg = self.config
        centre = drive_mm + self.zero_offset_mm
        half = 0.5 * cfg.backlash_mm
        if loaded:
            return self._clamp(centre + half)
        return self._clamp(min(max(self.opening_mm, centre - half), centre + half))

    def step(self, dt_s: float, resisting_force_at, touches_at=None) -> None:
        """Advance by ``dt_s``. ``resisting_force_at(opening_mm)`` is the object's push-back at a
        candidate finger opening (0 without contact); ``touches_at(opening_mm)``, when given, whether
        that push-back is > 0 — all a step needs unless the fingers close (then the force is compared
        with the effort limit), and much cheaper than the force (a Newton solve of the series
        contact, at 500 Hz)."""
        cfg = self.config
        previous = self.opening_mm
        if not self.enabled:
            self.velocity_mm_s = 0.0
            return
        error = self.target_mm - self.drive_mm
        if abs(error) <= cfg.deadband_mm:
            error = 0.0
        desired = error / cfg.time_constant_s
        # The clamps below are min/max written out (same results, NaN and ±0 included: max(a, b)
        # is a unless b > a); this runs at 500 Hz.
        vmax = cfg.max_speed_mm_s
        v = desired if desired < vmax else vmax
        v = v if v > -vmax else -vmax
        stroke = cfg.stroke_mm
        drive = self.drive_mm + v * dt_s
        drive = -stroke if -stroke > drive else drive
        drive = 2.0 * stroke if 2.0 * stroke < drive else drive
        self.blocked = False
        # One evaluation of the wall: at the opening end of the play (where a wall that reaches the
        # fingers holds them). ``_fingers_for``, inlined.
        centre = drive + self.zero_offset_mm
        half = 0.5 * cfg.backlash_mm
        high = centre + half
        at_open_end = 0.0 if high < 0.0 else high
        at_open_end = stroke if stroke < at_open_end else at_open_end
        if v >= 0.0 and touches_at is not None:
            force = 0.0  # not compared with the limit when the fingers do not close
            loaded = touches_at(at_open_end)
        else:
            force = resisting_force_at(at_open_end)
            loaded = force > 0.0
        if loaded:
            fingers = at_open_end
        else:
            low = centre - half
            fingers = self.opening_mm
            fingers = low if low > fingers else fingers
            fingers = high if high < fingers else fingers
            fingers = 0.0 if fingers < 0.0 else fingers
            fingers = stroke if stroke < fingers else fingers
        if v < 0.0 and force > self.force_limit_n:
            drive, fingers = self.drive_mm, self.opening_mm  # the motor cannot push harder: it stalls
            self.blocked = True
        self.drive_mm = drive
        self.opening_mm = fingers
        self.velocity_mm_s = (self.opening_mm - previous) / dt_s

    def measured_opening_mm(self) -> float:
        noise = self._rng.normal(0.0, self.config.position_noise_mm) if self.config.position_noise_mm else 0.0
        return min(max(self.drive_mm + noise, 0.0), self.config.stroke_mm)

    def measured_effort_nm(self, contact_force_n: float) -> float:
        cfg = self.config
        moving = abs(self.velocity_mm_s) > 0.5
        friction = cfg.drive_friction_nm if moving else 0.0
        noise = self._rng.normal(0.0, cfg.effort_noise_nm) if cfg.effort_noise_nm else 0.0
        return max(0.0, contact_force_n * cfg.effort_lever_m + friction + noise)
