"""Ground-truth episode outcome (a suggested label) and the paper's tactile-regime summaries.

Labels follow the paper's definitions (App. "Metric Roles and Failure Taxonomy"):

* ``stable`` — completed placement followed by secure retention, without visible migration or
  irreversible deformation;
* ``loose`` — the object remains retained but shows visible loosening, migration, deformation or
  unstable placement;
* ``drop`` — object loss.

The paper's labels come from five people watching the wrist and front videos; here the simulator
knows the truth and turns "visible" into thresholds a video viewer would notice: the cup sliding
``migration_slide_m`` (3 mm) or tilting ``migration_tilt_rad`` (5°) in the grasp while carried, a dent
that lasts ``visible_min_duration_s`` above the cup's visible-deformation load, a release from more
than ``unstable_release_height_m`` above the table, or a set-down off the place target. The label is
only a suggestion — humans still label.

Tactile regime (App. "Contact-Qualified Threshold"): a frame is contact-qualified (CQ) when
F_n,min > 1.5 and teacher-near when, in addition, F_n,min lies in the stable-hold band 2.41 ± 0.7.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from controller.config_loader import require
from controller.sim.world import CupMode, SimWorld


class Outcome(StrEnum):
    STABLE = "stable"
    LOOSE = "loose"
    DROP = "drop"


@dataclass(frozen=True, slots=True)
class OutcomeThresholds:
    migration_slide_m: float = 0.003
    migration_tilt_rad: float = math.radians(5.0)
    unstable_release_height_m: float = 0.005
    place_tolerance_m: float = 0.03

    def validate(self) -> None:
        require(self.migration_slide_m > 0, "migration_slide_m", "must be > 0")
        require(self.migration_tilt_rad > 0, "migration_tilt_rad", "must be > 0")
        require(self.unstable_release_height_m >= 0, "unstable_release_height_m", "must be >= 0")
        require(self.place_tolerance_m > 0, "place_tolerance_m", "must be > 0")


@dataclass(frozen=True, slots=True)
class EpisodeOutcome:
    """Suggested label plus the evidence behind it."""

    label: Outcome
    reasons: tuple[str, ...]
    deformed: bool
    """Irreversible deformation (the cup would need manual reshaping)."""
    dent_visible: bool
    max_force_n: float
    damage: float
    lifted: bool
    max_slide_mm: float
    max_tilt_deg: float
    release_height_mm: float | None
    place_error_mm: float | None
    final_mode: str

    def as_dict(self) -> dict[str, object]:
        return {
            "label": self.label.value,
            "reasons": list(self.reasons),
            "deformed": self.deformed,
            "dent_visible": self.dent_visible,
            "max_force_n": round(self.max_force_n, 4),
            "damage": round(self.damage, 4),
            "lifted": self.lifted,
            "max_slide_mm": round(self.max_slide_mm, 3),
            "max_tilt_deg": round(self.max_tilt_deg, 3),
            "release_height_mm": None if self.release_height_mm is None else round(self.release_height_mm, 2),
            "place_error_mm": None if self.place_error_mm is None else round(self.place_error_mm, 1),
            "final_mode": self.final_mode,
        }


def judge_outcome(world: SimWorld, thresholds: OutcomeThresholds | None = None) -> EpisodeOutcome:
    """Label the episode from the world's final state and its per-episode track."""
    th = thresholds or OutcomeThresholds()
    th.validate()
    track, damage = world.track, world.damage
    place_error = None
    if world.mode in (CupMode.ON_TABLE, CupMode.TIPPED):
        place_error = math.hypot(
            world.cup_bottom[0] - world.scenario.place_x_m, world.cup_bottom[1] - world.scenario.place_y_m
        )
    drop: list[str] = []
    loose: list[str] = []
    if not track.lifted:
        drop.append("not_lifted")
    if track.lost_in_air:
        drop.append("lost_in_air")
    if world.mode is CupMode.TIPPED:
        drop.append("tipped_over")
    if world.mode is CupMode.FALLING:
        drop.append("falling")
    if damage.irreversible:
        loose.append("irreversible_deformation")
    elif damage.visible:
        loose.append("visible_deformation")
    if track.max_slide_m > th.migration_slide_m:
        loose.append("slid_in_grasp")
    if track.max_tilt_rad > th.migration_tilt_rad:
        loose.append("tilted_in_grasp")
    if world.mode is CupMode.GRASPED:
        loose.append("not_released")
    if track.release_height_m is not None and track.release_height_m > th.unstable_release_height_m:
        loose.append("unstable_placement")
    if (
        place_error is not None
        and place_error > th.place_tolerance_m
        and world.mode is CupMode.ON_TABLE
        and track.lifted
    ):
        loose.append("off_target")
    if drop:
        label, reasons = Outcome.DROP, drop + loose
    elif loose:
        label, reasons = Outcome.LOOSE, loose
    else:
        label, reasons = Outcome.STABLE, []
    return EpisodeOutcome(
        label=label,
        reasons=tuple(reasons),
        deformed=damage.irreversible,
        dent_visible=damage.visible,
        max_force_n=damage.max_force_n,
        damage=damage.damage,
        lifted=track.lifted,
        max_slide_mm=1e3 * track.max_slide_m,
        max_tilt_deg=math.degrees(track.max_tilt_rad),
        release_height_mm=None if track.release_height_m is None else 1e3 * track.release_height_m,
        place_error_mm=None if place_error is None else 1e3 * place_error,
        final_mode=world.mode.value,
    )


@dataclass(frozen=True, slots=True)
class RegimeConfig:
    cq_fn: float = 1.5
    teacher_fn: float = 2.41
    teacher_halfwidth: float = 0.7
    run_frames: int = 10

    def near(self, fn_min: float) -> bool:
        return fn_min > self.cq_fn and abs(fn_min - self.teacher_fn) <= self.teacher_halfwidth


@dataclass(frozen=True, slots=True)
class RegimeStats:
    """Teacher-referenced tactile summaries of one episode (frames at the recording rate)."""

    frames: int
    cq_frames: int
    near_frames: int
    longest_near_run: int
    frame_period_s: float

    @property
    def cq_episode(self) -> bool:
        return self.cq_frames > 0

    @property
    def near_fraction_of_cq(self) -> float:
        """The paper's "CQ frames near teacher" occupancy (0 when never CQ)."""
        return self.near_frames / self.cq_frames if self.cq_frames else 0.0

    @property
    def near_time_s(self) -> float:
        return self.near_frames * self.frame_period_s

    def has_run(self, frames: int = 10) -> bool:
        return self.longest_near_run >= frames

    def as_dict(self) -> dict[str, object]:
        return {
            "cq_frames": self.cq_frames,
            "near_frames": self.near_frames,
            "longest_near_run": self.longest_near_run,
            "near_fraction_of_cq": round(self.near_fraction_of_cq, 4),
            "near_time_s": round(self.near_time_s, 3),
        }


def tactile_regime(
    fn_min: Sequence[float], frame_period_s: float, config: RegimeConfig | None = None
) -> RegimeStats:
    """CQ / teacher-near counts and the longest teacher-near run over an F_n,min series."""
    cfg = config or RegimeConfig()
    cq = near = run = longest = 0
    for value in fn_min:
        if not math.isfinite(value):
            run = 0
            continue
        if value > cfg.cq_fn:
            cq += 1
        if cfg.near(value):
            near += 1
            run += 1
            longest = max(longest, run)
        else:
            run = 0
    return RegimeStats(len(fn_min), cq, near, longest, frame_period_s)
