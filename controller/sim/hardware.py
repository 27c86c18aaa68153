"""The simulated sensors' fixed properties (``StationHardware``), shared by every episode of a session.

Its own module so that the render process (``controller.sim.render_process``) builds one without
importing the station that drives it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from controller.config_loader import validate_tree
from controller.sim.cameras import SceneRenderer
from controller.sim.cup import CUPS, CupModel
from controller.sim.devices import CachedGelRenderer
from controller.station_config import StationConfig
from controller.tactile import SensorCalibration

STREAMS = ("front_camera", "wrist_camera", "tactile_left", "tactile_right")
"""The simulated station's image streams, by device name."""
StreamRenderer = Callable[..., np.ndarray]
"""``render(payload, seq, out=None) -> image`` of one stream."""
STREAM_TAGS = {"front_camera": 11, "wrist_camera": 12, "tactile_left": 21, "tactile_right": 22}


class StationHardware:
    """The simulated sensors' fixed properties, shared by every episode of a session.

    The renderers (gel texture, camera noise banks) and — once made — the tactile calibration belong
    to the physical sensors, not to an episode: building them costs more than a second, and one
    calibration is valid for every episode on the same sensors (as on the real station, which
    calibrates once at start-up). Everything here is deterministic given the station config and its
    ``sim.seed``; sharing it never changes an episode's frames (tested).
    """

    def __init__(self, config: StationConfig | None = None) -> None:
        self.config = config or StationConfig()
        validate_tree(self.config)
        sim = self.config.sim
        self.seed = sim.seed
        self.tactile_left = CachedGelRenderer(sim.tactile_left.renderer, seed=self.seed * 7 + 21)
        self.tactile_right = CachedGelRenderer(sim.tactile_right.renderer, seed=self.seed * 7 + 22)
        self._scenes: dict[tuple[str, str], SceneRenderer] = {}
        self.calibration: tuple[SensorCalibration, SensorCalibration] | None = None
        """(left, right) tactile calibration, set by the first episode that calibrates."""

    def stream_renderer(self, stream: str, cup: CupModel) -> StreamRenderer:
        """``render(payload, seq, out=None)`` of image stream ``stream`` (``STREAMS``) in scenes with
        ``cup``: a pure function of the payload (world snapshot or contact state), the frame's
        ``seq``, the station config and the cup, so any process that holds the same config renders
        the same frame (``controller.sim.render_process``); ``out`` is a buffer to draw into."""
        tag = STREAM_TAGS[stream]
        stream_seed = self.seed * 1000003 + tag
        if stream in ("front_camera", "wrist_camera"):
            mount = "front" if stream == "front_camera" else "wrist"
            # The scene renderer is built on the first frame: a station whose images are drawn in a
            # render process never builds its own (about half a second per camera).
            return lambda snap, seq, out=None: self.scene(mount, cup).render(
                snap, stream_seed + seq * 7919, out
            )
        gel = self.tactile_left if stream == "tactile_left" else self.tactile_right
        return lambda state, seq, out=None: gel.render(state, stream_seed + seq * 7919, out)

    def scene(self, mount: str, cup: CupModel) -> SceneRenderer:
        """The RGB renderer of ``mount`` ("front" or "wrist") for scenes with ``cup``."""
        key = (mount, cup.name)
        renderer = self._scenes.get(key)
        if renderer is None:
            # Keyed by the cup type: the renderer takes the type's look from it and each frame's
            # shape from the snapshot (this episode's cup), so a renderer shared by a session's
            # episodes does not depend on which episode built it.
            cup = CUPS.get(cup.name, cup)
            sim = self.config.sim
            cfg = sim.front_camera if mount == "front" else sim.wrist_camera
            renderer = SceneRenderer(cfg, mount, cup, seed=self.seed * 131 + (11 if mount == "front" else 12))
            self._scenes[key] = renderer
        return renderer
