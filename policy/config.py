"""Typed policy and training configuration, the two presets, and ``KEY=VALUE`` overrides.

Sources of the defaults:

* ``paper``: ACT as LeRobot ships it (``configuration_act.py``: post-norm, 8 heads, 4 encoder layers,
  1 decoder layer, 4 CVAE encoder layers, latent 32, dropout 0.1, chunk 100, KL weight 10, AdamW lr
  1e-5, weight decay 1e-4, batch 8) with ``dim_model=256`` and ``dim_feedforward=1024``: the widths
  that give the paper's "18M" ACT with a ResNet-18 (18.7M here; the 512/3200 default is 51.6M). Images
  at the station's native 480x640, as ACT and lerobot train on the recorded frames.
* ``cpu``: the same architecture shrunk until the simulated experiment (30 episodes) trains on a
  2-core machine: 96x128 images (layer4 of the ResNet gives 3x4 tokens per camera), a ResNet-18 with
  a quarter of the channels (base width 16), ``dim_model=128``, 2 encoder / 1 decoder / 2 CVAE layers,
  chunk 30 (1 s at 30 fps), lr 1e-4 (from scratch at a small width, 1e-5 barely moves in a few
  thousand steps). Measured by ``benchmarks/bench_train.py``.

A ResNet-18 trained from scratch uses GroupNorm (as diffusion policy does for from-scratch ResNets:
frozen batch norm with no pretrained statistics is no normalization at all); with ImageNet weights
from a local safetensors file it uses frozen batch norm, as ACT does.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from controller.config_loader import ConfigError, require
from storage.features import image_key

STATE_KEY = "observation.state"
ACTION_KEY = "action"
RGB_CAMERAS: tuple[str, ...] = (image_key("front"), image_key("wrist"))
TACTILE_CAMERAS: tuple[str, ...] = (image_key("tactile_left"), image_key("tactile_right"))
INPUTS: dict[str, tuple[str, ...]] = {"rgb": RGB_CAMERAS, "rgb+tactile": RGB_CAMERAS + TACTILE_CAMERAS}
GRIPPER_INDEX = 6  # action/state channel 6 is the gripper opening in mm (storage.features.JOINT_NAMES)
PAPER_SEEDS: tuple[int, ...] = (42, 3407, 2025, 7, 123)  # Appendix "Additional-Seed Robustness"
PRESETS = ("cpu", "paper")

BackboneNorm = Literal["auto", "group_norm", "frozen_batchnorm"]


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that fixes the network and its inputs/outputs (saved in every checkpoint)."""

    preset: str = "cpu"
    inputs: str = "rgb"
    camera_keys: tuple[str, ...] = RGB_CAMERAS
    state_key: str = STATE_KEY
    action_key: str = ACTION_KEY
    state_dim: int = 7
    action_dim: int = 7
    image_height: int = 96
    image_width: int = 128
    chunk_size: int = 30
    backbone_width: int = 16  # 64 is the published ResNet-18
    backbone_norm: BackboneNorm = "auto"
    backbone_weights: str | None = None  # local safetensors with torchvision's resnet18 key names
    dim_model: int = 128
    n_heads: int = 8
    dim_feedforward: int = 512
    n_encoder_layers: int = 2
    n_decoder_layers: int = 1
    n_vae_encoder_layers: int = 2
    latent_dim: int = 32
    dropout: float = 0.1
    use_vae: bool = True

    @property
    def uses_tactile(self) -> bool:
        return any(k in TACTILE_CAMERAS for k in self.camera_keys)

    @property
    def resolved_backbone_norm(self) -> str:
        if self.backbone_norm != "auto":
            return self.backbone_norm
        return "frozen_batchnorm" if self.backbone_weights else "group_norm"

    def validate(self) -> PolicyConfig:
        require(self.preset in PRESETS, "preset", f"must be one of {PRESETS}")
        require(self.inputs in INPUTS, "inputs", f"must be one of {tuple(INPUTS)}")
        require(len(self.camera_keys) >= 1, "camera_keys", "at least one camera is needed")
        require(self.state_dim >= 1 and self.action_dim > GRIPPER_INDEX, "action_dim",
                f"must be > {GRIPPER_INDEX} (channel {GRIPPER_INDEX} is the gripper)")
        require(32 <= self.image_height <= 2048 and 32 <= self.image_width <= 2048, "image_height",
                "image sides must be 32..2048 px")
        require(self.chunk_size >= 3, "chunk_size", "must be >= 3 (the dynamics loss needs triplets)")
        require(self.backbone_width >= 1, "backbone_width", "must be >= 1")
        require(self.backbone_norm in ("auto", "group_norm", "frozen_batchnorm"), "backbone_norm",
                "must be auto, group_norm or frozen_batchnorm")
        if self.backbone_weights:
            require(self.backbone_width == 64, "backbone_weights",
                    "pretrained ResNet-18 weights need backbone_width 64")
            require(self.resolved_backbone_norm == "frozen_batchnorm", "backbone_norm",
                    "pretrained weights carry batch-norm statistics: use frozen_batchnorm")
        require(self.dim_model >= 2 and self.dim_model % 2 == 0, "dim_model", "must be even and >= 2")
        require(self.n_heads >= 1 and self.dim_model % self.n_heads == 0, "n_heads",
                "must divide dim_model")
        require(self.dim_feedforward >= 1, "dim_feedforward", "must be >= 1")
        require(self.n_encoder_layers >= 1 and self.n_decoder_layers >= 1, "n_encoder_layers",
                "encoder and decoder need >= 1 layer")
        require(self.n_vae_encoder_layers >= 1, "n_vae_encoder_layers", "must be >= 1")
        require(self.latent_dim >= 1, "latent_dim", "must be >= 1")
        require(0.0 <= self.dropout < 1.0, "dropout", "must be in [0, 1)")
        return self


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4
    lr_backbone: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip_norm: float = 10.0  # lerobot's default for ACT
    kl_weight: float = 10.0  # ACT's beta

    def validate(self) -> OptimConfig:
        require(self.lr > 0 and self.lr_backbone >= 0, "lr", "must be > 0")
        require(self.weight_decay >= 0, "weight_decay", "must be >= 0")
        require(self.grad_clip_norm >= 0, "grad_clip_norm", "must be >= 0 (0: no clipping)")
        require(self.kl_weight >= 0, "kl_weight", "must be >= 0")
        return self


@dataclass(frozen=True)
class TrainConfig:
    """One training run (one seed). ``out`` is the run directory RUN."""

    dataset: str
    out: str
    steps: int
    seed: int = 42
    selection: int | None = None
    include_interrupted: bool = False  # train on episodes recovered after a crash/kill too (#16)
    data_dir: str = "station-data"
    db_url: str | None = None
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    dyn_loss: float = 0.0  # lambda_dyn; the paper's Experiment 2 uses 0.1
    batch: int = 8
    device: str = "auto"
    val_every: int = 100
    ckpt_every: int = 500
    log_every: int = 10
    keep_checkpoints: int = 3  # newest complete checkpoints kept (0: keep all)
    val_fraction: float = 0.1
    val_max_samples: int = 256
    split_seed: int | None = None  # None: the training seed
    cache_dir: str | None = None  # None: $XDG_CACHE_HOME/reflex-station/frames
    resume: bool = False
    deterministic: bool = True
    threads: int = 0  # torch intra-op threads; 0: torch's default. 1 is several times faster on a busy CPU

    def validate(self) -> TrainConfig:
        self.policy.validate()
        self.optim.validate()
        require(bool(self.dataset), "dataset", "is required")
        require(bool(self.out), "out", "is required")
        require(self.steps >= 1, "steps", "must be >= 1")
        require(self.batch >= 1, "batch", "must be >= 1")
        require(self.dyn_loss >= 0, "dyn_loss", "must be >= 0 (0: off)")
        require(self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:"), "device",
                "must be auto, cpu or cuda[:N]")
        for name in ("val_every", "ckpt_every", "log_every"):
            require(getattr(self, name) >= 1, name, "must be >= 1")
        require(self.log_every <= 10, "log_every", "must be <= 10 (progress.jsonl contract)")
        require(self.keep_checkpoints >= 0, "keep_checkpoints", "must be >= 0")
        require(0.0 < self.val_fraction < 1.0, "val_fraction", "must be in (0, 1)")
        require(self.val_max_samples >= 1, "val_max_samples", "must be >= 1")
        require(self.threads >= 0, "threads", "must be >= 0 (0: torch's default)")
        return self

    @property
    def run_dir(self) -> Path:
        return Path(self.out)

    def to_json(self) -> dict[str, Any]:
        return to_jsonable(self)


def preset(name: str, inputs: str = "rgb") -> tuple[PolicyConfig, OptimConfig, int]:
    """(policy, optimizer, default batch) of a preset."""
    if name not in PRESETS:
        raise ConfigError("preset", f"unknown preset {name!r}; choose one of {PRESETS}")
    if inputs not in INPUTS:
        raise ConfigError("inputs", f"unknown inputs {inputs!r}; choose one of {tuple(INPUTS)}")
    cams = INPUTS[inputs]
    if name == "cpu":
        return PolicyConfig(preset="cpu", inputs=inputs, camera_keys=cams), OptimConfig(), 8
    paper = PolicyConfig(
        preset="paper", inputs=inputs, camera_keys=cams, image_height=480, image_width=640, chunk_size=100,
        backbone_width=64, dim_model=256, n_heads=8, dim_feedforward=1024, n_encoder_layers=4,
        n_decoder_layers=1, n_vae_encoder_layers=4, latent_dim=32, dropout=0.1)
    return paper, OptimConfig(lr=1e-5, lr_backbone=1e-5, weight_decay=1e-4), 8


# --- JSON round trip and KEY=VALUE overrides ---------------------------------------------------------

def to_jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_jsonable(v) for v in obj]
    return obj


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    if isinstance(annotation, str):
        annotation = eval(annotation, vars(typing) | globals())  # our own annotations only
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        is_none = value is None or (isinstance(value, str) and value.lower() in ("none", "null"))
        if is_none and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError(where, "; ".join(errors))
    if origin is Literal:
        if value not in args:
            raise ConfigError(where, f"must be one of {args}, got {value!r}")
        return value
    if origin is tuple:
        items = value.split(",") if isinstance(value, str) else list(value)
        return tuple(str(v).strip() for v in items if str(v).strip())
    if annotation is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(where, f"expected true/false, got {value!r}")
    if annotation is int:
        try:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(where, f"expected an integer, got {value!r}") from None
    if annotation is float:
        try:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(where, f"expected a number, got {value!r}") from None
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(where, f"expected a string, got {value!r}")
        return value
    return value


def from_jsonable(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """Rebuild a config dataclass from ``to_jsonable`` output (unknown keys are an error)."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(where, f"unknown keys {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        ann = hints[name]
        if dataclasses.is_dataclass(ann):
            kwargs[name] = from_jsonable(ann, value, f"{where}{name}.")
        else:
            kwargs[name] = _coerce(value, ann, f"{where}{name}")
    return cls(**kwargs)


def apply_overrides(cfg: TrainConfig, overrides: list[str]) -> TrainConfig:
    """``KEY=VALUE`` items: ``policy.dim_model=64``, ``optim.lr=3e-4`` or a bare field name of any of
    the three dataclasses (``dim_model=64``, ``lr=3e-4``, ``val_every=50``)."""
    policy_fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    optim_fields = {f.name for f in dataclasses.fields(OptimConfig)}
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)} - {"policy", "optim"}
    policy_kw: dict[str, Any] = {}
    optim_kw: dict[str, Any] = {}
    train_kw: dict[str, Any] = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError("set", f"expected KEY=VALUE, got {item!r}")
        section, _, name = key.rpartition(".")
        if section == "policy" or (not section and name in policy_fields and name not in train_fields):
            target, cls, fields = policy_kw, PolicyConfig, policy_fields
        elif section == "optim" or (not section and name in optim_fields):
            target, cls, fields = optim_kw, OptimConfig, optim_fields
        elif not section:
            target, cls, fields = train_kw, TrainConfig, train_fields
        else:
            raise ConfigError(key, "unknown section (use policy., optim. or a bare name)")
        if name not in fields:
            raise ConfigError(key, "no such field")
        target[name] = _coerce(value.strip(), typing.get_type_hints(cls)[name], key)
    if "inputs" in policy_kw and "camera_keys" not in policy_kw:
        policy_kw["camera_keys"] = INPUTS.get(policy_kw["inputs"], ())
    return dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, **policy_kw),
                               optim=dataclasses.replace(cfg.optim, **optim_kw), **train_kw)
