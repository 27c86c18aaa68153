"""The training loop: ``run_training(cfg, on_progress)`` for one seed, ``run_plan`` for several.

Per run directory RUN (``/work/contracts.md``): ``progress.jsonl`` (one flushed JSON line at least
every 10 steps, at every validation and at the end), ``checkpoints/step-XXXXXXXX/`` (atomic), and
``summary.json``. The step-0 line evaluates the untrained model on the validation set (its
``loss``/``l1`` are validation figures, ``kl`` is 0): it is the "initial" value the acceptance ratio
is taken against.

Determinism: the model is initialized under ``torch.manual_seed(seed)``, batches come from a NumPy
generator seeded with ``seed``, dropout and the CVAE noise from torch's generator, and with
``deterministic`` on, ``torch.use_deterministic_algorithms(True)``. Validation uses no randomness
(eval mode, z = 0). A checkpoint stores every generator state plus the optimizer and the open log
window, so ``--resume`` reproduces the uninterrupted curve.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch

from controller.config_loader import ConfigError
from policy import checkpoint as ckpt
from policy.config import GRIPPER_INDEX, OptimConfig, PolicyConfig, TrainConfig, from_jsonable, to_jsonable
from policy.data import (
    Batch,
    ChunkSampler,
    DataError,
    FrameCache,
    Normalization,
    check_dataset,
    compute_normalization,
    dataset_fingerprint,
    default_cache_dir,
    load_episode_arrays,
    make_batch,
    resolve_source,
    split_episodes,
    validation_items,
)
from policy.losses import act_loss
from policy.model import ACT, count_parameters
from storage.reader import DatasetReader

PROGRESS = "progress.jsonl"
SUMMARY = "summary.json"
ProgressFn = Callable[[dict[str, Any]], None]


class RunExistsError(ValueError):
    """The run directory already holds a run and ``resume`` was not asked for."""


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("device", f"{name} asked for, but torch sees no CUDA device")
    return torch.device(name)


def set_determinism(enabled: bool, device: torch.device) -> None:
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # cuBLAS's deterministic mode
        torch.backends.cudnn.benchmark = False
    # On CUDA a few kernels have no deterministic variant: warn rather than refuse (CPU is exact).
    torch.use_deterministic_algorithms(enabled, warn_only=device.type == "cuda")


def to_device(batch: Batch, cfg: PolicyConfig, norm_t: dict[str, torch.Tensor], device: torch.device
              ) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor, torch.Tensor]:
    state = torch.from_numpy(batch.state).to(device)
    images = [images_to_tensor(batch.images[k], norm_t[f"{k}.mean"], norm_t[f"{k}.std"], device)
              for k in cfg.camera_keys]
    actions = torch.from_numpy(batch.actions).to(device)
    return state, images, actions, torch.from_numpy(batch.action_is_pad).to(device)


def images_to_tensor(images: np.ndarray, mean: torch.Tensor, std: torch.Tensor,
                     device: torch.device) -> torch.Tensor:
    """(B, H, W, 3) uint8 → (B, 3, H, W) float32, scaled to [0, 1] and mean/std normalized."""
    # contiguous(): torch 2.13's CPU conv backward corrupts memory on channels-last-strided input at
    # small widths (a 4-channel ResNet aborted with "corrupted double-linked list").
    x = torch.from_numpy(np.ascontiguousarray(images)).to(device).permute(0, 3, 1, 2).contiguous()
    x = x.float().div_(255.0)
    return (x - mean[None, :, None, None]) / std[None, :, None, None]


def image_norm_tensors(norm: Normalization, device: torch.device) -> dict[str, torch.Tensor]:
    out = {}
    for k in norm.image_mean:
        out[f"{k}.mean"] = torch.as_tensor(norm.image_mean[k], device=device)
        out[f"{k}.std"] = torch.as_tensor(norm.image_std[k], device=device)
    return out


def make_optimizer(model: ACT, optim: OptimConfig) -> torch.optim.AdamW:
    backbone = {id(p) for p in model.backbone_parameters()}
    rest = [p for p in model.parameters() if p.requires_grad and id(p) not in backbone]
    groups = [{"params": rest, "lr": optim.lr}]
    if backbone and optim.lr_backbone > 0:
        groups.append({"params": model.backbone_parameters(), "lr": optim.lr_backbone})
    elif backbone:
        for p in model.backbone_parameters():
            p.requires_grad_(False)
    return torch.optim.AdamW(groups, lr=optim.lr, weight_decay=optim.weight_decay)


@dataclass
class ValResult:
    l1: float
    gripper_mae_mm: float
    channel_mae: list[float]  # physical units per action channel


@torch.no_grad()
def evaluate(model: ACT, arrays: dict, items: Sequence[tuple[int, int]], cfg: PolicyConfig,
             norm: Normalization, norm_t: dict[str, torch.Tensor], device: torch.device,
             batch: int = 32) -> ValResult:
    was_training = model.training
    model.eval()
    abs_sum = torch.zeros(cfg.action_dim, dtype=torch.float64)
    count = 0
    for i in range(0, len(items), batch):
        b = make_batch(arrays, items[i: i + batch], cfg.chunk_size)
        state, images, actions, pad = to_device(b, cfg, norm_t, device)
        pred, _, _ = model(state, images)
        valid = (~pad).to(pred.dtype)[..., None]
        abs_sum += ((pred - actions).abs() * valid).sum(dim=(0, 1)).double().cpu()
        count += int((~pad).sum().item())
    model.train(was_training)
    per_channel = (abs_sum / max(count, 1)).numpy()
    physical = per_channel * norm.action_std.astype(np.float64)
    return ValResult(float(per_channel.mean()), float(physical[GRIPPER_INDEX]), [float(v) for v in physical])


class ProgressWriter:
    """progress.jsonl (appended, flushed, fsync'd) and a one-line progress bar on ``stream``."""

    def __init__(self, run_dir: Path, seed: int, total: int, stream: TextIO | None) -> None:
        self.path = run_dir / PROGRESS
        self.seed, self.total = seed, total
        self.stream = stream
        self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())

    def write(self, record: dict[str, Any]) -> None:
        self._fh.write(json.dumps(record) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        if self.stream is not None:
            self.stream.write(progress_line(record) + "\n")
            self.stream.flush()

    def close(self) -> None:
        self._fh.close()


def progress_line(r: dict[str, Any]) -> str:
    pct = 100.0 * r["step"] / max(r["total_steps"], 1)
    width = 20
    filled = int(width * pct / 100)
    eta = int(r["eta_s"])
    parts = [f"seed {r['seed']} [{'#' * filled}{'.' * (width - filled)}] step {r['step']}/{r['total_steps']}",
             f"loss {r['loss']:.4f}", f"l1 {r['l1']:.4f}", f"kl {r['kl']:.4f}"]
    if r.get("dyn") is not None:
        parts.append(f"dyn {r['dyn']:.4f}")
    if r.get("val_l1") is not None:
        parts.append(f"val_l1 {r['val_l1']:.4f}")
    if r.get("val_gripper_mae_mm") is not None:
        parts.append(f"val_gripper {r['val_gripper_mae_mm']:.2f} mm")
    parts.append(f"ETA {eta // 3600:d}:{eta % 3600 // 60:02d}:{eta % 60:02d}")
    return " | ".join(parts)


def _truncate_progress(path: Path, last_step: int) -> None:
    """Keep the lines up to ``last_step`` (a resumed run rewrites what came after its checkpoint)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if json.loads(line)["step"] <= last_step:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            break  # a torn last line from a kill
    from storage.atomic import replace_bytes_atomic

    replace_bytes_atomic(path, ("".join(k + "\n" for k in kept)).encode())


def _rng_state(sampler: ChunkSampler, device: torch.device) -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "numpy": sampler.rng.bit_generator.state}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict[str, Any], sampler: ChunkSampler, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    sampler.rng.bit_generator.state = state["numpy"]
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


_RESUME_FIELDS = ("seed", "batch", "dyn_loss", "split_seed", "val_fraction", "val_max_samples")


def _check_resumable(cfg: TrainConfig, saved: dict[str, Any]) -> None:
    policy = to_jsonable(cfg.policy)
    if saved["policy"] != policy:
        diff = sorted(k for k in policy if policy[k] != saved["policy"].get(k))
        raise ConfigError("resume", f"the policy config differs from the checkpoint's in {diff}")
    if saved["train"]["optim"] != to_jsonable(cfg.optim):
        raise ConfigError("resume", "the optimizer settings differ from the checkpoint's")
    for name in _RESUME_FIELDS:
        if saved["train"][name] != getattr(cfg, name):
            raise ConfigError("resume", f"{name} differs from the checkpoint's ({saved['train'][name]!r})")
    if cfg.steps < saved["step"]:
        raise ConfigError("steps", f"the checkpoint is already at step {saved['step']}")


def run_training(cfg: TrainConfig, on_progress: ProgressFn | None = None, *,
                 stream: TextIO | None = sys.stderr) -> dict[str, Any]:
    """Train one seed into ``cfg.out``; returns the summary (also written to RUN/summary.json)."""
    cfg.validate()
    run_dir = cfg.run_dir
    started = time.perf_counter()
    device = pick_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    set_determinism(cfg.deterministic, device)

    existing = ckpt.latest_checkpoint(run_dir)
    if cfg.resume and existing is None and (run_dir / PROGRESS).exists():
        raise RunExistsError(f"{run_dir} has no complete checkpoint to resume from; use a new --out")
    if not cfg.resume and ((run_dir / PROGRESS).exists() or (run_dir / ckpt.CHECKPOINTS).exists()):
        raise RunExistsError(f"{run_dir} already holds a run; pass --resume to continue it "
                             "or use a new --out")
    saved = ckpt.read_checkpoint(existing) if cfg.resume and existing is not None else None
    if saved is not None:
        _check_resumable(cfg, saved.config)

    source = resolve_source(cfg.dataset, data_dir=cfg.data_dir, db_url=cfg.db_url, selection=cfg.selection,
                            include_interrupted=cfg.include_interrupted)
    if source.interrupted_excluded and stream is not None:
        stream.write(f"train: left out interrupted episodes {list(source.interrupted_excluded)} "
                     "(partial, recovered after a crash or kill; --include-interrupted keeps them)\n")
    reader = DatasetReader(source.root)
    pcfg = cfg.policy
    check_dataset(reader, pcfg, source.episodes)
    if saved is not None:
        train_eps, val_eps = list(saved.dataset["train_episodes"]), list(saved.dataset["val_episodes"])
        fingerprint = dataset_fingerprint(reader, train_eps + val_eps)
        if fingerprint["sha256"] != saved.dataset["fingerprint"]["sha256"]:
            raise DataError(f"dataset {source.root} changed since the checkpoint was written "
                            "(fingerprint differs); start a new run")
        norm = Normalization.from_json(saved.normalization)
    else:
        split_seed = cfg.seed if cfg.split_seed is None else cfg.split_seed
        train_eps, val_eps = split_episodes(source.episodes, split_seed, cfg.val_fraction)
        fingerprint = dataset_fingerprint(reader, sorted(train_eps + val_eps))
        norm = compute_normalization(reader, pcfg, train_eps)

    cache = FrameCache(Path(cfg.cache_dir) if cfg.cache_dir else default_cache_dir(),
                       pcfg.image_height, pcfg.image_width)
    t_cache = time.perf_counter()
    train_arrays = load_episode_arrays(reader, pcfg, norm, cache, train_eps)
    val_arrays = load_episode_arrays(reader, pcfg, norm, cache, val_eps)
    cache_s = time.perf_counter() - t_cache
    val_items = validation_items(val_arrays, cfg.val_max_samples)

    torch.manual_seed(cfg.seed)
    model = ACT(pcfg).to(device)
    n_params = count_parameters(model)
    optimizer = make_optimizer(model, cfg.optim)
    sampler = ChunkSampler(train_arrays, pcfg.chunk_size, cfg.seed)
    norm_t = image_norm_tensors(norm, device)

    run_dir.mkdir(parents=True, exist_ok=True)
    start_step, wall_before = 0, 0.0
    window = {"loss": 0.0, "l1": 0.0, "kl": 0.0, "dyn": 0.0, "n": 0}
    initial_val: float | None = None
    if saved is not None:
        model.load_state_dict(saved.weights(str(device)))
        state = saved.train_state()
        optimizer.load_state_dict(state["optimizer"])
        _set_rng_state(state["rng"], sampler, device)
        start_step, wall_before = int(state["step"]), float(state["wall_s"])
        window = dict(state["window"])
        initial_val = state.get("initial_val_l1")
        _truncate_progress(run_dir / PROGRESS, start_step)

    dataset_record = {"fingerprint": fingerprint, "selection_id": source.selection_id,
                      "train_episodes": train_eps, "val_episodes": val_eps,
                      "interrupted_excluded": list(source.interrupted_excluded)}
    config_record = {"policy": to_jsonable(pcfg), "train": cfg.to_json(), "parameters": n_params}
    progress = ProgressWriter(run_dir, cfg.seed, cfg.steps, stream)
    if stream is not None:
        stream.write(f"train: preset {pcfg.preset}, inputs {pcfg.inputs} {list(pcfg.camera_keys)}, "
                     f"{n_params:,} parameters ({n_params / 1e6:.2f}M), "
                     f"{pcfg.image_height}x{pcfg.image_width} images, chunk {pcfg.chunk_size}, "
                     f"device {device}, {len(train_eps)} train / "
                     f"{len(val_eps)} val episodes, frames ready in {cache_s:.1f} s "
                     f"({cache.decoded_frames} decoded)\n")

    def emit(record: dict[str, Any]) -> None:
        progress.write(record)
        if on_progress is not None:
            on_progress(record)

    loop_start = time.perf_counter()
    steps_here = 0
    last_val: ValResult | None = None
    last_record: dict[str, Any] | None = None
    try:
        if start_step == 0:
            v = evaluate(model, val_arrays, val_items, pcfg, norm, norm_t, device)
            initial_val = v.l1
            last_val = v
            last_record = {"step": 0, "total_steps": cfg.steps, "loss": v.l1, "l1": v.l1, "kl": 0.0,
                           "dyn": None, "val_l1": v.l1, "val_gripper_mae_mm": v.gripper_mae_mm, "eta_s": 0.0,
                           "wall_s": round(wall_before + time.perf_counter() - started, 3), "seed": cfg.seed}
            emit(last_record)
        model.train()
        for step in range(start_step + 1, cfg.steps + 1):
            batch = sampler.sample(cfg.batch)
            state_t, images, actions, pad = to_device(batch, pcfg, norm_t, device)
            pred, mu, log_sigma_x2 = model(state_t, images, actions, pad)
            parts = act_loss(pred, actions, pad, mu, log_sigma_x2, cfg.optim.kl_weight, cfg.dyn_loss)
            if not torch.isfinite(parts.total):
                raise FloatingPointError(f"loss is {parts.total.item()} at step {step}")
            optimizer.zero_grad(set_to_none=True)
            parts.total.backward()
            if cfg.optim.grad_clip_norm > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip_norm)
            optimizer.step()
            steps_here += 1
            window["loss"] += parts.total.item()
            window["l1"] += parts.l1.item()
            window["kl"] += parts.kl.item()
            window["dyn"] += parts.dyn.item() if parts.dyn is not None else 0.0
            window["n"] += 1
            is_last = step == cfg.steps
            do_val = step % cfg.val_every == 0 or is_last
            if step % cfg.log_every == 0 or do_val:
                val = evaluate(model, val_arrays, val_items, pcfg, norm, norm_t, device) if do_val else None
                if val is not None:
                    last_val = val
                n = max(window["n"], 1)
                per_step = (time.perf_counter() - loop_start) / max(steps_here, 1)
                last_record = {
                    "step": step, "total_steps": cfg.steps, "loss": window["loss"] / n,
                    "l1": window["l1"] / n,
                    "kl": window["kl"] / n, "dyn": window["dyn"] / n if cfg.dyn_loss > 0 else None,
                    "val_l1": val.l1 if val else None,
                    "val_gripper_mae_mm": val.gripper_mae_mm if val else None,
                    "eta_s": round(per_step * (cfg.steps - step), 1),
                    "wall_s": round(wall_before + time.perf_counter() - started, 3), "seed": cfg.seed}
                if is_last:
                    last_record["final"] = True
                emit(last_record)
                window = {"loss": 0.0, "l1": 0.0, "kl": 0.0, "dyn": 0.0, "n": 0}
            if step % cfg.ckpt_every == 0 or is_last:
                train_state = {"step": step, "optimizer": optimizer.state_dict(),
                               "rng": _rng_state(sampler, device), "window": window,
                               "wall_s": wall_before + time.perf_counter() - started,
                               "initial_val_l1": initial_val}
                ckpt.save_checkpoint(run_dir, step, model=model, config=config_record,
                                     normalization=norm.to_json(), dataset=dataset_record,
                                     train_state=train_state, keep=cfg.keep_checkpoints)
        if start_step >= cfg.steps and last_val is None:
            last_val = evaluate(model, val_arrays, val_items, pcfg, norm, norm_t, device)
    finally:
        progress.close()

    if last_record is None:  # resumed at its last step: the curve's last line is on disk
        lines = (run_dir / PROGRESS).read_text(encoding="utf-8").splitlines()
        last_record = json.loads(lines[-1]) if lines else None
    final_val = last_val if last_val is not None else evaluate(model, val_arrays, val_items, pcfg, norm,
                                                                norm_t, device)
    summary = {
        "preset": pcfg.preset, "inputs": pcfg.inputs, "camera_keys": list(pcfg.camera_keys),
        "seed": cfg.seed, "steps": cfg.steps, "batch": cfg.batch, "dyn_loss": cfg.dyn_loss,
        "parameters": n_params, "device": str(device), "image_hw": [pcfg.image_height, pcfg.image_width],
        "chunk_size": pcfg.chunk_size,
        "train": {k: last_record[k] for k in ("loss", "l1", "kl", "dyn")} if last_record else None,
        "initial_val_l1": initial_val, "val_l1": final_val.l1,
        "val_l1_ratio": (final_val.l1 / initial_val) if initial_val else None,
        "val_gripper_mae_mm": final_val.gripper_mae_mm, "val_action_mae_physical": final_val.channel_mae,
        "wall_s": round(wall_before + time.perf_counter() - started, 3),
        "frames": {"decoded": cache.decoded_frames, "ready_s": round(cache_s, 3)},
        "dataset": fingerprint, "train_episodes": train_eps, "val_episodes": val_eps,
        "checkpoint": str(ckpt.latest_checkpoint(run_dir)),
    }
    from storage.atomic import replace_json_atomic

    replace_json_atomic(run_dir / SUMMARY, summary)
    if stream is not None:
        ratio = summary["val_l1_ratio"]
        stream.write(f"done: val L1 {final_val.l1:.4f} (initial {initial_val:.4f}, "
                     f"{'n/a' if ratio is None else f'{100 * ratio:.1f} %'}), validation gripper error "
                     f"{final_val.gripper_mae_mm:.3f} mm, {summary['wall_s']:.0f} s → {run_dir}\n")
    return summary


def run_plan(cfg: TrainConfig, seeds: Sequence[int], on_progress: ProgressFn | None = None, *,
             stream: TextIO | None = sys.stderr) -> list[dict[str, Any]]:
    """One variant over several seeds, in turn: RUN = OUT/seed-<S> for each."""
    if len(set(seeds)) != len(seeds):
        raise ConfigError("seeds", f"repeated seed in {list(seeds)}")
    out = []
    for seed in seeds:
        run = dataclasses.replace(cfg, seed=seed, out=str(Path(cfg.out) / f"seed-{seed}"))
        out.append(run_training(run, on_progress, stream=stream))
    return out


def config_from_checkpoint(path: str | Path) -> tuple[PolicyConfig, dict[str, Any]]:
    files = ckpt.read_checkpoint(path)
    return from_jsonable(PolicyConfig, files.config["policy"]), files.config


def nan_to_none(x: float | None) -> float | None:
    return None if x is None or math.isnan(x) else x
