"""Running a trained checkpoint: ``load_policy`` → ``LoadedPolicy.predict_chunk``; ``TemporalEnsembler``.

``predict_chunk`` applies exactly the training preprocessing (``policy.data.resize_rgb``, the
checkpoint's normalization) to one observation and returns the de-normalized (chunk_size, 7) chunk
in the recorded units (follower joints in rad, gripper in mm). It reads only ``observation.state``
and the policy's own camera keys, so a tactile-free policy never touches a tactile stream.
``spec.action_period_s`` is 1 / the training dataset's fps: the chunk's entries are that far apart in
time (the rollout runtime resamples them onto its schedule's ticks, ``controller.policy_runtime``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from policy.checkpoint import read_checkpoint
from policy.config import PolicyConfig, from_jsonable
from policy.data import Normalization, resize_rgb
from policy.model import ACT
from policy.train import image_norm_tensors, images_to_tensor, pick_device


@dataclass(frozen=True)
class PolicySpec:
    camera_keys: tuple[str, ...]
    state_dim: int
    action_dim: int
    chunk_size: int
    uses_tactile: bool
    checkpoint_id: str  # "<run dir name>/<step dir name>"
    image_hw: tuple[int, int]
    preset: str
    inputs: str
    action_period_s: float | None = None
    """Seconds between chunk entries (1 / the training dataset's fps); None: not recorded."""


class LoadedPolicy:
    def __init__(self, model: ACT, config: PolicyConfig, norm: Normalization, device: torch.device,
                 checkpoint_dir: Path, action_period_s: float | None = None) -> None:
        self.model = model.eval()
        self.config = config
        self.norm = norm
        self.device = device
        self.checkpoint_dir = checkpoint_dir
        run_name = checkpoint_dir.parent.parent.name if checkpoint_dir.parent.name == "checkpoints" else ""
        self.spec = PolicySpec(
            camera_keys=tuple(config.camera_keys), state_dim=config.state_dim, action_dim=config.action_dim,
            chunk_size=config.chunk_size, uses_tactile=config.uses_tactile,
            checkpoint_id=f"{run_name}/{checkpoint_dir.name}" if run_name else checkpoint_dir.name,
            image_hw=(config.image_height, config.image_width), preset=config.preset, inputs=config.inputs,
            action_period_s=action_period_s)
        self._img_norm = image_norm_tensors(norm, device)
        self._state_mean = norm.state_mean.astype(np.float32)
        self._state_std = norm.state_std.astype(np.float32)

    @torch.no_grad()
    def predict_chunk(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        cfg = self.config
        if cfg.state_key not in obs:
            raise KeyError(f"observation lacks {cfg.state_key!r}")
        state = np.asarray(obs[cfg.state_key], dtype=np.float32).reshape(-1)
        if state.shape != (cfg.state_dim,):
            raise ValueError(f"{cfg.state_key} must have shape ({cfg.state_dim},), got {state.shape}")
        images = []
        for key in cfg.camera_keys:  # only the policy's own cameras are looked up
            if key not in obs:
                raise KeyError(f"observation lacks {key!r}")
            img = np.asarray(obs[key])
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"{key} must be uint8 HxWx3 RGB, got {img.dtype} {img.shape}")
            small = resize_rgb(img, cfg.image_height, cfg.image_width)[None]
            images.append(images_to_tensor(small, self._img_norm[f"{key}.mean"], self._img_norm[f"{key}.std"],
                                           self.device))
        s = torch.from_numpy(((state - self._state_mean) / self._state_std)[None]).to(self.device)
        pred, _, _ = self.model(s, images)
        chunk = pred[0].float().cpu().numpy()
        return (chunk * self.norm.action_std + self.norm.action_mean).astype(np.float32)


def load_policy(checkpoint_dir: str | Path, device: str = "cpu") -> LoadedPolicy:
    """Load a checkpoint directory, or a run directory's ``checkpoints/latest``."""
    files = read_checkpoint(checkpoint_dir)
    config = from_jsonable(PolicyConfig, files.config["policy"])
    dev = pick_device(device)
    # Pretrained weights were already folded into the checkpoint: do not require the file again.
    model = ACT(_without_weights_file(config)).to(dev)
    model.load_state_dict(files.weights(str(dev)))
    return LoadedPolicy(model, config, Normalization.from_json(files.normalization), dev, files.path,
                        action_period_s=dataset_action_period_s(files.dataset))


def dataset_action_period_s(dataset: Mapping[str, object]) -> float | None:
    """1 / fps of the dataset a checkpoint was trained on (its ``dataset.json`` fingerprint)."""
    fingerprint = dataset.get("fingerprint")
    fps = fingerprint.get("fps") if isinstance(fingerprint, Mapping) else None
    if isinstance(fps, int | float) and not isinstance(fps, bool) and fps > 0:
        return 1.0 / float(fps)
    return None


def _without_weights_file(config: PolicyConfig) -> PolicyConfig:
    """The same network built without reading the weights file again (its values are in the checkpoint)."""
    import dataclasses

    if not config.backbone_weights:
        return config
    return dataclasses.replace(config, backbone_weights=None, backbone_norm=config.resolved_backbone_norm)


class TemporalEnsembler:
    """ACT's temporal ensembling: each step's action is the weighted mean of every stored chunk's
    prediction for that step, weights exp(-m*i) with i = 0 the OLDEST prediction (Zhao et al. 2023)."""

    def __init__(self, chunk_size: int, m: float = 0.01) -> None:
        if chunk_size < 1:
            raise ValueError("chunk_size must be >= 1")
        if m < 0:
            raise ValueError("m must be >= 0")
        self.chunk_size = chunk_size
        self.m = m
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # (step it was predicted at, chunk)
        self._step = 0

    def reset(self) -> None:
        self._chunks.clear()
        self._step = 0

    def update(self, chunk: np.ndarray) -> np.ndarray:
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[0] != self.chunk_size:
            raise ValueError(f"expected a ({self.chunk_size}, A) chunk, got {chunk.shape}")
        if self._chunks and self._chunks[0][1].shape[1] != chunk.shape[1]:
            raise ValueError("action dimension changed between chunks")
        self._chunks.append((self._step, chunk))
        while self._step - self._chunks[0][0] >= self.chunk_size:
            self._chunks.popleft()
        preds = np.stack([c[self._step - t0] for t0, c in self._chunks])  # oldest first
        weights = np.exp(-self.m * np.arange(len(preds)))
        self._step += 1
        return ((weights[:, None] * preds).sum(0) / weights.sum()).astype(np.float32)
