"""Tactile calibration: baseline, threshold and noise statistics, and every refusal."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.config_loader import ConfigError, from_mapping
from controller.sim.tactile_render import ContactState, GelRenderer, RendererConfig
from controller.tactile import (
    CalibrationError,
    DisPreset,
    FlowMethod,
    SensorCalibration,
    TactileConfig,
    calibrate,
    noise_stats,
)
from controller.types import Frame, NoiseStats, SensorNoise

CONFIG = TactileConfig()
N = CONFIG.calibration_frames


def _frames(count: int = N, seed: int = 3, renderer_config: RendererConfig | None = None,
            states: dict[int, ContactState] | None = None) -> list[Frame]:
    renderer = GelRenderer(renderer_config, seed=seed)
    states = states or {}
    return [Frame(renderer.render(states.get(i, ContactState.no_contact())), i, 0.04 * i)
            for i in range(count)]


@pytest.fixture(scope="module")
def calibration() -> SensorCalibration:
    return calibrate(_frames(), CONFIG, "left")


def test_calibration_builds_baseline_threshold_and_noise(calibration: SensorCalibration) -> None:
    background = GelRenderer(seed=3).background
    assert calibration.sensor == "left"
    assert calibration.image_shape == (240, 320, 3)
    assert calibration.baseline.shape == (240, 320, 3) and calibration.baseline.dtype == np.uint8
    assert calibration.baseline_gray.shape == (240, 320)
    # The multi-frame mean removes most of the per-frame noise (sigma 1.5 levels per channel).
    assert np.abs(calibration.baseline.astype(np.float64) - background).mean() < 0.6
    assert CONFIG.threshold_floor <= calibration.contact_threshold <= CONFIG.max_contact_threshold
    assert calibration.noise.contact_threshold == calibration.contact_threshold
    assert calibration.frames_used == N
    assert calibration.image_noise_level > 0.0


def test_threshold_is_the_margin_times_the_upper_percentile_of_the_difference() -> None:
    frames = _frames()
    calibration = calibrate(frames, CONFIG, "left")
    diffs = np.stack([np.abs(f.image.astype(np.int16) - calibration.baseline.astype(np.int16)).sum(axis=2)
                      for f in frames])
    expected = CONFIG.threshold_margin * np.percentile(np.minimum(diffs, 255), CONFIG.contact_percentile)
    assert calibration.contact_threshold == pytest.approx(max(CONFIG.threshold_floor, expected))


def test_noise_statistics_cover_every_proxy(calibration: SensorCalibration) -> None:
    noise = calibration.noise
    assert isinstance(noise, SensorNoise)
    for stats in (noise.fn, noise.contact_area, noise.cop, noise.shear_mag_px, noise.shear_change_px):
        assert isinstance(stats, NoiseStats)
        assert stats.std >= 0.0
        assert stats.p99 >= stats.mean >= 0.0
    # Without contact the threshold keeps every contact proxy at exactly zero ...
    assert noise.fn == NoiseStats(0.0, 0.0, 0.0)
    assert noise.contact_area.p99 == 0.0
    # ... while the probe-region flow measures the real, small shear noise.
    assert 0.0 < noise.shear_mag_px.p99 < 0.2
    assert 0.0 < noise.shear_change_px.p99 < 0.2


def test_noisier_camera_gives_higher_threshold_and_shear_noise(calibration: SensorCalibration) -> None:
    noisy = calibrate(_frames(renderer_config=RendererConfig(noise_sigma=3.0)), CONFIG, "left")
    assert noisy.contact_threshold > calibration.contact_threshold
    assert noisy.noise.shear_change_px.p99 > calibration.noise.shear_change_px.p99


def test_touched_gel_is_refused() -> None:
    frames = _frames(states={12: ContactState(normal_force_n=0.3, cx=0.3)})
    with pytest.raises(CalibrationError, match="frame 12") as info:
        calibrate(frames, CONFIG, "right")
    assert "touched" in str(info.value)
    assert info.value.sensor == "right"
    assert "'right'" in str(info.value)


def test_touch_throughout_half_the_frames_is_refused() -> None:
    frames = _frames(states={i: ContactState(normal_force_n=0.2 + 0.01 * i) for i in range(15)})
    with pytest.raises(CalibrationError, match="touched"):
        calibrate(frames, CONFIG, "left")


def test_lighting_jump_is_refused() -> None:
    frames = _frames()
    brighter = np.clip(frames[20].image.astype(np.int16) + 25, 0, 255).astype(np.uint8)
    frames[20] = Frame(brighter, frames[20].seq, frames[20].t_host_s)
    with pytest.raises(CalibrationError, match="unstable"):
        calibrate(frames, CONFIG, "left")


def test_too_few_frames_are_refused() -> None:
    with pytest.raises(CalibrationError, match=f"missing frames: got {N - 1}, need {N}"):
        calibrate(_frames(N - 1), CONFIG, "left")


def test_none_frame_is_refused() -> None:
    frames: list[Frame | None] = list(_frames())
    frames[4] = None
    with pytest.raises(CalibrationError, match="frame 4 is None"):
        calibrate(frames, CONFIG, "left")


@pytest.mark.parametrize(("image", "reason"), [
    (np.zeros((240, 320, 3), dtype=np.float32), "not an HxWx3 uint8"),
    (np.zeros((240, 320), dtype=np.uint8), "not an HxWx3 uint8"),
    (np.zeros((120, 160, 3), dtype=np.uint8), "has shape"),
])
def test_malformed_or_inconsistent_frames_are_refused(image: np.ndarray, reason: str) -> None:
    frames = _frames()
    frames[7] = Frame(image, frames[7].seq, frames[7].t_host_s)
    with pytest.raises(CalibrationError, match=reason):
        calibrate(frames, CONFIG, "left")


def test_repeated_frames_are_refused() -> None:
    frames = _frames()
    frames[10] = frames[9]
    with pytest.raises(CalibrationError, match="repeated or out of order"):
        calibrate(frames, CONFIG, "left")


def test_frozen_camera_is_refused() -> None:
    image = GelRenderer(seed=3).render(ContactState.no_contact())
    frames = [Frame(image.copy(), i, 0.04 * i) for i in range(N)]
    with pytest.raises(CalibrationError, match="frozen"):
        calibrate(frames, CONFIG, "left")


def test_dead_camera_is_refused() -> None:
    rng = np.random.default_rng(0)
    frames = [Frame(np.clip(rng.normal(3.0, 1.5, (240, 320, 3)), 0, 255).astype(np.uint8), i, 0.04 * i)
              for i in range(N)]
    with pytest.raises(CalibrationError, match="dead or covered"):
        calibrate(frames, CONFIG, "left")


def test_too_noisy_camera_is_refused() -> None:
    frames = _frames(renderer_config=RendererConfig(noise_sigma=12.0))
    with pytest.raises(CalibrationError, match="too noisy"):
        calibrate(frames, CONFIG, "left")


def test_shear_noise_limit_is_enforced() -> None:
    strict = dataclasses.replace(CONFIG, max_shear_noise_px=0.001)
    with pytest.raises(CalibrationError, match="too noisy for shear"):
        calibrate(_frames(), strict, "left")


def test_calibration_error_is_a_value_error() -> None:
    error = CalibrationError("left", "something")
    assert isinstance(error, ValueError)
    assert error.reason == "something"


def test_noise_stats_values() -> None:
    stats = noise_stats([0.0, 1.0, 2.0, 3.0])
    assert stats.mean == pytest.approx(1.5)
    assert stats.std == pytest.approx(np.std([0.0, 1.0, 2.0, 3.0]))
    assert stats.p99 == pytest.approx(np.percentile([0.0, 1.0, 2.0, 3.0], 99.0))


def test_config_loads_from_a_mapping_with_enums() -> None:
    config = from_mapping(TactileConfig, {"flow": "farneback", "dis_preset": "medium",
                                          "farneback": {"winsize": 21}})
    assert config.flow is FlowMethod.FARNEBACK
    assert config.dis_preset is DisPreset.MEDIUM
    assert config.farneback.winsize == 21


@pytest.mark.parametrize(("data", "field"), [
    ({"calibration_frames": 2}, "calibration_frames"),
    ({"flow": "lucas-kanade"}, "flow"),
    ({"contact_percentile": 100.0}, "contact_percentile"),
    ({"threshold_floor": 50.0}, "max_contact_threshold"),
    ({"farneback": {"poly_n": 6}}, "farneback.poly_n"),
    ({"slip_min_change_px": 0.0}, "slip_min_change_px"),
])
def test_invalid_config_is_rejected_with_the_field_name(data: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError) as info:
        from_mapping(TactileConfig, data)
    assert info.value.field == field


def test_calibration_rejects_an_invalid_config() -> None:
    with pytest.raises(ConfigError, match="calibration_frames"):
        calibrate(_frames(), dataclasses.replace(CONFIG, calibration_frames=1), "left")
