"""Checkpoint layout (``/work/contracts.md``): RUN/checkpoints/step-XXXXXXXX/ with

* ``model.safetensors``: the ACT weights;
* ``config.json``: ``{"policy": PolicyConfig, "train": TrainConfig, "format": ..., "parameters": N}``;
* ``normalization.json``: state/action/image mean and std (``policy.data.Normalization``);
* ``dataset.json``: the dataset fingerprint plus the train/validation episodes;
* ``train_state.pt``: step, optimizer, torch/CUDA/NumPy RNG states, log window, for ``--resume``.

A checkpoint is written into a hidden temporary directory and renamed into place, then
``checkpoints/latest`` (a text file naming it) is replaced atomically, so a kill at any moment leaves
the previous checkpoint and ``latest`` intact.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from storage.atomic import fsync_dir, replace_bytes_atomic

FORMAT = "reflex-station-act-checkpoint"
FORMAT_VERSION = 1
CHECKPOINTS = "checkpoints"
LATEST = "latest"


class CheckpointError(ValueError):
    pass


def step_dir_name(step: int) -> str:
    return f"step-{step:08d}"


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def save_checkpoint(run_dir: Path, step: int, *, model: torch.nn.Module, config: dict[str, Any],
                    normalization: dict[str, Any], dataset: dict[str, Any], train_state: dict[str, Any],
                    keep: int = 0) -> Path:
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / step_dir_name(step)
    tmp = root / f".{final.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(tmp / "model.safetensors"), metadata={"format": FORMAT, "step": str(step)})
    _write_json(tmp / "config.json", {"format": FORMAT, "format_version": FORMAT_VERSION, "step": step,
                                      **config})
    _write_json(tmp / "normalization.json", normalization)
    _write_json(tmp / "dataset.json", dataset)
    torch.save(train_state, tmp / "train_state.pt")
    for f in tmp.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    fsync_dir(tmp)
    if final.exists():  # the same step again (a resumed run re-reaching it): replace it whole
        old = root / f".{final.name}.old-{os.getpid()}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    fsync_dir(root)
    replace_bytes_atomic(root / LATEST, (final.name + "\n").encode())
    if keep > 0:
        done = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step-"))
        for old in done[:-keep]:
            if old != final:
                shutil.rmtree(old, ignore_errors=True)
    return final


def latest_checkpoint(run_dir: Path) -> Path | None:
    marker = Path(run_dir) / CHECKPOINTS / LATEST
    if not marker.is_file():
        return None
    path = marker.parent / marker.read_text().strip()
    return path if (path / "model.safetensors").is_file() else None


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint dir, or a run dir (→ its ``checkpoints/latest``)."""
    p = Path(path)
    if (p / "model.safetensors").is_file() and (p / "config.json").is_file():
        return p
    latest = latest_checkpoint(p)
    if latest is None:
        raise CheckpointError(f"{p} is neither a checkpoint directory nor a run with checkpoints/latest")
    return latest


@dataclass(frozen=True)
class CheckpointFiles:
    path: Path
    config: dict[str, Any]
    normalization: dict[str, Any]
    dataset: dict[str, Any]

    def weights(self, device: str = "cpu") -> dict[str, torch.Tensor]:
        return load_file(str(self.path / "model.safetensors"), device=device)

    def train_state(self) -> dict[str, Any]:
        return torch.load(self.path / "train_state.pt", map_location="cpu", weights_only=True)


def read_checkpoint(path: str | Path) -> CheckpointFiles:
    p = resolve_checkpoint(path)
    try:
        config = json.loads((p / "config.json").read_text())
        normalization = json.loads((p / "normalization.json").read_text())
        dataset = json.loads((p / "dataset.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint {p} is unreadable: {exc}") from exc
    if config.get("format") != FORMAT:
        raise CheckpointError(f"{p}/config.json is not a {FORMAT}")
    return CheckpointFiles(p, config, normalization, dataset)
