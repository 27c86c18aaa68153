"""Feature specs (the ``features`` dict of a LeRobot v3.0 ``info.json``) and per-frame validation.

A dataset is described by an ordered ``dict[str, FeatureSpec]``; the writer is generic over it.
``station_features`` is the Reflex Station schema. Policy-facing names follow lerobot's conventions:
``observation.state``, ``action`` and ``observation.images.*`` become policy inputs/outputs in
lerobot-train, while every auxiliary channel (leader command, tactile metrics, reflex state, camera
timing) lives under a prefix lerobot does not treat as a policy input (``leader.``, ``tactile.``,
``reflex.``, ``camera.``, ``host.``) — any ``observation.*`` key would be fed to and normalised by the
policy, and the paper's policies are tactile-free and must never see the leader's command.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from storage.errors import FeatureMismatchError, FrameError

VIDEO = "video"
NUMERIC_DTYPES = ("float32", "float64", "int32", "int64", "bool")

# Appended to every dataset by lerobot's ``create()``; the writer fills them, the caller must not.
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
IMAGE_NAMES = ["height", "width", "channels"]
_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass(frozen=True, slots=True)
class FeatureSpec:
    """One user feature. ``dtype`` is a numpy dtype name or ``"video"`` (uint8 HxWx3 RGB frames).

    For video features ``seq_key`` / ``time_key`` optionally name the int64 / float64 features that
    carry the camera's own sequence number and host timestamp per frame, so the writer can report
    dropped and repeated camera frames per episode.
    """

    dtype: str
    shape: tuple[int, ...]
    names: tuple[str, ...] | None = None
    seq_key: str | None = None
    time_key: str | None = None

    @property
    def is_video(self) -> bool:
        return self.dtype == VIDEO

    def to_info(self, video_info: Mapping[str, Any] | None = None) -> dict[str, Any]:
        # Policies turn HWC into CHW only when names[2] is "channels" (lerobot dataset_to_policy_features).
        names = list(IMAGE_NAMES) if self.is_video else (list(self.names) if self.names is not None else None)
        entry: dict[str, Any] = {"dtype": self.dtype, "shape": list(self.shape), "names": names}
        if self.is_video and video_info is not None:
            entry["info"] = dict(video_info)
        return entry


def validate_specs(features: Mapping[str, FeatureSpec]) -> None:
    """Reject names and shapes lerobot cannot load (raises ``FeatureMismatchError``)."""
    if not features:
        raise FeatureMismatchError("a dataset needs at least one feature")
    for key, spec in features.items():
        if not _NAME_RE.match(key):
            raise FeatureMismatchError(f"feature name {key!r} must use only letters, digits, '_', '.', '-'")
        if key in DEFAULT_FEATURES or key == "task":
            raise FeatureMismatchError(f"feature {key!r} is reserved (the writer fills it)")
        if spec.is_video:
            if len(spec.shape) != 3 or spec.shape[2] != 3 or min(spec.shape) <= 0:
                raise FeatureMismatchError(f"video feature {key!r} needs shape (H, W, 3), got {spec.shape}")
            if spec.shape[0] % 2 or spec.shape[1] % 2:
                raise FeatureMismatchError(f"video feature {key!r} needs even H and W for yuv420p")
            for ref, want in ((spec.seq_key, "int64"), (spec.time_key, "float64")):
                if ref is not None and (ref not in features or features[ref].dtype != want
                                        or features[ref].shape != (1,)):
                    raise FeatureMismatchError(
                        f"{key!r} refers to {ref!r}, which must be a {want} (1,) feature")
        else:
            if spec.dtype not in NUMERIC_DTYPES:
                raise FeatureMismatchError(f"feature {key!r}: dtype {spec.dtype!r} not in {NUMERIC_DTYPES}")
            if len(spec.shape) != 1 or spec.shape[0] <= 0:
                raise FeatureMismatchError(
                    f"feature {key!r}: only 1-D shapes are supported, got {spec.shape}")
            if "image" in key:
                # lerobot validates every stats entry whose key contains "image" as a (3,1,1) camera.
                raise FeatureMismatchError(f"non-video feature {key!r} must not contain 'image' in its name")
        if spec.names is not None and spec.shape and len(spec.names) != spec.shape[-1] and not spec.is_video:
            raise FeatureMismatchError(f"feature {key!r}: {len(spec.names)} names for shape {spec.shape}")


def info_features(features: Mapping[str, FeatureSpec],
                  video_info: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The ``features`` entry of info.json: user features in order, then lerobot's five defaults."""
    out = {k: s.to_info((video_info or {}).get(k)) for k, s in features.items()}
    out.update({k: dict(v) for k, v in DEFAULT_FEATURES.items()})
    return out


def specs_from_info(info_feats: Mapping[str, Any],
                    camera_timing: Mapping[str, Mapping[str, str]] | None = None) -> dict[str, FeatureSpec]:
    """User feature specs back from an info.json ``features`` dict (defaults dropped)."""
    specs: dict[str, FeatureSpec] = {}
    for key, ft in info_feats.items():
        if key in DEFAULT_FEATURES:
            continue
        dtype = ft.get("dtype")
        names = ft.get("names")
        timing = (camera_timing or {}).get(key, {})
        specs[key] = FeatureSpec(
            dtype=dtype,
            shape=tuple(int(x) for x in ft.get("shape", ())),
            names=tuple(names) if isinstance(names, list) and dtype != VIDEO else None,
            seq_key=timing.get("seq_key"),
            time_key=timing.get("time_key"),
        )
    return specs


def same_schema(a: Mapping[str, FeatureSpec], b: Mapping[str, FeatureSpec]) -> str | None:
    """None when ``a`` and ``b`` describe the same data, else the first difference in words."""
    if list(a) != list(b):
        return f"feature keys differ: {sorted(set(a) ^ set(b)) or 'same keys, different order'}"
    for key in a:
        x, y = a[key], b[key]
        if (x.dtype, x.shape) != (y.dtype, y.shape):
            return f"{key}: {x.dtype}{list(x.shape)} vs {y.dtype}{list(y.shape)}"
        if not x.is_video and x.names != y.names:
            return f"{key}: names {x.names} vs {y.names}"
    return None


# --- frame validation --------------------------------------------------------------------------------

_PY_KIND = {"float32": (float, int), "float64": (float, int), "int32": (int,), "int64": (int,),
            "bool": (bool,)}


def check_value(key: str, spec: FeatureSpec, value: Any) -> np.ndarray:
    """Return ``value`` as an array of exactly ``spec``'s dtype and shape, or raise ``FrameError``.

    Arrays must already have the exact dtype (no silent float64→float32 narrowing). ``(1,)`` features
    also take a 0-d array / numpy scalar of that dtype, or a Python scalar of the matching kind.
    """
    if isinstance(value, np.ndarray | np.generic):
        arr = np.asarray(value)
        if arr.dtype != np.dtype(spec.dtype):
            raise FrameError(f"feature {key!r}: dtype {arr.dtype} but the dataset stores {spec.dtype}")
        if arr.shape == spec.shape:
            return arr
        if arr.shape == () and spec.shape == (1,):
            return arr.reshape(1)
        raise FrameError(f"feature {key!r}: shape {arr.shape} but the dataset stores {spec.shape}")
    if spec.shape == (1,) and isinstance(value, _PY_KIND[spec.dtype]) and not (
        isinstance(value, bool) and spec.dtype != "bool"
    ):
        return np.array([value], dtype=spec.dtype)
    raise FrameError(f"feature {key!r}: expected a numpy {spec.dtype} array of shape {spec.shape}, "
                     f"got {type(value).__name__}")


def check_image(key: str, spec: FeatureSpec, image: Any) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise FrameError(f"video feature {key!r}: expected a uint8 HxWx3 array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise FrameError(f"video feature {key!r}: dtype {image.dtype}, expected uint8")
    if image.shape != spec.shape:
        raise FrameError(f"video feature {key!r}: shape {image.shape}, expected {spec.shape}")
    return image


# --- the Reflex Station schema -----------------------------------------------------------------------

JOINT_NAMES = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper_mm")
LEADER_NAMES = ("shoulder_pan_deg", "shoulder_lift_deg", "elbow_flex_deg", "wrist_flex_deg",
                "wrist_roll_deg", "gripper_mm")
TACTILE_SCALARS = (
    "fn_left", "fn_right", "fn_min",
    "shear_x_left_px", "shear_y_left_px", "shear_x_right_px", "shear_y_right_px",
    "cop_x_left", "cop_y_left", "cop_x_right", "cop_y_right",
    "contact_area_left", "contact_area_right",
)
CAMERAS = ("front", "wrist")
TACTILE_CAMERAS = ("tactile_left", "tactile_right")
REFLEX_STATE_KEY = "reflex.state"
SLIP_KEY = "tactile.slip"
HOST_TIME_KEY = "host.t_s"


def image_key(camera: str) -> str:
    return f"observation.images.{camera}"


def camera_seq_key(camera: str) -> str:
    return f"camera.{camera}.seq"


def camera_time_key(camera: str) -> str:
    return f"camera.{camera}.t_host_s"


def reflex_state_names() -> tuple[str, ...]:
    """Code → name of ``reflex.state`` (code = position); stored in each dataset's sidecar."""
    from controller.reflex import ReflexState

    return tuple(s.value for s in ReflexState)


def station_features(tactile_video: bool = True, image_shape: tuple[int, int, int] = (480, 640, 3),
                     tactile_shape: tuple[int, int, int] = (240, 320, 3)) -> dict[str, FeatureSpec]:
    """The Reflex Station recording schema (see the module docstring for the naming rule).

    ``action`` is the follower's realized joint + gripper state (controller-shaped), like
    ``observation.state``; the leader's raw command is ``leader.command``. ``reflex.state`` is an int64
    code whose names are ``reflex_state_names()``; ``tactile.slip`` is the slip-event flag.
    """
    f32 = "float32"
    feats: dict[str, FeatureSpec] = {
        "observation.state": FeatureSpec(f32, (7,), JOINT_NAMES),
        "action": FeatureSpec(f32, (7,), JOINT_NAMES),
        "leader.command": FeatureSpec(f32, (6,), LEADER_NAMES),
    }
    cameras = CAMERAS + (TACTILE_CAMERAS if tactile_video else ())
    for cam in cameras:
        shape = tactile_shape if cam in TACTILE_CAMERAS else image_shape
        feats[image_key(cam)] = FeatureSpec(VIDEO, tuple(shape), None, camera_seq_key(cam),
                                            camera_time_key(cam))
    for name in TACTILE_SCALARS:
        feats[f"tactile.{name}"] = FeatureSpec(f32, (1,), (name,))
    feats[SLIP_KEY] = FeatureSpec("bool", (1,), ("slip",))
    feats[REFLEX_STATE_KEY] = FeatureSpec("int64", (1,), ("state_code",))
    for cam in cameras:
        feats[camera_seq_key(cam)] = FeatureSpec("int64", (1,), ("seq",))
        feats[camera_time_key(cam)] = FeatureSpec("float64", (1,), ("t_host_s",))
    feats[HOST_TIME_KEY] = FeatureSpec("float64", (1,), ("t_s",))
    validate_specs(feats)
    return feats


def station_frame(*, state: Sequence[float], action: Sequence[float], leader_command: Sequence[float],
                  metrics: Any, reflex_state: str, cameras: Mapping[str, Any], t_s: float,
                  state_names: Sequence[str] | None = None) -> dict[str, Any]:
    """Build one ``station_features`` frame from the controller's boundary types.

    ``metrics`` is a ``controller.types.TactileMetrics``; ``cameras`` maps a camera name (``front``,
    ``wrist``, ``tactile_left``, ``tactile_right``) to a ``controller.types.Frame`` (BGR image, seq,
    host time), which the writer accepts as is. ``t_s`` is the host time of the control step.
    """
    names = tuple(state_names) if state_names is not None else reflex_state_names()
    left, right = metrics.left, metrics.right
    values = {
        "fn_left": left.fn, "fn_right": right.fn, "fn_min": metrics.fn_min,
        "shear_x_left_px": left.shear_x_px, "shear_y_left_px": left.shear_y_px,
        "shear_x_right_px": right.shear_x_px, "shear_y_right_px": right.shear_y_px,
        "cop_x_left": left.cop_x, "cop_y_left": left.cop_y, "cop_x_right": right.cop_x,
        "cop_y_right": right.cop_y, "contact_area_left": left.contact_area,
        "contact_area_right": right.contact_area,
    }
    frame: dict[str, Any] = {
        "observation.state": np.asarray(state, dtype=np.float32),
        "action": np.asarray(action, dtype=np.float32),
        "leader.command": np.asarray(leader_command, dtype=np.float32),
        SLIP_KEY: np.array([bool(metrics.slip)]),
        REFLEX_STATE_KEY: np.array([names.index(reflex_state)], dtype=np.int64),
        HOST_TIME_KEY: np.array([t_s], dtype=np.float64),
    }
    for name, v in values.items():
        frame[f"tactile.{name}"] = np.array([v], dtype=np.float32)
    for cam, cam_frame in cameras.items():
        frame[image_key(cam)] = cam_frame
    return frame
