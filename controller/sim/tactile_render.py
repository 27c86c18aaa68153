"""Synthetic GelSight / MC-Tac style tactile images from a simple contact state.

A hand-written shading model (no OpenGL, no learned optics) in the spirit of TACTO's config: the gel
is a flat surface lit by three coloured directional LEDs at azimuths 30/150/270 degrees (red, green,
blue; each LED slightly brighter on its own side of the gel). A contact presses an elliptical,
Hertz-like dimple ``depth * (1 - r^2)^p`` into the gel (``p`` = ``profile_exponent``, smooth at the
edge for p > 1) whose depth grows with the normal force (``depth ~ F^indent_exponent``, linear by
default); the dimple tilts the surface normals (coloured shading) and darkens the pressed gel in
proportion to the local depth. The gel carries a fixed fine speckle texture (seeded) that is dragged
by the tangential (shear) displacement inside and around the patch, so dense optical flow recovers
the shear. Vignetting and per-frame Gaussian sensor noise complete the image.

The defaults are tuned with ``controller.tactile.metrics`` so that the default patch gives
F_n ~ 10 x normal force [N] over 0.05-0.6 N (see that module's docstring and its tests).

Geometry: patch centre ``cx, cy`` and semi-axes ``rx, ry`` are normalized image coordinates (-1..1
across the width/height, +x right, +y down), so a state renders the same picture at any resolution.
Shear is the gel surface displacement in pixels: the full displacement inside the patch ellipse,
falling off smoothly outside it (Gaussian over ``shear_falloff`` patch radii), as the gel stretches.

Speed: everything that does not depend on the contact (texture, vignetting, flat shading, pixel
grids, a bank of Gaussian noise fields) is precomputed; a frame only shades the patch's bounding box,
remaps the texture there (``cv2.remap``) and adds a randomly offset window of the noise bank with
saturating uint8 arithmetic. Drawing fresh Gaussian noise per frame would cost ~4 ms at 320x240; the
bank with random offsets is the same noise distribution at ~0.05 ms. Rendering is deterministic for a
given seed and call sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from controller.config_loader import require

_NOISE_BANK_SIZE = 8
_NOISE_PAD_PX = 32


@dataclass(frozen=True, slots=True)
class ContactState:
    """What touches one gel: force, patch ellipse (normalized coordinates) and shear displacement.

    ``normal_force_n`` newtons pressing the gel (0 = no contact); ``cx, cy`` patch centre and
    ``rx, ry`` patch semi-axes, normalized (-1..1 image coordinates, +x right, +y down; ``rx`` is a
    fraction of the half-width, ``ry`` of the half-height); ``angle_rad`` rotates the patch (pixel
    frame, +x towards +y); ``shear_x_px, shear_y_px`` gel surface displacement in pixels.
    The default patch (centred, semi-axes 0.25 x 0.36: about 80 x 86 px at 320x240, 7 % of the
    image) is the one the F_n-to-force mapping is specified for.
    """

    normal_force_n: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    rx: float = 0.25
    ry: float = 0.36
    angle_rad: float = 0.0
    shear_x_px: float = 0.0
    shear_y_px: float = 0.0

    @classmethod
    def no_contact(cls) -> ContactState:
        return cls(normal_force_n=0.0)

    @property
    def in_contact(self) -> bool:
        return self.normal_force_n > 0.0 and self.rx > 0.0 and self.ry > 0.0


@dataclass(frozen=True, slots=True)
class RendererConfig:
    """Optics of the synthetic sensor. Intensities are 8-bit levels; angles degrees.

    ``led_bgr`` gives each LED's BGR colour (levels reached at normal incidence), one per entry of
    ``led_azimuth_deg``; ``led_elevation_deg`` is the LEDs' angle above the gel plane (low grazing
    light makes slopes visible). ``indent_depth_per_n`` is the dimple depth per newton in units of the
    image half-width (resolution independent); ``press_darkening`` levels of darkening at the dimple's
    deepest point per unit of that depth; ``indent_exponent`` makes the depth ``~ F^exponent``
    (1 = linear); ``profile_exponent`` shapes the dimple ``(1 - r^2)^p``. ``led_spread`` relative
    brightness gain of each LED across the gel towards its own side; ``vignette_strength`` relative
    darkening in the corners. ``texture_strength`` relative albedo variation of the gel speckle,
    ``texture_sigma_px`` its grain size; ``noise_sigma`` per-channel Gaussian noise (levels);
    ``shear_falloff`` how far (in patch radii) outside the patch the shear displacement reaches.
    """

    height: int = 240
    width: int = 320
    led_azimuth_deg: tuple[float, ...] = (30.0, 150.0, 270.0)
    led_bgr: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 190.0), (0.0, 190.0, 0.0),
                                                        (190.0, 0.0, 0.0))
    led_elevation_deg: float = 30.0
    ambient_bgr: tuple[float, float, float] = (45.0, 45.0, 45.0)
    led_spread: float = 0.3
    vignette_strength: float = 0.3
    texture_strength: float = 0.06
    texture_sigma_px: float = 1.0
    noise_sigma: float = 1.5
    indent_depth_per_n: float = 0.20
    indent_exponent: float = 1.0
    press_darkening: float = 700.0
    profile_exponent: float = 1.25
    shear_falloff: float = 0.6

    def validate(self) -> None:
        require(16 <= self.height <= 4096, "height", "must be 16..4096 pixels")
        require(16 <= self.width <= 4096, "width", "must be 16..4096 pixels")
        require(len(self.led_azimuth_deg) >= 1, "led_azimuth_deg", "needs at least one LED")
        require(len(self.led_bgr) == len(self.led_azimuth_deg), "led_bgr",
                "needs one BGR colour per LED azimuth")
        require(all(len(c) == 3 and all(v >= 0 for v in c) for c in self.led_bgr), "led_bgr",
                "each colour must be three non-negative levels")
        require(0.0 < self.led_elevation_deg < 90.0, "led_elevation_deg", "must be in (0, 90)")
        require(len(self.ambient_bgr) == 3 and all(v >= 0 for v in self.ambient_bgr), "ambient_bgr",
                "must be three non-negative levels")
        require(0.0 <= self.led_spread < 1.0, "led_spread", "must be in [0, 1)")
        require(0.0 <= self.vignette_strength < 1.0, "vignette_strength", "must be in [0, 1)")
        require(0.0 <= self.texture_strength < 0.5, "texture_strength", "must be in [0, 0.5)")
        require(self.texture_sigma_px > 0.0, "texture_sigma_px", "must be positive")
        require(0.0 <= self.noise_sigma <= 40.0, "noise_sigma", "must be in [0, 40] levels")
        require(self.indent_depth_per_n >= 0.0, "indent_depth_per_n", "must be non-negative")
        require(0.3 <= self.indent_exponent <= 1.5, "indent_exponent", "must be in [0.3, 1.5]")
        require(self.press_darkening >= 0.0, "press_darkening", "must be non-negative")
        require(self.profile_exponent >= 1.0, "profile_exponent", "must be >= 1 (smooth patch edge)")
        require(self.shear_falloff > 0.0, "shear_falloff", "must be positive")


class GelRenderer:
    """Renders ``ContactState`` to an HxWx3 uint8 BGR gel image (deterministic for a seed)."""

    def __init__(self, config: RendererConfig | None = None, seed: int = 0) -> None:
        self.config = config or RendererConfig()
        self.config.validate()
        cfg = self.config
        h, w = cfg.height, cfg.width
        rng = np.random.default_rng(seed)
        self._rng = rng

        self._xs = np.arange(w, dtype=np.float32)[None, :].repeat(h, axis=0)
        self._ys = np.arange(h, dtype=np.float32)[:, None].repeat(w, axis=1)
        xn = (self._xs + 0.5) * (2.0 / w) - 1.0
        yn = (self._ys + 0.5) * (2.0 / h) - 1.0
        self._vignette = (1.0 - cfg.vignette_strength * 0.5 * (xn * xn + yn * yn)).astype(np.float32)

        speckle = rng.standard_normal((h, w)).astype(np.float32)
        speckle = cv2.GaussianBlur(speckle, (0, 0), cfg.texture_sigma_px, borderType=cv2.BORDER_REFLECT)
        speckle *= cfg.texture_strength / max(float(speckle.std()), 1e-6)
        self._albedo = (1.0 + speckle).astype(np.float32)

        elev = math.radians(cfg.led_elevation_deg)
        az = np.radians(np.asarray(cfg.led_azimuth_deg, dtype=np.float64))
        # Light directions in the image frame (x right, y down, z out of the gel towards the camera).
        self._lights = np.stack([np.cos(az) * math.cos(elev), np.sin(az) * math.cos(elev),
                                 np.full_like(az, math.sin(elev))], axis=1).astype(np.float32)
        self._led_bgr = np.asarray(cfg.led_bgr, dtype=np.float32)  # (K, 3)
        self._ambient = np.asarray(cfg.ambient_bgr, dtype=np.float32)
        # The LEDs sit at the gel's rim: each is brighter on its own side (linear falloff across).
        self._led_spread = [(1.0 + cfg.led_spread * 0.5 * (xn * math.cos(a) + yn * math.sin(a)))
                            .astype(np.float32) for a in az]
        self._flat_ch = []
        for ch in range(3):
            flat = np.full((h, w), self._ambient[ch], dtype=np.float32)
            for k in range(len(az)):
                flat += self._led_spread[k] * np.float32(math.sin(elev) * self._led_bgr[k, ch])
            self._flat_ch.append(flat)
        self._gain = (self._albedo * self._vignette).astype(np.float32)
        background = cv2.merge([self._gain * flat for flat in self._flat_ch])
        self._background = np.clip(background + 0.5, 0, 255).astype(np.uint8)

        # Bank of seeded Gaussian noise fields, split into the positive and negative parts so a frame
        # adds its noise with two saturating uint8 operations.
        bank_shape = (_NOISE_BANK_SIZE, h + _NOISE_PAD_PX, w + _NOISE_PAD_PX, 3)
        self._noise_pos = np.empty(bank_shape, dtype=np.uint8)
        self._noise_neg = np.empty(bank_shape, dtype=np.uint8)
        for k in range(_NOISE_BANK_SIZE):
            noise = np.rint(rng.normal(0.0, cfg.noise_sigma, bank_shape[1:]))
            self._noise_pos[k] = np.clip(noise, 0, 255)
            self._noise_neg[k] = np.clip(-noise, 0, 255)

    @property
    def background(self) -> np.ndarray:
        """The noise-free non-contact image (read-only view)."""
        view = self._background.view()
        view.flags.writeable = False
        return view

    def render(self, state: ContactState) -> np.ndarray:
        """One noisy BGR frame of the gel under ``state``."""
        image = self._background.copy()
        if state.in_contact:
            self._shade_contact(image, state)
        if self.config.noise_sigma > 0.0:
            self._add_noise(image)
        return image

    def _add_noise(self, image: np.ndarray) -> None:
        h, w = self.config.height, self.config.width
        k = int(self._rng.integers(_NOISE_BANK_SIZE))
        dy, dx = (int(v) for v in self._rng.integers(0, _NOISE_PAD_PX + 1, size=2))
        cv2.add(image, self._noise_pos[k, dy:dy + h, dx:dx + w], dst=image)
        cv2.subtract(image, self._noise_neg[k, dy:dy + h, dx:dx + w], dst=image)

    def _box(self, x0: float, y0: float, a_px: float, b_px: float, angle_rad: float,
             reach: float) -> tuple[int, int, int, int] | None:
        """Pixel box (x_lo, y_lo, x_hi, y_hi) of the rotated ellipse scaled by ``reach``, or None."""
        c, s = math.cos(angle_rad), math.sin(angle_rad)
        half_w = reach * math.hypot(a_px * c, b_px * s) + 1.0
        half_h = reach * math.hypot(a_px * s, b_px * c) + 1.0
        h, w = self.config.height, self.config.width
        x_lo, x_hi = max(0, math.floor(x0 - half_w)), min(w, math.ceil(x0 + half_w) + 1)
        y_lo, y_hi = max(0, math.floor(y0 - half_h)), min(h, math.ceil(y0 + half_h) + 1)
        if x_lo >= x_hi or y_lo >= y_hi:
            return None
        return x_lo, y_lo, x_hi, y_hi

    def _ellipse_coords(self, box: tuple[int, int, int, int], x0: float, y0: float, a_px: float,
                        b_px: float, angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """Patch-frame coordinates (u, v) in units of the semi-axes over ``box``."""
        x_lo, y_lo, x_hi, y_hi = box
        c, s = math.cos(angle_rad), math.sin(angle_rad)
        dx = self._xs[y_lo:y_hi, x_lo:x_hi] - np.float32(x0)
        dy = self._ys[y_lo:y_hi, x_lo:x_hi] - np.float32(y0)
        u = dx * np.float32(c / a_px)
        v = dy * np.float32(c / b_px)
        dx *= np.float32(s / b_px)
        v -= dx
        dy *= np.float32(s / a_px)
        u += dy
        return u, v

    def _shade_contact(self, image: np.ndarray, state: ContactState) -> None:
        cfg = self.config
        h, w = cfg.height, cfg.width
        a_px = state.rx * w / 2.0
        b_px = state.ry * h / 2.0
        x0 = (state.cx + 1.0) * w / 2.0 - 0.5
        y0 = (state.cy + 1.0) * h / 2.0 - 0.5
        sheared = state.shear_x_px != 0.0 or state.shear_y_px != 0.0
        outer = self._box(x0, y0, a_px, b_px, state.angle_rad, 1.0 + cfg.shear_falloff if sheared else 1.0)
        dimple = self._box(x0, y0, a_px, b_px, state.angle_rad, 1.0)
        if outer is None:
            return
        ox_lo, oy_lo, ox_hi, oy_hi = outer

        # Texture dragged by the shear: the displacement is the full shear inside the ellipse and
        # falls off smoothly (Gaussian in the elliptical radius) outside it, as the gel stretches.
        if sheared:
            u, v = self._ellipse_coords(outer, x0, y0, a_px, b_px, state.angle_rad)
            r = cv2.magnitude(u, v)
            excess = np.maximum(r - np.float32(1.0), np.float32(0.0)) * np.float32(2.0 / cfg.shear_falloff)
            weight = np.exp(-(excess * excess))
            map_x = self._xs[oy_lo:oy_hi, ox_lo:ox_hi] - np.float32(state.shear_x_px) * weight
            map_y = self._ys[oy_lo:oy_hi, ox_lo:ox_hi] - np.float32(state.shear_y_px) * weight
            albedo = cv2.remap(self._albedo, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            gain = albedo * self._vignette[oy_lo:oy_hi, ox_lo:ox_hi]
        else:
            gain = self._gain[oy_lo:oy_hi, ox_lo:ox_hi]
        channels = [gain * flat[oy_lo:oy_hi, ox_lo:ox_hi] for flat in self._flat_ch]
        if dimple is not None:  # None: only the sheared halo of an off-image patch is visible
            self._shade_dimple(channels, gain, outer, dimple, state, x0, y0, a_px, b_px)
        # Round each float plane to uint8 before interleaving: merging bytes moves a quarter of the
        # data of merging floats (same values as clip, +0.5 and truncate on the merged image).
        planes = []
        for plane in channels:
            np.clip(plane, 0.0, 255.0, out=plane)
            plane += np.float32(0.5)
            planes.append(plane.astype(np.uint8))
        image[oy_lo:oy_hi, ox_lo:ox_hi] = cv2.merge(planes)

    def _shade_dimple(self, channels: list[np.ndarray], gain: np.ndarray, outer: tuple[int, int, int, int],
                      dimple: tuple[int, int, int, int], state: ContactState, x0: float, y0: float,
                      a_px: float, b_px: float) -> None:
        """Overwrite the dimple box of ``channels`` (which cover ``outer``) with the pressed shading."""
        cfg = self.config
        w = cfg.width
        ox_lo, oy_lo = outer[0], outer[1]
        # Dimple height h = depth * (1 - r^2)^p inside the ellipse (pixels into the gel); its slope
        # follows analytically from dh/d(r^2) and d(r^2)/dx, d(r^2)/dy.
        dx_lo, dy_lo, dx_hi, dy_hi = dimple
        u, v = self._ellipse_coords(dimple, x0, y0, a_px, b_px, state.angle_rad)
        # In-place arithmetic in the same operation order as the plain expressions (bit-identical
        # images): the box is small, so temporaries and their allocation dominate otherwise.
        inside = u * u
        inside += v * v
        np.subtract(np.float32(1.0), inside, out=inside)
        np.maximum(inside, np.float32(0.0), out=inside)
        depth_px = cfg.indent_depth_per_n * state.normal_force_n ** cfg.indent_exponent * w / 2.0
        p = cfg.profile_exponent
        # inside ** (p - 1) is already 0 outside the ellipse, except for p = 1 (0 ** 0 is 1)
        base = np.power(inside, np.float32(p - 1.0)) if p > 1.0 else (inside > 0.0).astype(np.float32)
        height = base * inside
        slope = base
        slope *= np.float32(-2.0 * p * depth_px)  # 2 * dh/d(r^2)
        c, s = math.cos(state.angle_rad), math.sin(state.angle_rad)
        tmp = v * np.float32(s / b_px)
        gx = u * np.float32(c / a_px)
        gx -= tmp
        gx *= slope
        np.multiply(v, np.float32(c / b_px), out=tmp)
        gy = u * np.float32(s / a_px)
        gy += tmp
        gy *= slope
        # The gel surface is z = -h: its outward normal is (dh/dx, dh/dy, 1), normalized.
        inv_norm = gx * gx
        inv_norm += np.float32(1.0)
        np.multiply(gy, gy, out=tmp)
        inv_norm += tmp
        np.sqrt(inv_norm, out=inv_norm)
        np.divide(np.float32(1.0), inv_norm, out=inv_norm)
        sub = (slice(dy_lo - oy_lo, dy_hi - oy_lo), slice(dx_lo - ox_lo, dx_hi - ox_lo))
        gain_d = gain[sub]
        darkening = height
        darkening *= np.float32(cfg.press_darkening * depth_px / (w / 2.0))
        shaded = [np.full(inside.shape, level, dtype=np.float32) for level in self._ambient]
        ndotl = slope  # reused as scratch: slope is no longer needed
        for k, (light, colour) in enumerate(zip(self._lights, self._led_bgr, strict=True)):
            np.multiply(gx, light[0], out=ndotl)
            np.multiply(gy, light[1], out=tmp)
            ndotl += tmp
            ndotl += light[2]
            ndotl *= inv_norm
            np.maximum(ndotl, np.float32(0.0), out=ndotl)
            ndotl *= self._led_spread[k][dy_lo:dy_hi, dx_lo:dx_hi]
            for ch in range(3):
                if colour[ch] != 0.0:
                    np.multiply(ndotl, colour[ch], out=tmp)
                    shaded[ch] += tmp
        for ch in range(3):
            shaded[ch] *= gain_d
            np.subtract(shaded[ch], darkening, out=channels[ch][sub])
