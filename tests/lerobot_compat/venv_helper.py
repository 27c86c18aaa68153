"""Locate (and optionally build) the cached lerobot 0.6.1 venv and run ``check_dataset.py`` in it."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

HERE = Path(__file__).resolve().parent
STAMP = ".reflex-station-complete"


def venv_dir() -> Path:
    default = Path.home() / ".cache" / "reflex-station" / "lerobot-0.6.1-py312"
    return Path(os.environ.get("REFLEX_LEROBOT_VENV", default))


def venv_python(build: bool) -> Path | None:
    """The venv's python when the venv is complete; with ``build`` run build_venv.sh first.

    Returns None when it is not built (``build=False``). A failed build raises ``RuntimeError`` with
    the script's output tail (the caller decides whether that means "no network").
    """
    python = venv_dir() / "bin" / "python"
    if (venv_dir() / STAMP).is_file() and python.exists():
        return python
    if not build:
        return None
    proc = subprocess.run(["bash", str(HERE / "build_venv.sh")], capture_output=True, text=True, timeout=3000)
    if proc.returncode != 0:
        raise RuntimeError((proc.stdout + proc.stderr)[-3000:])
    return Path(proc.stdout.strip().splitlines()[-1])


def run_check(python: Path, roots: list[Path], *extra: str, timeout: float = 1500) -> dict:
    """Run the check in the venv; returns its JSON summary (``ok`` False with the tail on a crash)."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", SVT_LOG="1")
    env.pop("PYTHONPATH", None)
    proc = subprocess.run([str(python), str(HERE / "check_dataset.py"), *map(str, roots), *extra],
                          capture_output=True, text=True, timeout=timeout, env=env)
    lines = proc.stdout.strip().splitlines()
    try:
        summary = json.loads(lines[-1])
    except (IndexError, ValueError):
        return {"ok": False, "rc": proc.returncode, "tail": (proc.stdout + proc.stderr)[-4000:]}
    summary["rc"] = proc.returncode
    return summary
