"""Front and wrist RGB views of the simulated workcell, drawn with OpenCV from a ``WorldSnapshot``.

Pinhole cameras with square pixels; everything is projected from 3-D primitives (table grid, place
marker, arm links, fingers, the cup as a squeezable truncated cone, the disturbance stick) and drawn
with anti-aliased ``cv2`` polygons and lines. The front camera's static scene (table, grid, marker,
robot base) is rendered once and copied per frame. Sensor noise is a randomly offset window of a
seeded bank of Gaussian fields added with saturating uint8 arithmetic (fresh noise per frame would
cost more than the whole drawing).

The cup's shape comes from the snapshot (``WorldSnapshot.cup_geometry``: this episode's cup, drawn
per seed by ``CupVariation``), its look from the cup type the renderer was built for, so one renderer
serves every episode of a session. Looks: the plastic cup is pale and translucent with faint edges
(hard to judge on video, as in the paper), the paper cup is opaque white with a coloured band
("clearer visual boundaries", App. "Paper-Cup Scope Notes"). A visible dent (squeeze above the
cup's visible-deformation load) pinches the outline at the grasp line; an irreversible dent adds a
crease.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from controller.config_loader import require
from controller.sim.cup import CupModel
from controller.sim.kinematics import joint_positions
from controller.sim.timing import StreamTiming
from controller.sim.world import CupMode, WorldSnapshot

_NOISE_BANK = 4
_NOISE_PAD = 24
_TABLE_BGR = (95, 120, 140)
_GRID_BGR = (80, 102, 120)
_MARKER_BGR = (60, 170, 60)
_LINK_BGR = (205, 205, 200)
_JOINT_BGR = (70, 70, 70)
_FINGER_BGR = (40, 40, 40)
_PAD_BGR = (150, 110, 200)
_STICK_BGR = (40, 90, 150)


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """One RGB stream: resolution, rate, latency and noise (defaults: 640x480 at 30 fps)."""

    width: int = 640
    height: int = 480
    fps: float = 30.0
    latency_s: float = 0.05
    """Exposure to host arrival (UVC / RealSense colour: 40–70 ms is typical)."""
    phase_s: float = 0.0
    """Offset of this camera's exposure clock (cameras are not synchronized)."""
    hfov_deg: float = 69.0
    noise_sigma: float = 2.0
    timing: StreamTiming = field(default_factory=StreamTiming)
    """Latency jitter and dropped frames (docs/simulation.md, "Streams")."""

    def validate(self) -> None:
        require(32 <= self.width <= 4096, "width", "must be 32..4096 pixels")
        require(32 <= self.height <= 4096, "height", "must be 32..4096 pixels")
        require(1.0 <= self.fps <= 240.0, "fps", "must be 1..240")
        require(0.0 <= self.latency_s <= 1.0, "latency_s", "must be 0..1 s")
        require(0.0 <= self.phase_s < 1.0 / self.fps, "phase_s", "must be within one frame period")
        require(20.0 <= self.hfov_deg <= 150.0, "hfov_deg", "must be 20..150 degrees")
        require(0.0 <= self.noise_sigma <= 8.0, "noise_sigma", "must be 0..8 levels (a usable camera)")


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # numpy's cross has a large per-call overhead for 3-vectors; the renderer calls it a few times a frame.
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def look_at(
    eye: tuple[float, float, float], target: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """World→camera rotation (rows: camera x right, y down, z forward) and the eye position."""
    eye_v = np.asarray(eye, dtype=float)
    forward = np.asarray(target, dtype=float) - eye_v
    forward /= np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0])
    right = _cross(forward, up)
    if np.linalg.norm(right) < 1e-6:
        right = np.array([0.0, -1.0, 0.0])
    right /= np.linalg.norm(right)
    down = _cross(forward, right)
    return np.stack([right, down, forward]), eye_v


class _Projector:
    """Pinhole projection for one camera pose."""

    def __init__(
        self, rotation: np.ndarray, eye: np.ndarray, width: int, height: int, hfov_deg: float
    ) -> None:
        self.r = rotation
        self.eye = eye
        self.f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
        self.cx = 0.5 * width
        self.cy = 0.5 * height
        # World → homogeneous pixels in one affine map (intrinsics folded into the rotation): a frame
        # projects a few hundred points in several calls, so fewer numpy operations matter.
        k = np.array([[self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0.0, 0.0, 1.0]])
        self._k = k
        self._a_t = (k @ rotation).T
        self._b = -(k @ rotation) @ eye

    def moved(self, rotation: np.ndarray, eye: np.ndarray) -> _Projector:
        """The same intrinsics at another pose (cheaper than a new projector: one per wrist frame)."""
        out = _Projector.__new__(_Projector)
        out.f, out.cx, out.cy, out._k = self.f, self.cx, self.cy, self._k
        out.r, out.eye = rotation, eye
        kr = self._k @ rotation
        out._a_t = kr.T
        out._b = -(kr @ eye)
        return out

    def cam(self, points: np.ndarray) -> np.ndarray:
        return (points - self.eye) @ self.r.T

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) float and depths (N,) of world points (N, 3)."""
        h = points @ self._a_t + self._b
        z = h[:, 2]
        return h[:, :2] / np.maximum(z, 1e-3)[:, None], z


_SHIFT = 4  # sub-pixel bits for cv2 drawing
_SCALE = float(1 << _SHIFT)


def _pts(uv: np.ndarray) -> np.ndarray:
    return np.rint(uv * _SCALE).astype(np.int32)


class SceneRenderer:
    """Draws one camera's view. ``mount`` is ``"front"`` (fixed) or ``"wrist"`` (on the gripper)."""

    def __init__(
        self,
        config: CameraConfig,
        mount: str,
        cup: CupModel,
        seed: int,
        front_eye: tuple[float, float, float] = (0.78, 0.02, 0.36),
        front_target: tuple[float, float, float] = (0.28, 0.0, 0.04),
    ) -> None:
        config.validate()
        if mount not in ("front", "wrist"):
            raise ValueError(f"unknown camera mount {mount!r} (known: front, wrist)")
        self.config = config
        self.mount = mount
        self.cup = cup
        rng = np.random.default_rng([seed, 0xCA3])
        self._rng = rng
        h, w = config.height, config.width
        # Full-width fields offset by rows only: a row window of a C-contiguous array is contiguous,
        # which makes the saturating add ~3x faster than a 2-D window. The noise is stored shifted by
        # +offset (≈4σ, clipped there) and the whole scene is drawn darker by the same offset, so one
        # saturating add per frame applies it; no colour of the scene is darker than the offset.
        self._offset = math.ceil(4.0 * config.noise_sigma)
        noise = np.rint(rng.normal(0.0, config.noise_sigma, (_NOISE_BANK, h + _NOISE_PAD, w, 3)))
        self._noise = np.clip(noise + self._offset, 0, 2 * self._offset).astype(np.uint8)
        dark = self._dark
        self._table_bgr = dark(_TABLE_BGR)
        self._grid_bgr = dark(_GRID_BGR)
        self._marker_bgr = dark(_MARKER_BGR)
        self._link_bgr = dark(_LINK_BGR)
        self._joint_bgr = dark(_JOINT_BGR)
        self._finger_bgr = dark(_FINGER_BGR)
        self._pad_bgr = dark(_PAD_BGR)
        self._stick_bgr = dark(_STICK_BGR)
        self._base_bgr = dark((60, 60, 60))
        self._crease_bgr = dark((90, 90, 110))
        self._rim_bgr = dark(cup.rim_bgr)
        self._band_bgr = None if cup.band_bgr is None else dark(cup.band_bgr)
        self._table_fill = np.empty((h, w, 3), dtype=np.uint8)
        self._table_fill[:, :] = np.array(self._table_bgr, dtype=np.uint8)
        self._front = None
        self._static: np.ndarray | None = None
        self._cup_cache: tuple[tuple, np.ndarray] | None = None
        self._ring_cache: tuple[tuple[float, float], np.ndarray] | None = None
        self._static_target: tuple[float, float] | None = None
        if mount == "front":
            rot, eye = look_at(front_eye, front_target)
            self._front = _Projector(rot, eye, w, h, config.hfov_deg)
        # Wrist mount in the tool frame (x across the pads, y closing axis, z approach): a RealSense
        # 9 cm behind the pads and 6 cm to the side, looking at a point 2 cm beyond the pad centre.
        self._wrist_eye = np.array([0.06, 0.0, -0.09])
        forward = np.array([0.0, 0.0, 0.02]) - self._wrist_eye
        forward /= np.linalg.norm(forward)
        right = _cross(forward, np.array([1.0, 0.0, 0.0]))
        right /= np.linalg.norm(right)
        self._wrist_rows = np.stack([right, _cross(forward, right), forward])  # tool → camera rows
        self._wrist_template = _Projector(self._wrist_rows, self._wrist_eye, w, h, config.hfov_deg)
        # Table grid lines (world, metres) and the unit circle used for cup rings.
        xs = np.arange(0.0, 0.75, 0.05)
        ys = np.arange(-0.45, 0.46, 0.05)
        self._grid_xs, self._grid_ys = xs, ys
        lines = [((x, ys[0], 0.0), (x, ys[-1], 0.0)) for x in xs]
        lines += [((xs[0], y, 0.0), (xs[-1], y, 0.0)) for y in ys]
        self._grid = np.array(lines, dtype=float)  # (L, 2, 3)
        self._body_bgr = dark(
            tuple(
                round(cup.opacity * c + (1.0 - cup.opacity) * t)
                for c, t in zip(cup.body_bgr, _TABLE_BGR, strict=True)
            )
        )
        ang = np.linspace(0.0, 2.0 * math.pi, 20, endpoint=False)
        self._circle = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        # Finger bodies (26 x 62 mm) and their gel pads (24 x 18 mm) as quads in the tool frame
        # (x across, y closing axis, z approach); each is pushed out by half the opening per frame.
        quads = []
        for x_half, z0, z1, y_off in ((0.013, -0.05, 0.012, 0.006), (0.012, -0.009, 0.009, 0.001)):
            for side in (1.0, -1.0):
                quads.append(
                    [
                        (-x_half, side * y_off, z0),
                        (x_half, side * y_off, z0),
                        (x_half, side * y_off, z1),
                        (-x_half, side * y_off, z1),
                    ]
                )
        self._finger_corners = np.array(quads, dtype=float).reshape(-1, 3)
        self._finger_side = np.repeat([1.0, -1.0, 1.0, -1.0], 4)

    def _dark(self, colour: tuple[int, ...]) -> tuple[int, int, int]:
        """A scene colour shifted down by the noise offset (see the noise bank in ``__init__``)."""
        out = tuple(int(c) - self._offset for c in colour)
        if min(out) < 0:
            raise ValueError(f"colour {colour} is darker than the noise offset {self._offset}")
        return out  # type: ignore[return-value]

    # --- projection -----------------------------------------------------------------------------

    def _projector(self, snap: WorldSnapshot) -> _Projector:
        if self._front is not None:
            return self._front
        r = np.asarray(snap.tcp_rotation, dtype=float).reshape(3, 3)
        tcp = np.asarray(snap.tcp_m, dtype=float)
        # The camera is fixed to the tool: its world pose is the tool pose times a constant mount.
        return self._wrist_template.moved(self._wrist_rows @ r.T, tcp + r @ self._wrist_eye)

    # --- static scene -----------------------------------------------------------------------------

    def _grid_near(self, centre: tuple[float, float], reach: float) -> np.ndarray:
        """Grid segments (L, 2, 3) clipped to a square of ±``reach`` around ``centre`` (what a camera
        close to the table can see; projecting the whole table costs more than drawing it)."""
        cx, cy = centre
        xs = self._grid_xs[np.abs(self._grid_xs - cx) < reach]
        ys = self._grid_ys[np.abs(self._grid_ys - cy) < reach]
        y0, y1 = max(cy - reach, self._grid_ys[0]), min(cy + reach, self._grid_ys[-1])
        x0, x1 = max(cx - reach, self._grid_xs[0]), min(cx + reach, self._grid_xs[-1])
        segments = np.zeros((len(xs) + len(ys), 2, 3))
        segments[: len(xs), 0, 0] = xs
        segments[: len(xs), 1, 0] = xs
        segments[: len(xs), 0, 1] = y0
        segments[: len(xs), 1, 1] = y1
        segments[len(xs) :, 0, 1] = ys
        segments[len(xs) :, 1, 1] = ys
        segments[len(xs) :, 0, 0] = x0
        segments[len(xs) :, 1, 0] = x1
        return segments

    def _draw_table(
        self,
        image: np.ndarray,
        proj: _Projector,
        place: tuple[float, float],
        near: tuple[float, float] | None = None,
    ) -> None:
        np.copyto(image, self._table_fill)
        grid = self._grid if near is None else self._grid_near(near, 0.25)
        ends, depth = proj.project(grid.reshape(-1, 3))
        visible = (depth[0::2] > 0.02) & (depth[1::2] > 0.02)
        if visible.any():
            # Both ends of every segment to fixed point at once (the same values as end by end).
            segments = _pts(ends).reshape(-1, 2, 2)[visible]
            cv2.polylines(image, list(segments), False, self._grid_bgr, 1, cv2.LINE_8, _SHIFT)
        uv, depth = proj.project(self._place_ring(place))
        if depth.min() > 0.02:
            cv2.polylines(image, [_pts(uv)], True, self._marker_bgr, 2, cv2.LINE_8, _SHIFT)

    def _place_ring(self, place: tuple[float, float]) -> np.ndarray:
        """World points (20, 3) of the place marker's ring (one place per episode: kept)."""
        cached = self._ring_cache
        if cached is None or cached[0] != place:
            ring = np.column_stack(
                [
                    place[0] + 0.045 * self._circle[:, 0],
                    place[1] + 0.045 * self._circle[:, 1],
                    np.zeros(len(self._circle)),
                ]
            )
            cached = self._ring_cache = (place, ring)
        return cached[1]

    def _static_front(self, place: tuple[float, float]) -> np.ndarray:
        if self._static is None or self._static_target != place:
            assert self._front is not None
            image = np.empty((self.config.height, self.config.width, 3), dtype=np.uint8)
            self._draw_table(image, self._front, place)
            base = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.123]])
            uv, depth = self._front.project(base)
            radius = max(2, int(0.05 * self._front.f / max(depth[0], 0.05)))
            c = tuple(int(v) for v in uv[0])
            cv2.circle(image, c, radius, self._base_bgr, -1, cv2.LINE_AA)
            self._static = image
            self._static_target = place
        return self._static

    # --- dynamic parts ----------------------------------------------------------------------------

    def _draw_arm(self, image: np.ndarray, proj: _Projector, snap: WorldSnapshot) -> None:
        points = joint_positions(snap.joints_rad)
        uv, depth_arr = proj.project(points)
        pix = [tuple(p) for p in _pts(uv).tolist()]
        depth = depth_arr.tolist()
        f = proj.f
        for i in range(len(points) - 2):  # links up to the flange; the gripper is drawn separately
            if depth[i] > 0.03 and depth[i + 1] > 0.03:
                thick = int(max(2, min(40, 0.045 * f / max(0.5 * (depth[i] + depth[i + 1]), 0.05))))
                cv2.line(image, pix[i], pix[i + 1], self._link_bgr, thick, cv2.LINE_8, _SHIFT)
        for i in range(1, len(points) - 1):
            if depth[i] > 0.03:
                radius = int(max(2, min(30, 0.03 * f / depth[i]))) << _SHIFT
                cv2.circle(image, pix[i], radius, self._joint_bgr, -1, cv2.LINE_8, _SHIFT)

    def _draw_fingers(self, image: np.ndarray, proj: _Projector, snap: WorldSnapshot) -> None:
        r = np.asarray(snap.tcp_rotation, dtype=float).reshape(3, 3)
        tool = self._finger_corners.copy()
        tool[:, 1] += self._finger_side * (0.5e-3 * snap.opening_mm)
        corners = np.asarray(snap.tcp_m, dtype=float) + tool @ r.T
        uv, depth = proj.project(corners)
        pix = _pts(uv).reshape(4, 4, 2)
        ok = (depth > 0.01).reshape(4, 4).all(axis=1).tolist()
        for quad in range(4):
            if ok[quad]:
                colour = self._finger_bgr if quad < 2 else self._pad_bgr
                cv2.fillConvexPoly(image, pix[quad], colour, cv2.LINE_8, _SHIFT)

    def _cup_rings(self, snap: WorldSnapshot, heights: tuple[float, ...]) -> np.ndarray:
        """World points (len(heights), 20, 3) of rings around the cup axis at the given heights; near
        the grasp line the rings are pinched along the closing axis by the squeeze."""
        cup = snap.cup_geometry
        b = np.asarray(snap.cup_bottom_m, dtype=float)
        u = np.asarray(snap.cup_axis, dtype=float)
        r = np.asarray(snap.tcp_rotation, dtype=float).reshape(3, 3)
        grasped = snap.cup_mode is CupMode.GRASPED
        close_axis = r[:, 1] if grasped else np.array([0.0, 1.0, 0.0])
        a1 = close_axis - u * float(close_axis @ u)
        if float(a1 @ a1) < 1e-12:
            a1 = np.array([1.0, 0.0, 0.0]) - u * u[0]
        a1 /= math.sqrt(float(a1 @ a1))
        a2 = _cross(u, a1)
        hs = np.asarray(heights, dtype=float)
        radius = 0.5 * (
            cup.bottom_diameter_m
            + (cup.top_diameter_m - cup.bottom_diameter_m) * np.clip(hs, 0.0, cup.height_m) / cup.height_m
        )
        pinch = np.ones_like(hs)
        if grasped:
            tcp = np.asarray(snap.tcp_m, dtype=float)
            grasp_h = float((tcp - b) @ u)
            squeeze = max(0.0, cup.diameter_at(grasp_h) - 1e-3 * snap.opening_mm)
            if squeeze > 0.0:
                # The ovalization spreads over roughly one radius above and below the grasp line.
                spread = np.exp(-(((hs - grasp_h) / np.maximum(radius, 1e-3)) ** 2))
                pinch = 1.0 - 0.5 * squeeze * spread / np.maximum(radius, 1e-3)
        c1 = (radius * pinch)[:, None] * self._circle[None, :, 0]
        c2 = (radius * (2.0 - pinch))[:, None] * self._circle[None, :, 1]
        centres = b[None, :] + hs[:, None] * u[None, :]
        return centres[:, None, :] + c1[:, :, None] * a1 + c2[:, :, None] * a2

    def _draw_cup(self, image: np.ndarray, proj: _Projector, snap: WorldSnapshot) -> None:
        # A static camera sees a cup that is not held in the same place frame after frame (it stands
        # on the table for the first third of an episode): reuse its projected outline.
        key = None
        if self._front is not None and snap.cup_mode is not CupMode.GRASPED:
            key = (snap.cup_bottom_m, snap.cup_axis, snap.cup_mode, snap.irreversible, snap.cup_geometry)
            if self._cup_cache is not None and self._cup_cache[0] == key:
                self._paint_cup(image, self._cup_cache[1], snap.irreversible)
                return
        pix = self._cup_pixels(proj, snap)
        if pix is None:
            return
        if key is not None:
            self._cup_cache = (key, pix)
        self._paint_cup(image, pix, snap.irreversible)

    def _cup_pixels(self, proj: _Projector, snap: WorldSnapshot) -> np.ndarray | None:
        """Fixed-point pixels (rings, 20, 2) of the cup's outline rings, or None when behind the camera."""
        cup = snap.cup_geometry
        tcp = np.asarray(snap.tcp_m, dtype=float)
        b = np.asarray(snap.cup_bottom_m, dtype=float)
        u = np.asarray(snap.cup_axis, dtype=float)
        grasp_h = float((tcp - b) @ u) if snap.cup_mode is CupMode.GRASPED else 0.5 * cup.height_m
        grasp_h = min(max(grasp_h, 0.005), cup.height_m - 0.005)
        heights = [0.0, 0.5 * grasp_h, grasp_h, 0.5 * (grasp_h + cup.height_m), cup.height_m]
        if self._band_bgr is not None:
            heights += [0.45 * cup.height_m, 0.7 * cup.height_m]
        rings = self._cup_rings(snap, tuple(heights))
        n = self._circle.shape[0]
        uv, depth = proj.project(rings.reshape(-1, 3))
        if depth.min() <= 0.02:
            return None
        return _pts(uv).reshape(len(heights), n, 2)

    def _paint_cup(self, image: np.ndarray, pix: np.ndarray, irreversible: bool) -> None:
        # Translucency as a fixed blend with the table colour: a per-pixel alpha blend of the cup's
        # region would cost more than the rest of the frame, and the faint edge is what matters.
        cv2.fillConvexPoly(image, cv2.convexHull(pix[:5].reshape(-1, 2)), self._body_bgr, cv2.LINE_8, _SHIFT)
        if self._band_bgr is not None:
            band = cv2.convexHull(pix[5:].reshape(-1, 2))
            cv2.fillConvexPoly(image, band, self._band_bgr, cv2.LINE_8, _SHIFT)
        cv2.polylines(image, [pix[4]], True, self._rim_bgr, 2, cv2.LINE_8, _SHIFT)
        if irreversible:
            crease = pix[2][: pix.shape[1] // 2]
            cv2.polylines(image, [crease], False, self._crease_bgr, 2, cv2.LINE_AA, _SHIFT)

    def _draw_stick(self, image: np.ndarray, proj: _Projector, snap: WorldSnapshot) -> None:
        push = snap.disturbance
        if push is None:
            return
        f = np.asarray(push.force_n, dtype=float)
        n = float(np.linalg.norm(f))
        if n <= 0.0:
            return
        tip = np.asarray(push.point_m, dtype=float)
        tail = tip - 0.18 * f / n + np.array([0.0, 0.0, 0.08])
        uv, depth = proj.project(np.stack([tip, tail]))
        if depth.min() > 0.02:
            p = _pts(uv)
            cv2.line(image, tuple(p[0]), tuple(p[1]), self._stick_bgr, 5, cv2.LINE_AA, _SHIFT)

    def render(self, snap: WorldSnapshot, frame_seed: int, out: np.ndarray | None = None) -> np.ndarray:
        """One noisy BGR frame of ``snap``; ``frame_seed`` picks the noise window (reproducible). Drawn
        into ``out`` (HxWx3 uint8) when given."""
        proj = self._projector(snap)
        shape = (self.config.height, self.config.width, 3)
        image = np.empty(shape, dtype=np.uint8) if out is None else out
        if self._front is not None:
            np.copyto(image, self._static_front(snap.place_target_m))
        else:
            self._draw_table(image, proj, snap.place_target_m, near=(snap.tcp_m[0], snap.tcp_m[1]))
        # Painter's order: the cup and the arm are ordered by their depth from the camera.
        depths = proj.cam(np.array([snap.cup_bottom_m, snap.tcp_m]))[:, 2]
        if depths[0] >= depths[1]:
            self._draw_cup(image, proj, snap)
            self._draw_arm(image, proj, snap)
            self._draw_fingers(image, proj, snap)
        else:
            self._draw_arm(image, proj, snap)
            self._draw_fingers(image, proj, snap)
            self._draw_cup(image, proj, snap)
        self._draw_stick(image, proj, snap)
        # Window choice from a multiplicative hash of the frame seed: reproducible, no RNG object. The
        # add also lifts the darkened scene back by the offset (noise-free when sigma is 0).
        mixed = (frame_seed * 2654435761 + 0x9E3779B9) & 0xFFFFFFFF
        k = mixed % _NOISE_BANK
        dy = (mixed >> 8) % (_NOISE_PAD + 1)
        if self._offset > 0:
            cv2.add(image, self._noise[k, dy : dy + self.config.height], dst=image)
        return image
