"""Shared helpers of the policy tests (no tests here): tiny datasets and a tiny ACT configuration."""

from __future__ import annotations

from pathlib import Path

from test_storage_helpers import enums, record, small_features

from policy.config import INPUTS, OptimConfig, PolicyConfig, TrainConfig
from storage.writer import DatasetWriter

LENGTHS = (14, 11, 16, 12)


def tiny_policy(inputs: str = "rgb", **kw) -> PolicyConfig:
    base = dict(preset="cpu", inputs=inputs, camera_keys=INPUTS[inputs], image_height=32, image_width=32,
                chunk_size=5, backbone_width=4, dim_model=16, n_heads=2, dim_feedforward=32,
                n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=4)
    base.update(kw)
    return PolicyConfig(**base)


def tiny_train(dataset: Path, out: Path, cache: Path, *, steps: int = 12, seed: int = 3, inputs: str = "rgb",
               **kw) -> TrainConfig:
    args = dict(dataset=str(dataset), out=str(out), steps=steps, seed=seed, policy=tiny_policy(inputs),
                optim=OptimConfig(lr=1e-3, lr_backbone=1e-3), batch=4, val_every=5, ckpt_every=5,
                log_every=5, cache_dir=str(cache), val_fraction=0.25, threads=1)
    args.update(kw)
    return TrainConfig(**args)


def write_dataset(root: Path, lengths=LENGTHS, tactile_video: bool = True) -> Path:
    with DatasetWriter(root, small_features(tactile_video=tactile_video), enums=enums()) as writer:
        for e, n in enumerate(lengths):
            record(writer, e, n)
    return root
