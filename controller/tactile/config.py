"""Configuration of tactile calibration and per-frame processing (TOML section ``[tactile]``).

Intensities are 8-bit grey levels of the per-pixel difference image ``|d|`` (see
``controller.tactile.metrics``); areas are fractions of the image; flow quantities are pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum, StrEnum

from controller.config_loader import require


class FlowMethod(StrEnum):
    """Optical flow used for shear.

    ``lk`` (default): sparse pyramidal Lucas-Kanade on a grid of points inside the contact mask, the
    mean of their displacements; ``dis``: dense DIS flow, mean inside the mask (the pre-#19 default);
    ``farneback``: dense Farneback flow, mean inside the mask (benchmark reference).
    """

    LK = "lk"
    DIS = "dis"
    FARNEBACK = "farneback"


class DisPreset(StrEnum):
    """OpenCV DIS presets (``cv2.DISOPTICAL_FLOW_PRESET_*``)."""

    ULTRAFAST = "ultrafast"
    FAST = "fast"
    MEDIUM = "medium"


@dataclass(frozen=True, slots=True)
class FarnebackParams:
    """``cv2.calcOpticalFlowFarneback`` parameters (gelslim_shear's recommended set by default)."""

    pyr_scale: float = 0.5
    levels: int = 3
    winsize: int = 15
    iterations: int = 3
    poly_n: int = 5
    poly_sigma: float = 1.2

    def validate(self) -> None:
        require(0.0 < self.pyr_scale < 1.0, "pyr_scale", "must be in (0, 1)")
        require(1 <= self.levels <= 8, "levels", "must be 1..8")
        require(3 <= self.winsize <= 101, "winsize", "must be 3..101 pixels")
        require(1 <= self.iterations <= 50, "iterations", "must be 1..50")
        require(self.poly_n in (5, 7), "poly_n", "must be 5 or 7")
        require(0.5 <= self.poly_sigma <= 3.0, "poly_sigma", "must be in [0.5, 3]")


@dataclass(frozen=True, slots=True)
class LucasKanadeParams:
    """``cv2.calcOpticalFlowPyrLK`` on a grid of points inside the contact mask.

    ``grid_px``: spacing of the points (the grid is coarsened so at most ``max_points`` points are
    tracked, which bounds the cost at any resolution and contact size); ``window_px``: LK window side;
    ``levels``: pyramid levels above the full image (``maxLevel``); ``iterations`` and ``epsilon_px``:
    the per-level stopping criteria; points whose displacement is more than ``outlier_px`` from the
    points' median displacement (in x or y) are left out of the mean (mistracked texture).
    Defaults measured on the synthetic renderer's moving-contact sequence (bench_tactile.py): a 9 px
    window at full resolution tracks the fine gel texture (at half resolution, what DIS at finest
    scale 1 sees, it is too fine for LK); 32 points read the shear as well as 64; without the outlier
    rule 2-3 mistracked points per 100 frames raised false slip events. LK starts each frame from the
    previous frame's shear, so it only has to find the change since then: one pyramid level (the
    default since #19, was 2) then tracks a total shear of 10 px at 320x240 that two levels from zero
    lost beyond ~7.5 px, and a stick-slip jump of 3.6 px (bench_tactile.py --shear-scale 3 and 4).
    """

    grid_px: int = 8
    max_points: int = 32
    window_px: int = 9
    levels: int = 1
    iterations: int = 10
    epsilon_px: float = 0.01
    outlier_px: float = 1.0

    def validate(self) -> None:
        require(2 <= self.grid_px <= 64, "grid_px", "must be 2..64 pixels")
        require(4 <= self.max_points <= 4096, "max_points", "must be 4..4096")
        require(5 <= self.window_px <= 51 and self.window_px % 2 == 1, "window_px",
                "must be an odd number of pixels in 5..51")
        require(0 <= self.levels <= 5, "levels", "must be 0..5")
        require(1 <= self.iterations <= 100, "iterations", "must be 1..100")
        require(0.0 < self.epsilon_px <= 1.0, "epsilon_px", "must be in (0, 1] px")
        require(0.0 < self.outlier_px <= 20.0, "outlier_px", "must be in (0, 20] px")


@dataclass(frozen=True, slots=True)
class TactileConfig:
    """Calibration and processing parameters shared by both sensors.

    Calibration: ``calibration_frames`` non-contact frames build the baseline; the contact threshold is
    ``max(threshold_floor, threshold_margin * P)`` with ``P`` the ``contact_percentile`` of ``|d|`` over
    all calibration pixels. Calibration is refused when a frame shows a touch (more than
    ``touch_max_area`` of the image above ``max(touch_min_level, touch_noise_factor * median |d|)``),
    when the camera looks frozen (mean ``|d|`` below ``min_noise_level``) or dead (baseline spatial
    std below ``min_image_contrast``), or when the noise is too large to be useful (threshold above
    ``max_contact_threshold`` or shear noise p99 above ``max_shear_noise_px``).
    Shear noise is measured over a central probe ellipse of ``noise_probe_area`` (a typical contact
    patch) because a non-contact frame has no contact region to measure shear in.

    Processing: pixels above the threshold, opened with a ``morph_kernel_px`` square, form the contact
    mask; below ``min_contact_area`` there is no contact. Shear flow (``flow``: Lucas-Kanade points with
    ``lucas_kanade``, DIS with ``dis_preset`` and ``dis_finest_scale`` (-1 keeps the preset's), or
    Farneback with ``farneback``)
    runs on high-passed grey images (``flow_highpass_sigma_px``, 0 disables) over the mask's bounding
    box grown by ``flow_margin_px`` (the dense methods; LK's window needs only its own reach,
    ``(window_px // 2 + 1) * 2**levels``) when ``flow_roi`` (full frame otherwise). Slip is flagged when
    the shear change between consecutive contact frames exceeds
    ``max(slip_min_change_px, slip_noise_factor * noise.shear_change_px.p99)``.
    """

    calibration_frames: int = 30
    contact_percentile: float = 99.5
    threshold_margin: float = 1.5
    threshold_floor: float = 3.0
    max_contact_threshold: float = 45.0
    touch_min_level: float = 12.0
    touch_noise_factor: float = 8.0
    touch_max_area: float = 0.003
    min_noise_level: float = 0.05
    min_image_contrast: float = 1.0
    max_shear_noise_px: float = 0.5
    noise_probe_area: float = 0.14
    morph_kernel_px: int = 3
    min_contact_area: float = 0.001
    flow: FlowMethod = FlowMethod.LK
    dis_preset: DisPreset = DisPreset.ULTRAFAST
    dis_finest_scale: int = 1
    flow_highpass_sigma_px: float = 3.0
    farneback: FarnebackParams = field(default_factory=FarnebackParams)
    lucas_kanade: LucasKanadeParams = field(default_factory=LucasKanadeParams)
    flow_roi: bool = True
    flow_margin_px: int = 16
    slip_min_change_px: float = 0.3
    slip_noise_factor: float = 3.0

    def validate(self) -> None:
        require(5 <= self.calibration_frames <= 1000, "calibration_frames", "must be 5..1000 frames")
        require(50.0 <= self.contact_percentile < 100.0, "contact_percentile", "must be in [50, 100)")
        require(1.0 <= self.threshold_margin <= 10.0, "threshold_margin", "must be in [1, 10]")
        require(0.0 < self.threshold_floor <= 100.0, "threshold_floor", "must be in (0, 100] levels")
        require(self.threshold_floor < self.max_contact_threshold <= 200.0, "max_contact_threshold",
                "must exceed threshold_floor and be at most 200 levels")
        require(0.0 < self.touch_min_level <= 255.0, "touch_min_level", "must be in (0, 255] levels")
        require(1.0 <= self.touch_noise_factor <= 100.0, "touch_noise_factor", "must be in [1, 100]")
        require(0.0 < self.touch_max_area < 0.5, "touch_max_area", "must be in (0, 0.5)")
        require(0.0 < self.min_noise_level < 5.0, "min_noise_level", "must be in (0, 5) levels")
        require(0.0 <= self.min_image_contrast < 50.0, "min_image_contrast", "must be in [0, 50) levels")
        require(0.0 < self.max_shear_noise_px <= 10.0, "max_shear_noise_px", "must be in (0, 10] px")
        require(0.001 <= self.noise_probe_area <= 0.7, "noise_probe_area", "must be in [0.001, 0.7]")
        require(self.morph_kernel_px in (1, 3, 5, 7), "morph_kernel_px", "must be 1, 3, 5 or 7 pixels")
        require(0.0 <= self.min_contact_area < 0.5, "min_contact_area", "must be in [0, 0.5)")
        require(_is_member(FlowMethod, self.flow), "flow", "must be 'lk', 'dis' or 'farneback'")
        require(_is_member(DisPreset, self.dis_preset), "dis_preset",
                "must be 'ultrafast', 'fast' or 'medium'")
        require(-1 <= self.dis_finest_scale <= 4, "dis_finest_scale", "must be -1 (preset's) or 0..4")
        require(0.0 <= self.flow_highpass_sigma_px <= 20.0, "flow_highpass_sigma_px",
                "must be in [0, 20] pixels (0 disables)")
        require(0 <= self.flow_margin_px <= 256, "flow_margin_px", "must be 0..256 pixels")
        require(0.0 < self.slip_min_change_px <= 20.0, "slip_min_change_px", "must be in (0, 20] px")
        require(1.0 <= self.slip_noise_factor <= 50.0, "slip_noise_factor", "must be in [1, 50]")


def _is_member(enum: type[Enum], value: object) -> bool:
    try:
        enum(value)
    except ValueError:
        return False
    return True
