"""Per-frame tactile proxies on rendered gel frames: F_n scale, CoP, shear, slip, failures."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterator

import numpy as np
import pytest

from controller.sim.tactile_render import ContactState, GelRenderer, RendererConfig
from controller.tactile import (
    FlowMethod,
    SensorCalibration,
    TactileConfig,
    TactileProcessor,
    calibrate,
)
from controller.types import Frame, NoiseStats, SensorNoise, SideMetrics

CONFIG = TactileConfig()


class Sensor:
    """A rendered sensor: frames with increasing seq and a 25 Hz timestamp."""

    def __init__(self, seed: int = 11, renderer_config: RendererConfig | None = None) -> None:
        self.renderer = GelRenderer(renderer_config, seed=seed)
        self.seq = 0

    def frame(self, state: ContactState) -> Frame:
        self.seq += 1
        return Frame(self.renderer.render(state), self.seq, self.seq * 0.04)

    def calibration_frames(self, count: int = CONFIG.calibration_frames) -> list[Frame]:
        return [self.frame(ContactState.no_contact()) for _ in range(count)]


@pytest.fixture(scope="module")
def sensor_and_calibration() -> tuple[Sensor, SensorCalibration]:
    sensor = Sensor()
    return sensor, calibrate(sensor.calibration_frames(), CONFIG, "left")


@pytest.fixture
def sensor(sensor_and_calibration: tuple[Sensor, SensorCalibration]) -> Sensor:
    return sensor_and_calibration[0]


@pytest.fixture
def calibration(sensor_and_calibration: tuple[Sensor, SensorCalibration]) -> SensorCalibration:
    return sensor_and_calibration[1]


@pytest.fixture
def processor(calibration: SensorCalibration) -> Iterator[TactileProcessor]:
    yield TactileProcessor(calibration, CONFIG)


def _angle_error_deg(x: float, y: float, ref_x: float, ref_y: float) -> float:
    error = math.degrees(math.atan2(y, x) - math.atan2(ref_y, ref_x))
    return abs((error + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("force_n", [0.05, 0.1, 0.15, 0.2, 0.3, 0.45, 0.6])
def test_fn_is_about_ten_times_the_normal_force(sensor: Sensor, processor: TactileProcessor,
                                                force_n: float) -> None:
    metrics = processor.process(sensor.frame(ContactState(normal_force_n=force_n)))
    assert metrics.valid
    assert 7.5 * force_n <= metrics.fn <= 12.5 * force_n


def test_reflex_thresholds_map_to_the_intended_forces(sensor: Sensor, processor: TactileProcessor) -> None:
    fn = {f: processor.process(sensor.frame(ContactState(normal_force_n=f))).fn
          for f in (0.1, 0.17, 0.2, 0.31, 0.45, 0.5)}
    assert fn[0.1] < 1.5 < fn[0.2]  # onset ~0.15 N
    assert fn[0.17] == pytest.approx(2.41 - 0.7, rel=0.25)  # teacher band, lower edge
    assert fn[0.31] == pytest.approx(2.41 + 0.7, rel=0.25)  # teacher band, upper edge
    assert fn[0.45] == pytest.approx(4.5, rel=0.25)  # protection
    assert fn[0.5] > fn[0.45]  # still rising at the cup's visible-deformation load


def test_fn_is_monotone_in_force(sensor: Sensor, processor: TactileProcessor) -> None:
    forces = [0.05 * k for k in range(1, 21)]  # 0.05 .. 1.0 N
    fns = [processor.process(sensor.frame(ContactState(normal_force_n=f))).fn for f in forces]
    assert all(b > a for a, b in itertools.pairwise(fns)), fns


def test_no_contact_gives_zero_proxies_and_no_slip(sensor: Sensor, processor: TactileProcessor) -> None:
    for _ in range(20):
        metrics = processor.process(sensor.frame(ContactState.no_contact()))
        assert metrics.valid
        assert metrics.fn == 0.0
        assert metrics.contact_area == 0.0
        assert (metrics.cop_x, metrics.cop_y) == (0.0, 0.0)
        assert not metrics.slip


def test_metrics_carry_the_frame_seq_and_time(sensor: Sensor, processor: TactileProcessor) -> None:
    frame = sensor.frame(ContactState(normal_force_n=0.2))
    metrics = processor.process(frame)
    assert (metrics.seq, metrics.t_s) == (frame.seq, frame.t_host_s)


def test_contact_area_matches_the_patch(sensor: Sensor, processor: TactileProcessor) -> None:
    state = ContactState(normal_force_n=0.3, rx=0.3, ry=0.4)
    metrics = processor.process(sensor.frame(state))
    assert metrics.contact_area == pytest.approx(math.pi * 0.3 * 0.4 / 4.0, rel=0.2)


@pytest.mark.parametrize(("cx", "cy"), [(0.5, 0.0), (-0.5, 0.0), (0.0, 0.45), (0.4, -0.4), (-0.3, 0.5)])
def test_centre_of_pressure_follows_the_patch_centre(sensor: Sensor, processor: TactileProcessor,
                                                     cx: float, cy: float) -> None:
    metrics = processor.process(sensor.frame(ContactState(normal_force_n=0.3, cx=cx, cy=cy, rx=0.2,
                                                          ry=0.25)))
    assert metrics.cop_x == pytest.approx(cx, abs=0.08)
    assert metrics.cop_y == pytest.approx(cy, abs=0.08)
    if cx:
        assert math.copysign(1.0, metrics.cop_x) == math.copysign(1.0, cx)


@pytest.mark.parametrize(("sx", "sy"), [(2.0, -1.0), (-1.5, 0.5), (0.0, 3.0), (1.0, 1.0)])
def test_shear_direction_and_size_are_recovered(sensor: Sensor, processor: TactileProcessor,
                                                sx: float, sy: float) -> None:
    metrics = processor.process(sensor.frame(ContactState(normal_force_n=0.3, shear_x_px=sx, shear_y_px=sy)))
    assert _angle_error_deg(metrics.shear_x_px, metrics.shear_y_px, sx, sy) < 10.0
    assert metrics.shear_mag_px == pytest.approx(math.hypot(sx, sy), rel=0.3)


def test_pressing_without_shear_reads_almost_no_shear(sensor: Sensor, processor: TactileProcessor) -> None:
    for force in (0.1, 0.3, 0.6):
        metrics = processor.process(sensor.frame(ContactState(normal_force_n=force)))
        assert metrics.shear_mag_px < 0.2


def test_slip_on_a_sudden_shear_change_not_on_a_steady_shear(sensor: Sensor,
                                                             processor: TactileProcessor) -> None:
    steady = ContactState(normal_force_n=0.3, shear_x_px=1.0, shear_y_px=-0.5)
    onset = processor.process(sensor.frame(steady))
    assert onset.shear_change_px == 0.0  # first contact frame: nothing to compare with
    for _ in range(10):
        metrics = processor.process(sensor.frame(steady))
        assert not metrics.slip
        assert metrics.shear_change_px < processor.slip_threshold_px
    jumped = processor.process(sensor.frame(dataclasses.replace(steady, shear_x_px=3.0, shear_y_px=-1.5)))
    assert jumped.slip
    assert jumped.shear_change_px == pytest.approx(math.hypot(2.0, 1.0), rel=0.35)
    after = processor.process(sensor.frame(dataclasses.replace(steady, shear_x_px=3.0, shear_y_px=-1.5)))
    assert not after.slip


def test_slowly_growing_shear_is_not_slip(sensor: Sensor, processor: TactileProcessor) -> None:
    for k in range(12):  # 0.1 px per frame (2.5 px/s at 25 Hz): a load building up, not a slip
        metrics = processor.process(sensor.frame(ContactState(normal_force_n=0.3, shear_x_px=0.1 * k)))
        assert not metrics.slip


def test_slip_threshold_comes_from_the_calibrated_noise(calibration: SensorCalibration) -> None:
    assert TactileProcessor(calibration, CONFIG).slip_threshold_px == pytest.approx(
        max(CONFIG.slip_min_change_px, CONFIG.slip_noise_factor * calibration.noise.shear_change_px.p99))
    noisy = dataclasses.replace(calibration.noise, shear_change_px=NoiseStats(0.1, 0.05, 0.25))
    noisy_calibration = dataclasses.replace(calibration, noise=noisy)
    assert TactileProcessor(noisy_calibration, CONFIG).slip_threshold_px == pytest.approx(
        CONFIG.slip_noise_factor * 0.25)
    quiet = dataclasses.replace(calibration.noise, shear_change_px=NoiseStats(0.0, 0.0, 0.01))
    assert TactileProcessor(dataclasses.replace(calibration, noise=quiet), CONFIG).slip_threshold_px == \
        CONFIG.slip_min_change_px


@pytest.mark.parametrize(("frame", "reason"), [
    (None, "no frame"),
    (Frame(np.zeros((240, 320, 3), dtype=np.uint16), 5, 1.0), "dtype"),
    (Frame(np.zeros((120, 160, 3), dtype=np.uint8), 5, 1.0), "shape"),
    (Frame(np.zeros((240, 320), dtype=np.uint8), 5, 1.0), "shape"),
])
def test_bad_frames_give_failed_metrics(processor: TactileProcessor, frame: Frame | None,
                                        reason: str) -> None:
    metrics = processor.process(frame)
    assert isinstance(metrics, SideMetrics)
    assert not metrics.valid
    assert reason in (metrics.error or "")
    assert "left" in (metrics.error or "")
    if frame is not None:
        assert metrics.seq == frame.seq


def test_a_non_contiguous_frame_view_is_processed(sensor: Sensor, processor: TactileProcessor) -> None:
    frame = sensor.frame(ContactState(normal_force_n=0.3, cx=0.5, rx=0.2, ry=0.25))
    wide = np.zeros((240, 640, 3), dtype=np.uint8)
    wide[:, ::2] = frame.image
    strided = Frame(wide[:, ::2], frame.seq, frame.t_host_s)  # a column-strided view of the image
    assert not strided.image.flags.c_contiguous
    metrics = processor.process(strided)
    assert metrics.valid
    assert metrics.cop_x == pytest.approx(0.5, abs=0.08)


def test_a_failed_frame_does_not_break_the_shear_history(sensor: Sensor, processor: TactileProcessor) -> None:
    state = ContactState(normal_force_n=0.3, shear_x_px=1.0)
    processor.process(sensor.frame(state))
    assert not processor.process(None).valid
    metrics = processor.process(sensor.frame(state))
    assert metrics.shear_change_px < 0.2
    assert not metrics.slip


def test_flow_window_matches_full_frame_flow(sensor: Sensor, calibration: SensorCalibration) -> None:
    windowed = TactileProcessor(calibration, CONFIG)
    full = TactileProcessor(calibration, dataclasses.replace(CONFIG, flow_roi=False))
    for state in (ContactState(normal_force_n=0.3, shear_x_px=2.0, shear_y_px=-1.0),
                  ContactState(normal_force_n=0.4, cx=0.6, cy=-0.5, rx=0.15, ry=0.2, shear_x_px=-1.0),
                  ContactState(normal_force_n=0.2, cx=-0.8, cy=0.7, rx=0.3, ry=0.3, shear_y_px=1.5)):
        frame = sensor.frame(state)
        a, b = windowed.process(frame), full.process(frame)
        assert math.hypot(a.shear_x_px - b.shear_x_px, a.shear_y_px - b.shear_y_px) < 0.1
        assert a.fn == b.fn


def test_farneback_variant_recovers_shear_too(sensor: Sensor, calibration: SensorCalibration) -> None:
    processor = TactileProcessor(calibration, dataclasses.replace(CONFIG, flow=FlowMethod.FARNEBACK))
    state = ContactState(normal_force_n=0.3, shear_x_px=2.0, shear_y_px=-1.0)
    metrics = processor.process(sensor.frame(state))
    assert _angle_error_deg(metrics.shear_x_px, metrics.shear_y_px, 2.0, -1.0) < 10.0
    assert metrics.shear_mag_px == pytest.approx(math.hypot(2.0, 1.0), rel=0.3)


def test_fn_is_resolution_independent() -> None:
    values = []
    for height, width in ((240, 320), (480, 640)):
        sensor = Sensor(seed=21, renderer_config=RendererConfig(height=height, width=width))
        processor = TactileProcessor(calibrate(sensor.calibration_frames(), CONFIG, "right"), CONFIG)
        values.append(processor.process(sensor.frame(ContactState(normal_force_n=0.3))).fn)
    assert values[1] == pytest.approx(values[0], rel=0.1)


def test_processor_rejects_an_invalid_config(calibration: SensorCalibration) -> None:
    with pytest.raises(ValueError, match="slip_noise_factor"):
        TactileProcessor(calibration, dataclasses.replace(CONFIG, slip_noise_factor=0.0))


def test_noise_stats_type_is_kept(calibration: SensorCalibration) -> None:
    assert isinstance(calibration.noise, SensorNoise)


def test_color_difference_equals_the_float_channel_sum() -> None:
    import cv2

    from controller.tactile import color_difference

    rng = np.random.default_rng(5)
    for _ in range(5):
        image, baseline = (rng.integers(0, 256, (37, 53, 3), dtype=np.uint8) for _ in range(2))
        reference = cv2.transform(cv2.absdiff(image, baseline), np.ones((1, 3), np.float32))
        assert np.array_equal(color_difference(image, baseline), reference)


def test_dis_variant_recovers_shear_too(sensor: Sensor, calibration: SensorCalibration) -> None:
    processor = TactileProcessor(calibration, dataclasses.replace(CONFIG, flow=FlowMethod.DIS))
    state = ContactState(normal_force_n=0.3, shear_x_px=2.0, shear_y_px=-1.0)
    metrics = processor.process(sensor.frame(state))
    assert _angle_error_deg(metrics.shear_x_px, metrics.shear_y_px, 2.0, -1.0) < 10.0
    assert metrics.shear_mag_px == pytest.approx(math.hypot(2.0, 1.0), rel=0.3)


def test_lucas_kanade_reads_the_rendered_shear_closer_than_dense_dis(sensor: Sensor,
                                                                     calibration: SensorCalibration) -> None:
    assert CONFIG.flow is FlowMethod.LK
    lk = TactileProcessor(calibration, CONFIG)
    dis = TactileProcessor(calibration, dataclasses.replace(CONFIG, flow=FlowMethod.DIS))
    errors: dict[str, list[float]] = {"lk": [], "dis": []}
    for k in range(12):
        sx, sy = 2.0 * math.sin(0.5 * k), -1.0 + 0.6 * math.cos(0.4 * k)
        state = ContactState(normal_force_n=0.3, cx=0.2 * math.sin(k), shear_x_px=sx, shear_y_px=sy)
        frame = sensor.frame(state)
        for name, processor in (("lk", lk), ("dis", dis)):
            m = processor.process(frame)
            errors[name].append(math.hypot(m.shear_x_px - sx, m.shear_y_px - sy))
    assert max(errors["lk"]) < 0.15
    assert np.mean(errors["lk"]) <= np.mean(errors["dis"])


def test_lucas_kanade_tracks_a_bounded_number_of_grid_points(calibration: SensorCalibration) -> None:
    processor = TactileProcessor(calibration, CONFIG)
    height, width = calibration.image_shape[:2]
    mask = np.full((height, width), 255, np.uint8)
    points = processor._grid_points(mask, 0, 0)
    assert points is not None and 4 <= len(points) <= CONFIG.lucas_kanade.max_points
    # The grid is fixed to the image: a window at another origin sees the same image points.
    step = CONFIG.lucas_kanade.grid_px
    small = np.full((40, 40), 255, np.uint8)
    a, b = processor._grid_points(small, 100, 60), processor._grid_points(small, 103, 61)
    assert a is not None and b is not None
    assert np.all((a[:, 0, 0] + 100 - step // 2) % step == 0)
    assert np.all((b[:, 0, 0] + 103 - step // 2) % step == 0)
    assert np.all((b[:, 0, 1] + 61 - step // 2) % step == 0)


def test_a_mask_without_grid_points_falls_back_to_the_dense_mean(sensor: Sensor,
                                                                 calibration: SensorCalibration) -> None:
    lk = TactileProcessor(calibration, CONFIG)
    dis = TactileProcessor(calibration, dataclasses.replace(CONFIG, flow=FlowMethod.DIS))
    image = sensor.frame(ContactState(normal_force_n=0.3, shear_x_px=1.5)).image
    mask = np.zeros(image.shape[:2], np.uint8)
    mask[121:123, 161:163] = 255  # 2x2 pixels between the grid points (grid at 4 + 8k)
    assert lk._grid_points(mask, 0, 0) is None
    assert lk.shear_in(image, mask) == pytest.approx(dis.shear_in(image, mask))


@pytest.mark.parametrize(("field", "value"), [("window_px", 8), ("max_points", 2), ("levels", 9),
                                              ("outlier_px", 0.0), ("grid_px", 1)])
def test_lucas_kanade_params_are_validated(calibration: SensorCalibration, field: str, value: object) -> None:
    from controller.tactile.config import LucasKanadeParams

    bad = dataclasses.replace(CONFIG, lucas_kanade=dataclasses.replace(LucasKanadeParams(), **{field: value}))
    with pytest.raises(ValueError, match=f"lucas_kanade.{field}"):
        TactileProcessor(calibration, bad)


def _reference_region(processor: TactileProcessor, image: np.ndarray) -> tuple[np.ndarray, int, float] | None:
    """The contact mask, pixel count and |d| sum as the module docstring defines them, computed the
    plain way: full-frame opening, fresh arrays."""
    import cv2

    from controller.tactile import color_difference

    diff = color_difference(image, processor.calibration.baseline)
    _, mask = cv2.threshold(diff, float(processor.calibration.contact_threshold), 255, cv2.THRESH_BINARY)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    pixels = cv2.countNonZero(mask)
    if pixels < math.ceil(CONFIG.min_contact_area * mask.size):
        return None
    return mask, pixels, float(diff[mask > 0].astype(np.int64).sum())


def test_box_only_opening_and_scratch_buffers_equal_the_plain_computation(
        sensor: Sensor, calibration: SensorCalibration) -> None:
    """The region is opened on the raw mask's bounding box only, into reused buffers (#19): the same
    mask, area and |d| sum as the full-frame opening, also with isolated noise blobs far from the
    contact, at the image border and without contact; a returned region survives the next frame."""
    processor = TactileProcessor(calibration, CONFIG)
    rng = np.random.default_rng(3)
    kept = []
    for k, state in enumerate((ContactState(normal_force_n=0.3, cx=0.5, rx=0.2, ry=0.25),
                               ContactState(normal_force_n=0.4, cx=-0.9, cy=0.9, rx=0.15, ry=0.2),
                               ContactState.no_contact(), ContactState(normal_force_n=0.2))):
        image = sensor.frame(state).image.copy()
        for _ in range(k + 2):  # noise blobs: single pixels (opened away) and 4x4 squares (kept)
            y, x, size = int(rng.integers(0, 236)), int(rng.integers(0, 316)), int(rng.choice([1, 4]))
            image[y:y + size, x:x + size] = 255 - image[y:y + size, x:x + size]
        image[0:4, 316:320] = 255 - image[0:4, 316:320]  # a blob in the corner
        reference = _reference_region(processor, image)
        region = processor.contact_region(image)
        if reference is None:
            assert region is None
            continue
        assert region is not None
        mask, pixels, weight = reference
        x, y, w, h = region.box
        assert (x, y, w, h) == cv2_bounding_rect(mask)
        assert np.array_equal(region.mask, mask[y:y + h, x:x + w])
        assert region.pixels == pixels
        assert region.weight_sum == pytest.approx(weight, abs=1e-6)
        kept.append((region, mask[y:y + h, x:x + w].copy()))
    assert len(kept) >= 3
    for region, mask in kept:  # later frames did not overwrite earlier regions
        assert np.array_equal(region.mask, mask)


def cv2_bounding_rect(mask: np.ndarray) -> tuple[int, int, int, int]:
    import cv2

    return tuple(int(v) for v in cv2.boundingRect(mask))  # type: ignore[return-value]


@pytest.mark.parametrize("untracked", [0, 3])
def test_lucas_kanade_shear_is_unchanged_by_the_point_arithmetic(
        sensor: Sensor, calibration: SensorCalibration, monkeypatch: pytest.MonkeyPatch,
        untracked: int) -> None:
    """The median/outlier/mean step over the tracked points (plain Python since #19) equals the numpy
    formulation: median per axis, drop points farther than outlier_px in x or y, mean the rest; points
    LK lost (status 0) count in none of it."""
    import cv2

    processor = TactileProcessor(calibration, CONFIG)
    lk = CONFIG.lucas_kanade
    image = sensor.frame(ContactState(normal_force_n=0.35, shear_x_px=1.5, shear_y_px=-0.7)).image
    region = processor.contact_region(image)
    assert region is not None
    height, width = image.shape[:2]
    x0, y0, x1, y1 = processor._flow_window(region.box, width, height, processor._flow_margin_px)
    gray = processor._flow_input(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    previous, current = processor._baseline_flow[y0:y1, x0:x1], gray[y0:y1, x0:x1]
    bx, by = region.box[:2]
    points = processor._grid_points(region.mask, bx, by, bx - x0, by - y0)
    assert points is not None
    moved, status, _ = cv2.calcOpticalFlowPyrLK(previous, current, points, None,
                                                winSize=(lk.window_px, lk.window_px), maxLevel=lk.levels,
                                                criteria=processor._lk_criteria)
    status, moved = status.copy(), moved.copy()
    if untracked:
        status[-untracked:] = 0
        # A lost point's position is meaningless: off by less than outlier_px, it would bias the mean.
        moved[-untracked:] += 0.5
    shift = (moved - points).reshape(-1, 2)[status.reshape(-1) == 1].astype(np.float64)
    shift[0] += (5.0, -4.0)  # one mistracked point, which the outlier rule must drop
    keep = np.abs(shift - np.median(shift, axis=0)).max(axis=1) <= lk.outlier_px
    expected = shift[keep].mean(axis=0)
    assert not keep[0] and keep[1:].all()
    moved = moved.copy()
    first = int(np.flatnonzero(status.reshape(-1) == 1)[0])
    moved[first, 0] += (5.0, -4.0)

    def fake_lk(*args: object, **kwargs: object) -> tuple[np.ndarray, np.ndarray, None]:
        return moved, status, None

    monkeypatch.setattr(cv2, "calcOpticalFlowPyrLK", fake_lk)
    got = processor._tracked_shear(previous, current, region.mask, region.box, x0, y0)
    assert got is not None
    assert got == pytest.approx(tuple(expected), abs=1e-6)


def test_lucas_kanade_follows_a_large_shear_from_the_previous_frame(sensor: Sensor,
                                                                    calibration: SensorCalibration) -> None:
    """LK starts from the previous frame's shear (#19): a shear that grows to 10 px over a second is
    tracked to a tenth of a pixel with one pyramid level, and a fresh processor (no previous frame)
    reads the first frame alike."""
    assert CONFIG.lucas_kanade.levels == 1
    processor = TactileProcessor(calibration, CONFIG)
    errors = []
    for k in range(26):
        sx, sy = 0.4 * k, -0.2 * k  # up to 10 x -5 px, 0.45 px a frame
        m = processor.process(sensor.frame(ContactState(normal_force_n=0.3, shear_x_px=sx, shear_y_px=sy)))
        assert m.valid and m.contact_area > 0
        errors.append(math.hypot(m.shear_x_px - sx, m.shear_y_px - sy))
    assert max(errors) < 0.3, errors
    # From zero (no previous frame), one level alone does not reach 10 px: the guess is what tracks it.
    fresh = TactileProcessor(calibration, CONFIG)
    far = fresh.process(sensor.frame(ContactState(normal_force_n=0.3, shear_x_px=10.0, shear_y_px=-5.0)))
    assert math.hypot(far.shear_x_px - 10.0, far.shear_y_px + 5.0) > 1.0
    first = TactileProcessor(calibration, CONFIG).process(
        sensor.frame(ContactState(normal_force_n=0.3, shear_x_px=0.8, shear_y_px=-0.4)))
    assert math.hypot(first.shear_x_px - 0.8, first.shear_y_px + 0.4) < 0.15
