"""Data crossing module boundaries: tactile frames and metrics, gripper state and commands, intent.

Units are in the names: ``_mm`` millimetres, ``_nm`` newton-metres (Piper gripper effort), ``_s``
seconds on the injected monotonic clock, ``_px`` pixels of the tactile image. ``fn`` is the paper's
dimensionless normal-contact proxy F_n (see ``controller.tactile.metrics`` for its scale).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np


class Side(StrEnum):
    LEFT = "left"
    RIGHT = "right"


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera image as acquired: ``image`` is HxWx3 uint8 BGR (OpenCV order)."""

    image: np.ndarray
    seq: int
    t_host_s: float


@dataclass(frozen=True, slots=True)
class SideMetrics:
    """Tactile proxies of one sensor for one frame.

    ``fn`` dimensionless normal-contact proxy; ``contact_area`` fraction of the image in contact
    (0..1); ``cop_x``/``cop_y`` centre of pressure in normalized image coordinates (-1..1, +x right,
    +y down, 0 at the image centre; 0 when there is no contact); ``shear_*_px`` mean optical-flow
    displacement of the gel against its calibrated baseline inside the contact region;
    ``shear_change_px`` magnitude of the shear change since the previous frame of this sensor;
    ``slip`` true when that change exceeds the noise-derived slip threshold.
    ``error`` is set (and ``valid`` false) when the sensor failed to give a frame.
    """

    fn: float
    contact_area: float
    cop_x: float
    cop_y: float
    shear_x_px: float
    shear_y_px: float
    shear_change_px: float
    slip: bool
    seq: int
    t_s: float
    error: str | None = None

    @property
    def shear_mag_px(self) -> float:
        return math.hypot(self.shear_x_px, self.shear_y_px)

    @property
    def valid(self) -> bool:
        # Written out rather than all() over a generator: the loop asks twice per tick.
        isfinite = math.isfinite
        return (self.error is None and isfinite(self.fn) and isfinite(self.contact_area)
                and isfinite(self.cop_x) and isfinite(self.cop_y) and isfinite(self.shear_x_px)
                and isfinite(self.shear_y_px) and isfinite(self.shear_change_px) and isfinite(self.t_s))

    @classmethod
    def failed(cls, error: str, seq: int = -1, t_s: float = float("nan")) -> SideMetrics:
        nan = float("nan")
        return cls(nan, nan, nan, nan, nan, nan, nan, False, seq, t_s, error)


@dataclass(frozen=True, slots=True)
class TactileMetrics:
    """Both sensors' metrics as consumed by the reflex at one control step."""

    left: SideMetrics
    right: SideMetrics

    @property
    def fn_min(self) -> float:
        """Weaker-side normal proxy: the bottleneck side governs loss of contact (paper, App. CQ)."""
        return min(self.left.fn, self.right.fn)

    @property
    def fn_max(self) -> float:
        return max(self.left.fn, self.right.fn)

    @property
    def slip(self) -> bool:
        return self.left.slip or self.right.slip

    @property
    def t_s(self) -> float:
        """Timestamp of the older of the two frames (staleness is judged on the worst side)."""
        return min(self.left.t_s, self.right.t_s)

    @property
    def valid(self) -> bool:
        return self.left.valid and self.right.valid

    @property
    def error(self) -> str | None:
        return self.left.error or self.right.error

    def side(self, side: Side) -> SideMetrics:
        return self.left if side is Side.LEFT else self.right


@dataclass(frozen=True, slots=True)
class GripperState:
    """Measured follower gripper: opening between the fingers and the effort it reports."""

    opening_mm: float
    effort_nm: float
    t_s: float


@dataclass(frozen=True, slots=True)
class GripperCommand:
    """Position target for the follower gripper with an effort (torque) limit."""

    position_mm: float
    effort_nm: float


class ControlMode(StrEnum):
    MANUAL = "manual"
    REFLEX = "reflex"


@dataclass(frozen=True, slots=True)
class OperatorIntent:
    """What the operator asks of the gripper at one step.

    In reflex mode only ``leader_gripper_mm`` (the leader's gripper opening) matters: it is reduced
    to a binary close/open intent with hysteresis. In manual mode ``manual_steps`` is the number of
    button presses since the previous step (+ closes, - opens) and the reflex does not act.
    ``rearm`` acknowledges a fault explicitly. ``reflex_request`` is the deployment arbiter's start /
    stop input (paper Algorithm 1): ``"start"`` latches the close intent, ``"stop"`` the open intent,
    on top of the leader's hysteresis (the arbiter passes a NaN leader opening, which keeps the latch).
    """

    mode: ControlMode
    leader_gripper_mm: float
    manual_steps: int = 0
    rearm: bool = False
    reflex_request: str | None = None


@dataclass(frozen=True, slots=True)
class NoiseStats:
    """Non-contact noise of one proxy: mean, standard deviation and 99th percentile."""

    mean: float
    std: float
    p99: float


@dataclass(frozen=True, slots=True)
class SensorNoise:
    """Calibrated noise statistics of every proxy of one sensor (they set detection thresholds)."""

    fn: NoiseStats
    contact_area: NoiseStats
    cop: NoiseStats
    shear_mag_px: NoiseStats
    shear_change_px: NoiseStats
    contact_threshold: float = field(default=0.0)
