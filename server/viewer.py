"""The console's 3D view: a viser server on 127.0.0.1 showing the simulated arm, gripper, cup and target.

viser is not an ASGI app (it runs its own websockets server, HTTP page included, in a thread with its
own event loop), so it listens on a side port and the console embeds it in an ``<iframe>``. viser
has no authentication at all, so it is bound to the loopback address only, whatever ``--host`` is.

``Viewer3D`` polls a *state source* (``runtime_source(runtime)``: ``StationRuntime.arm_pose()``, a
lock-free read of the world's latest snapshot) from its own thread at ``rate_hz`` and moves a scene
of primitives: table, grid and place target; arm links as boxes between the forward-kinematics link
origins with spheres at the joints; a gripper (palm and two fingers at the current opening) at the
TCP; the cup as a frustum mesh standing on its bottom centre along its axis (so a tipped cup lies
down), swapped for a pinched mesh and coloured when the sim reports a visible dent. The control
loop never waits on it; a failing read is counted and the next period tries again.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.config_loader import require
from controller.sim.kinematics import TCP_OFFSET_M, joint_positions, tcp_pose

log = logging.getLogger("reflex_station.viewer")

LOOPBACK_HOST = "127.0.0.1"
"""The only address the viewer binds: viser has no authentication."""

N_LINKS = 6
"""Boxes base→o1, o1→o2, …, o5→o6 (the flange); o6→TCP is drawn as the gripper."""

CUP_SEGMENTS = 32
CUP_RINGS = 9
DENT_DEPTH = 0.3
"""Pinched mesh: the wall moves in by this fraction of its radius at pad height along the squeeze axis."""

COLORS: dict[str, tuple[int, int, int]] = {
    "table": (196, 170, 130),
    "link": (70, 90, 120),
    "joint": (230, 230, 235),
    "gripper": (40, 40, 45),
    "finger": (90, 200, 255),
    "cup": (235, 235, 240),
    "cup_dented": (255, 120, 40),
    "target": (40, 190, 90),
}


@dataclass(frozen=True, slots=True)
class ViewerConfig:
    """``port``: TCP port on 127.0.0.1 (0 disables the view; viser moves to the next free port when
    it is taken, and ``Viewer3D.port`` says which one it got); ``rate_hz``: scene update rate."""

    port: int = 0
    rate_hz: float = 15.0

    def validate(self) -> None:
        require(0 <= self.port <= 65535, "port", "must be 0 (disabled) or 1..65535")
        require(1.0 <= self.rate_hz <= 60.0, "rate_hz", "must be 1..60 Hz (viser batches at 60 Hz)")

    @property
    def enabled(self) -> bool:
        return self.port != 0


@dataclass(frozen=True, slots=True)
class SceneState:
    """What the 3D view draws (base frame, metres; the table top is z = 0)."""

    joints_rad: tuple[float, ...]
    opening_mm: float
    cup_bottom_m: tuple[float, float, float]
    cup_axis: tuple[float, float, float]
    cup_mode: str
    cup_height_m: float
    cup_top_diameter_m: float
    cup_bottom_diameter_m: float
    place_target_m: tuple[float, float]
    dent_visible: bool = False

    @classmethod
    def from_pose(cls, pose: Mapping[str, Any]) -> SceneState:
        """From ``StationRuntime.arm_pose()``; ``dent_visible`` is read when the pose carries it."""
        cup = pose["cup"]
        return cls(
            joints_rad=tuple(float(q) for q in pose["joints_rad"]),
            opening_mm=float(pose["opening_mm"]),
            cup_bottom_m=_vec3(pose["cup_bottom_m"]),
            cup_axis=_vec3(pose["cup_axis"]),
            cup_mode=str(pose["cup_mode"]),
            cup_height_m=float(cup["height_m"]),
            cup_top_diameter_m=float(cup["top_diameter_m"]),
            cup_bottom_diameter_m=float(cup["bottom_diameter_m"]),
            place_target_m=(float(pose["place_target_m"][0]), float(pose["place_target_m"][1])),
            dent_visible=bool(pose.get("dent_visible", False)),
        )


StateSource = Callable[[], SceneState | None]
"""Returns the latest state, or None while there is nothing to show (the station is not running)."""


def runtime_source(runtime: Any) -> StateSource:
    """State source reading ``runtime.arm_pose()`` (None while the runtime has no scene)."""
    from server.runtime import RuntimeConflict

    def read() -> SceneState | None:
        try:
            pose = runtime.arm_pose()
        except RuntimeConflict:
            return None
        if pose.get("cup") is None:  # every device real: no simulated scene to draw
            return None
        return SceneState.from_pose(pose)

    return read


def _vec3(v: Any) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return None if n < 1e-9 else v / n


def frame_with_z(z_axis: np.ndarray, y_hint: np.ndarray | None = None) -> np.ndarray:
    """Rotation (columns = axes) whose z is ``z_axis``; y as close to ``y_hint`` as orthogonality allows."""
    z = _unit(np.asarray(z_axis, dtype=float))
    if z is None:
        return np.eye(3)
    candidates = [] if y_hint is None else [np.asarray(y_hint, dtype=float)]
    candidates += [np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])]
    for hint in candidates:
        perp = hint - z * float(hint @ z)
        if float(np.linalg.norm(perp)) > 0.05 * float(np.linalg.norm(hint)):  # not (nearly) parallel
            y = perp / float(np.linalg.norm(perp))
            return np.column_stack([np.cross(y, z), y, z])
    raise AssertionError("unreachable: the two fallback hints cannot both be parallel to z")


def wxyz(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method, numerically safe)."""
    r = np.asarray(rotation, dtype=float)
    tr = float(np.trace(r))
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def cup_mesh(
    height_m: float, top_diameter_m: float, bottom_diameter_m: float, dent: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Open-topped frustum along +z from its bottom centre: (vertices (N, 3) float32, faces (M, 3) uint32).

    ``dent`` > 0 pinches the wall along the local y axis (the squeeze axis) by that fraction of the
    radius, most at 55 % of the height where the pads hold the cup.
    """
    angles = np.linspace(0.0, 2.0 * math.pi, CUP_SEGMENTS, endpoint=False)
    zs = np.linspace(0.0, height_m, CUP_RINGS)
    verts: list[np.ndarray] = []
    for z in zs:
        radius = 0.5 * (bottom_diameter_m + (top_diameter_m - bottom_diameter_m) * z / height_m)
        pinch = 1.0 - dent * math.exp(-((((z / height_m) - 0.55) / 0.25) ** 2))
        ring = np.column_stack(
            [radius * np.cos(angles), pinch * radius * np.sin(angles), np.full(CUP_SEGMENTS, z)]
        )
        verts.append(ring)
    verts.append(np.zeros((1, 3)))  # bottom centre
    vertices = np.vstack(verts).astype(np.float32)
    faces: list[tuple[int, int, int]] = []
    for ring in range(CUP_RINGS - 1):
        for k in range(CUP_SEGMENTS):
            a, b = ring * CUP_SEGMENTS + k, ring * CUP_SEGMENTS + (k + 1) % CUP_SEGMENTS
            faces += [(a, b, b + CUP_SEGMENTS), (a, b + CUP_SEGMENTS, a + CUP_SEGMENTS)]
    centre = len(vertices) - 1
    faces += [(centre, (k + 1) % CUP_SEGMENTS, k) for k in range(CUP_SEGMENTS)]
    return vertices, np.asarray(faces, dtype=np.uint32)


@dataclass(frozen=True, slots=True)
class ArmGeometry:
    """Where the arm's parts go for one joint vector (base frame)."""

    points_m: np.ndarray
    """(8, 3): base, link origins 1..6, TCP."""
    tcp_m: np.ndarray
    tcp_rotation: np.ndarray
    """Columns: x, y (closing axis), z (approach)."""

    @classmethod
    def of(cls, joints_rad: tuple[float, ...]) -> ArmGeometry:
        pose = tcp_pose(joints_rad)
        return cls(joint_positions(joints_rad), pose.position_m, pose.rotation)


class Viewer3D:
    """A viser server on 127.0.0.1 drawing ``source()`` at ``config.rate_hz`` from a background thread.

    ``start()`` binds the port and returns it; ``stop()`` ends the thread and closes the server (the
    port is free afterwards). ``update_once()`` pulls one state and applies it (the thread's body).
    """

    def __init__(self, source: StateSource, config: ViewerConfig | None = None) -> None:
        self.config = config or ViewerConfig()
        self.config.validate()
        self._source = source
        self._server: Any = None
        self._nodes: dict[str, Any] = {}
        self._cup_key: tuple[float, float, float] | None = None
        self._last: SceneState | None = None
        self._thread: threading.Thread | None = None
        self._halt = threading.Event()
        self._scene_lock = threading.Lock()
        self.updates = 0
        """States applied to the scene (unchanged states are skipped)."""
        self.read_errors = 0
        self.last_error: str | None = None
        self.start_error: str | None = None

    # --- lifecycle ------------------------------------------------------------------------------------

    @property
    def running(self) -> bool:
        return self._server is not None

    @property
    def port(self) -> int | None:
        return None if self._server is None else int(self._server.get_port())

    @property
    def url(self) -> str | None:
        port = self.port
        return None if port is None else f"http://{LOOPBACK_HOST}:{port}/"

    def start(self) -> int:
        """Start the server and the update thread; returns the bound port. Raises when disabled or
        when viser cannot start (``start_error`` keeps the reason)."""
        if not self.config.enabled:
            raise RuntimeError("the 3D view is disabled (port 0)")
        if self._server is not None:
            return int(self._server.get_port())
        try:
            import viser

            self._server = viser.ViserServer(
                host=LOOPBACK_HOST, port=self.config.port, label="Reflex Station 3D", verbose=False
            )
        except Exception as exc:  # ImportError or a bind failure: the console says why
            self.start_error = f"{type(exc).__name__}: {exc}"
            raise
        port = int(self._server.get_port())
        if port != self.config.port:
            log.warning("3D view: port %d was taken, serving on %d", self.config.port, port)
        self._build_static_scene()
        self._halt.clear()
        self._thread = threading.Thread(target=self._main, name="viewer-3d", daemon=True)
        self._thread.start()
        return port

    def stop(self) -> None:
        self._halt.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        server, self._server = self._server, None
        if server is not None:
            server.stop()
        self._nodes.clear()
        self._cup_key = None
        self._last = None

    def info(self) -> dict[str, Any]:
        """For ``GET /api/viewer``: whether the view is served, and where."""
        return {
            "enabled": self.config.enabled,
            "running": self.running,
            "host": LOOPBACK_HOST,
            "port": self.port,
            "url": self.url,
            "error": self.start_error,
            "updates": self.updates,
            "read_errors": self.read_errors,
        }

    def node(self, name: str) -> Any:
        """The viser handle of scene node ``name`` (e.g. ``/arm/link2``, ``/cup``); KeyError if absent."""
        return self._nodes[name]

    @property
    def node_names(self) -> list[str]:
        return sorted(self._nodes)

    # --- updates --------------------------------------------------------------------------------------

    def _main(self) -> None:
        period_s = 1.0 / self.config.rate_hz
        while not self._halt.is_set():
            self.update_once()
            self._halt.wait(period_s)

    def update_once(self) -> bool:
        """Read the source once and move the scene; False when nothing changed, nothing is running,
        or the read failed (counted in ``read_errors``)."""
        try:
            state = self._source()
        except Exception as exc:  # a display must not die of one bad read
            self.read_errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        with self._scene_lock:
            if self._server is None or state is None or state == self._last:
                return False
            self._apply(state)
            self._last = state
            self.updates += 1
            return True

    def _build_static_scene(self) -> None:
        # No GUI controls here, so fold viser's panel away; dark like the console around it; look at
        # the workspace from front-left.
        self._server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False)
        self._server.gui.main_panel.minimize()
        self._server.initial_camera.position = (0.95, -0.75, 0.6)
        self._server.initial_camera.look_at = (0.25, 0.0, 0.1)
        scene = self._server.scene
        scene.set_up_direction("+z")
        n = self._nodes
        n["/table"] = scene.add_box(
            "/table", color=COLORS["table"], dimensions=(0.9, 0.8, 0.02), position=(0.3, 0.0, -0.0101)
        )
        n["/grid"] = scene.add_grid(
            "/grid", width=0.9, height=0.8, cell_size=0.05, section_size=0.1, position=(0.3, 0.0, 0.0005)
        )
        n["/base"] = scene.add_box(
            "/base", color=COLORS["link"], dimensions=(0.09, 0.09, 0.04), position=(0.0, 0.0, 0.02)
        )
        for i in range(N_LINKS):
            n[f"/arm/link{i}"] = scene.add_box(
                f"/arm/link{i}", color=COLORS["link"], dimensions=(0.045, 0.045, 0.01), visible=False
            )
        for i in range(1, N_LINKS + 1):
            n[f"/arm/joint{i}"] = scene.add_icosphere(
                f"/arm/joint{i}", radius=0.03, color=COLORS["joint"], subdivisions=2
            )
        # Gripper in the TCP frame: z = approach (flange → tips), y = closing axis.
        n["/gripper"] = scene.add_frame("/gripper", show_axes=False)
        n["/gripper/palm"] = scene.add_box(
            "/gripper/palm",
            color=COLORS["gripper"],
            dimensions=(0.04, 0.11, 0.05),
            position=(0.0, 0.0, -TCP_OFFSET_M + 0.045),
        )
        for side in ("left", "right"):
            n[f"/gripper/finger_{side}"] = scene.add_box(
                f"/gripper/finger_{side}", color=COLORS["finger"], dimensions=(0.018, 0.008, 0.06)
            )
        n["/target"] = scene.add_icosphere(
            "/target", radius=0.035, color=COLORS["target"], opacity=0.6, scale=(1.0, 1.0, 0.04)
        )
        n["/cup"] = scene.add_frame("/cup", show_axes=False)
        n["/cup/label"] = scene.add_label("/cup/label", "", position=(0.0, 0.0, 0.12))

    def _cup_meshes(self, state: SceneState) -> None:
        key = (state.cup_height_m, state.cup_top_diameter_m, state.cup_bottom_diameter_m)
        if key == self._cup_key:
            return
        scene = self._server.scene
        for name, dent, color in (("/cup/body", 0.0, "cup"), ("/cup/dented", DENT_DEPTH, "cup_dented")):
            if name in self._nodes:
                self._nodes.pop(name).remove()
            vertices, faces = cup_mesh(*key, dent=dent)
            self._nodes[name] = scene.add_mesh_simple(
                name, vertices, faces, color=COLORS[color], side="double", visible=False
            )
        self._nodes["/cup/label"].position = (0.0, 0.0, state.cup_height_m + 0.03)
        self._cup_key = key

    def _apply(self, state: SceneState) -> None:
        n = self._nodes
        arm = ArmGeometry.of(state.joints_rad)
        for i in range(N_LINKS):
            a, b = arm.points_m[i], arm.points_m[i + 1]
            length = float(np.linalg.norm(b - a))
            link = n[f"/arm/link{i}"]
            if length < 1e-3:  # o1 and o2 coincide on the Piper
                link.visible = False
                continue
            dims = (0.045, 0.045, length)
            if link.dimensions != dims:
                link.dimensions = dims
            link.position = tuple(0.5 * (a + b))
            link.wxyz = wxyz(frame_with_z(b - a))
            link.visible = True
        for i in range(1, N_LINKS + 1):
            n[f"/arm/joint{i}"].position = tuple(arm.points_m[i])
        n["/gripper"].position = tuple(arm.tcp_m)
        n["/gripper"].wxyz = wxyz(arm.tcp_rotation)
        half_gap_m = 0.5 * max(0.0, state.opening_mm) / 1000.0
        n["/gripper/finger_left"].position = (0.0, half_gap_m + 0.004, -0.005)
        n["/gripper/finger_right"].position = (0.0, -half_gap_m - 0.004, -0.005)

        self._cup_meshes(state)
        # Cup frame: z along the cup axis, y as close to the closing axis as possible, so the
        # pinched mesh dents where the pads press.
        n["/cup"].position = state.cup_bottom_m
        n["/cup"].wxyz = wxyz(frame_with_z(np.asarray(state.cup_axis), arm.tcp_rotation[:, 1]))
        n["/cup/body"].visible = not state.dent_visible
        n["/cup/dented"].visible = state.dent_visible
        label = state.cup_mode.replace("_", " ") + (" · dented" if state.dent_visible else "")
        if n["/cup/label"].text != label:
            n["/cup/label"].text = label
        n["/target"].position = (state.place_target_m[0], state.place_target_m[1], 0.001)
