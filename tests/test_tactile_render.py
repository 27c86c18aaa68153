"""Synthetic gel renderer: determinism, geometry, noise and shear-driven texture motion."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from controller.config_loader import ConfigError, from_mapping
from controller.sim.tactile_render import ContactState, GelRenderer, RendererConfig


def _highpass(image: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return gray - cv2.GaussianBlur(gray, (0, 0), 3.0)


def test_same_seed_same_frames_and_other_seed_differs() -> None:
    states = [ContactState.no_contact(), ContactState(normal_force_n=0.3, shear_x_px=1.0),
              ContactState(normal_force_n=0.5, cx=0.3, cy=-0.2, angle_rad=0.4)]
    renderer_a, renderer_b = GelRenderer(seed=7), GelRenderer(seed=7)
    first = [renderer_a.render(s) for s in states]
    second = [renderer_b.render(s) for s in states]
    for a, b in zip(first, second, strict=True):
        assert np.array_equal(a, b)
    other = GelRenderer(seed=8).render(states[1])
    assert not np.array_equal(other, first[1])


def test_frames_are_bgr_uint8_of_the_configured_size() -> None:
    renderer = GelRenderer(RendererConfig(height=120, width=200), seed=0)
    image = renderer.render(ContactState(normal_force_n=0.2))
    assert image.shape == (120, 200, 3)
    assert image.dtype == np.uint8
    default = GelRenderer(seed=0).render(ContactState.no_contact())
    assert default.shape == (240, 320, 3)


def test_consecutive_frames_get_fresh_noise_of_the_configured_sigma() -> None:
    renderer = GelRenderer(RendererConfig(noise_sigma=2.0), seed=1)
    background = renderer.background.astype(np.float64)
    a = renderer.render(ContactState.no_contact()).astype(np.float64)
    b = renderer.render(ContactState.no_contact()).astype(np.float64)
    assert not np.array_equal(a, b)
    assert (a - background).std() == pytest.approx(2.0, rel=0.15)
    assert abs((a - background).mean()) < 0.2


def test_noise_free_renderer_returns_the_background() -> None:
    renderer = GelRenderer(RendererConfig(noise_sigma=0.0), seed=2)
    assert np.array_equal(renderer.render(ContactState.no_contact()), renderer.background)


def test_contact_changes_the_patch_and_leaves_the_far_gel_alone() -> None:
    renderer = GelRenderer(RendererConfig(noise_sigma=0.0), seed=3)
    state = ContactState(normal_force_n=0.4, cx=0.5, cy=0.0, rx=0.2, ry=0.3)
    image = renderer.render(state).astype(np.int16)
    diff = np.abs(image - renderer.background.astype(np.int16)).sum(axis=2)
    h, w = diff.shape
    x0 = round((0.5 + 1.0) * w / 2.0)
    assert diff[h // 2 - 10:h // 2 + 10, x0 - 20:x0 + 20].mean() > 20.0
    assert diff[:, : w // 3].max() == 0  # left third: untouched


def test_stronger_press_changes_the_image_more() -> None:
    renderer = GelRenderer(RendererConfig(noise_sigma=0.0), seed=4)
    background = renderer.background.astype(np.int16)
    changes = [np.abs(renderer.render(ContactState(normal_force_n=f)).astype(np.int16) - background).sum()
               for f in (0.05, 0.2, 0.5)]
    assert changes[0] < changes[1] < changes[2]


def test_shear_drags_the_gel_texture_by_the_shear_displacement() -> None:
    renderer = GelRenderer(RendererConfig(noise_sigma=0.0), seed=5)
    pressed = renderer.render(ContactState(normal_force_n=0.3))
    sheared = renderer.render(ContactState(normal_force_n=0.3, shear_x_px=2.0, shear_y_px=-1.0))
    # Central 40x40 window, well inside the default patch (semi-axes ~40 x 43 px).
    window = (slice(100, 140), slice(140, 180))
    hann = cv2.createHanningWindow((40, 40), cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(_highpass(pressed)[window], _highpass(sheared)[window], hann)
    assert dx == pytest.approx(2.0, abs=0.25)
    assert dy == pytest.approx(-1.0, abs=0.25)


def test_shear_without_contact_renders_nothing() -> None:
    renderer = GelRenderer(RendererConfig(noise_sigma=0.0), seed=6)
    image = renderer.render(ContactState(normal_force_n=0.0, shear_x_px=3.0))
    assert np.array_equal(image, renderer.background)


def test_patch_partly_or_fully_outside_the_image() -> None:
    renderer = GelRenderer(RendererConfig(noise_sigma=0.0), seed=7)
    edge = renderer.render(ContactState(normal_force_n=0.5, cx=0.95, cy=-0.9, shear_x_px=1.0))
    assert not np.array_equal(edge, renderer.background)
    outside = renderer.render(ContactState(normal_force_n=0.5, cx=3.0, cy=0.0, rx=0.2, ry=0.2))
    assert np.array_equal(outside, renderer.background)


def test_rotated_patch_is_elongated_along_its_angle() -> None:
    renderer = GelRenderer(RendererConfig(noise_sigma=0.0), seed=8)
    state = ContactState(normal_force_n=0.5, rx=0.1, ry=0.6, angle_rad=math.radians(90.0))
    diff = np.abs(renderer.render(state).astype(np.int16) - renderer.background.astype(np.int16)).sum(axis=2)
    ys, xs = np.nonzero(diff > 10)
    # ry (along the patch's own y axis) now points along the image x axis.
    assert xs.max() - xs.min() > 2 * (ys.max() - ys.min())


@pytest.mark.parametrize(("field", "value"), [("height", 8), ("noise_sigma", -1.0),
                                              ("led_elevation_deg", 95.0), ("profile_exponent", 0.5),
                                              ("led_bgr", ((0.0, 0.0, 1.0),))])
def test_invalid_renderer_config_is_rejected(field: str, value: object) -> None:
    with pytest.raises(ConfigError) as info:
        GelRenderer(RendererConfig(**{field: value}))
    assert info.value.field == field


def test_renderer_config_loads_from_a_mapping() -> None:
    config = from_mapping(RendererConfig, {"led_bgr": [[0, 0, 120], [0, 120, 0], [120, 0, 0]],
                                           "ambient_bgr": [40, 40, 50], "noise_sigma": 2})
    assert config.led_bgr == ((0.0, 0.0, 120.0), (0.0, 120.0, 0.0), (120.0, 0.0, 0.0))
    assert config.ambient_bgr == (40.0, 40.0, 50.0)
    with pytest.raises(ConfigError) as info:
        from_mapping(RendererConfig, {"ambient_bgr": [40, 40]})
    assert info.value.field == "ambient_bgr"
