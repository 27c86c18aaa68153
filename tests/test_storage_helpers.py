"""Shared helpers of the storage tests (no tests here): a small station schema and synthetic frames."""

from __future__ import annotations

import numpy as np

from controller.types import Frame, SideMetrics, TactileMetrics
from storage.features import image_key, reflex_state_names, station_features, station_frame

IMAGE = (48, 64, 3)
TACTILE = (24, 32, 3)
CAMERAS = ("front", "wrist", "tactile_left", "tactile_right")


def small_features(tactile_video: bool = True):
    return station_features(tactile_video=tactile_video, image_shape=IMAGE, tactile_shape=TACTILE)


def enums():
    return {"reflex.state": reflex_state_names()}


def image(shape, episode: int, i: int) -> np.ndarray:
    """Smooth moving RGB content (compresses well, decodes close to the input)."""
    h, w, _ = shape
    y, x = np.mgrid[0:h, 0:w]
    r = (x * 2 + 3 * i + 40 * episode) % 256
    g = (y * 3 + 2 * i) % 256
    b = np.full_like(x, (60 + 7 * i + 30 * episode) % 256)
    return np.stack([r, g, b], axis=-1).astype(np.uint8)


def side(i: int, right: bool = False) -> SideMetrics:
    k = 1.5 if right else 1.0
    return SideMetrics(0.01 * i * k, 0.002 * i, 0.1, -0.1, 0.3 * k, -0.2, 0.05, i % 11 == 5, i, i / 30)


def state(episode: int, i: int) -> np.ndarray:
    return (np.arange(7, dtype=np.float32) * 0.01 * i + episode).astype(np.float32)


def frame(episode: int, i: int, features, *, bgr_frames: bool = True, seq_offset: int = 0) -> dict:
    """A ``station_features`` frame; cameras as controller ``Frame``s (BGR) or raw RGB arrays."""
    cams = {}
    for cam in CAMERAS:
        key = image_key(cam)
        if key not in features:
            continue
        rgb = image(features[key].shape, episode, i)
        bgr = Frame(np.ascontiguousarray(rgb[..., ::-1]), i + seq_offset, 100.0 + i / 30)
        cams[cam] = bgr if bgr_frames else rgb
    names = reflex_state_names()
    st = state(episode, i)
    fr = station_frame(state=st, action=st + np.float32(0.5), leader_command=np.full(6, i, np.float32),
                       metrics=TactileMetrics(side(i), side(i, True)), reflex_state=names[i % len(names)],
                       cameras={c: v for c, v in cams.items() if bgr_frames}, t_s=100.0 + i / 30)
    if not bgr_frames:
        for cam, rgb in cams.items():
            fr[image_key(cam)] = rgb
            fr[f"camera.{cam}.seq"] = np.array([i + seq_offset], dtype=np.int64)
            fr[f"camera.{cam}.t_host_s"] = np.array([100.0 + i / 30])
    return fr


def record(writer, episode: int, n: int, task: str = "pick the cup", metadata=None, **kw):
    writer.start_episode(task, metadata)
    for i in range(n):
        assert writer.add_frame(frame(episode, i, writer.features, **kw)).accepted
    return writer.save_episode()
