"""Reading a job's progress: JSONL files its child appends (``RUN/progress.jsonl``) and lerobot's log.

``ProgressTail`` follows a set of JSONL files incrementally (only complete lines: a line being
written is read on the next poll), so polling a long run costs only its new bytes. ``summarize``
turns the latest record of each file into the job's progress: step and total over every file (one
per seed for a multi-seed training), the newest record's metrics, and an ETA.
``parse_lerobot_line`` reads ``lerobot-train``'s periodic log line into the same record shape.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RESERVED = ("step", "total_steps", "eta_s", "wall_s", "seed")


@dataclass
class _FileState:
    offset: int = 0
    latest: dict[str, Any] | None = None


@dataclass
class ProgressTail:
    """Incremental reader of JSONL progress files; ``poll`` returns the new records."""

    files: list[Path]
    _state: dict[Path, _FileState] = field(default_factory=dict)

    def poll(self) -> list[dict[str, Any]]:
        new: list[dict[str, Any]] = []
        for path in self.files:
            state = self._state.setdefault(path, _FileState())
            try:
                with path.open("rb") as fh:
                    fh.seek(state.offset)
                    chunk = fh.read()
            except FileNotFoundError:
                continue
            end = chunk.rfind(b"\n")
            if end < 0:
                continue
            state.offset += end + 1
            for line in chunk[: end + 1].splitlines():
                record = _record(line)
                if record is not None:
                    state.latest = record
                    new.append(record)
        return new

    def latest(self) -> list[dict[str, Any]]:
        return [s.latest for s in self._state.values() if s.latest is not None]


def _record(line: bytes) -> dict[str, Any] | None:
    try:
        value = json.loads(line)
    except ValueError:
        return None  # a torn or foreign line: progress is advisory, the log keeps everything
    if not isinstance(value, dict) or not isinstance(value.get("step"), int | float):
        return None
    return value


def read_all(files: Iterable[Path], limit: int = 5000) -> list[dict[str, Any]]:
    """Every record of ``files`` (for the loss curve), evenly thinned to at most ``limit``."""
    records: list[dict[str, Any]] = []
    for path in files:
        try:
            lines = path.read_bytes().splitlines()
        except FileNotFoundError:
            continue
        records += [r for r in map(_record, lines) if r is not None]
    if len(records) > limit:
        stride = math.ceil(len(records) / limit)
        records = records[::stride] + ([records[-1]] if (len(records) - 1) % stride else [])
    return records


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def summarize(latest: list[dict[str, Any]], total_steps: int) -> dict[str, Any] | None:
    """The job's progress from the newest record of each progress file (None before the first)."""
    if not latest:
        return None
    step = int(sum(int(r["step"]) for r in latest))
    # A kind that cannot know its total before it runs (an experiment from a plan file) writes it.
    recorded = sum(int(r["total_steps"]) for r in latest if _finite(r.get("total_steps")) is not None)
    total = max(int(total_steps), recorded, step, 1)
    newest = max(latest, key=lambda r: (_finite(r.get("wall_s")) or 0.0, int(r["step"])))
    metrics = {
        k: _finite(v)
        for k, v in newest.items()
        if k not in RESERVED and (v is None or _finite(v) is not None)
    }
    wall_s = sum(_finite(r.get("wall_s")) or 0.0 for r in latest)
    eta_s: float | None
    if step >= total:
        eta_s = 0.0
    elif len(latest) == 1 and _finite(newest.get("eta_s")) is not None:
        eta_s = _finite(newest.get("eta_s"))
    elif step > 0 and wall_s > 0:
        eta_s = (total - step) * wall_s / step  # the rate so far over every seed
    else:
        eta_s = None
    return {
        "step": step,
        "total_steps": total,
        "fraction": round(step / total, 6),
        "eta_s": eta_s,
        "wall_s": wall_s,
        "seed": newest.get("seed"),
        "metrics": metrics,
    }


# lerobot 0.6.1 logs one line every --log_freq steps, e.g.
# "INFO 2026-12-17 14:40:01 ot_train.py:361 step:2 smpl:4 ep:0 epch:0.18 loss:62.151 grdn:1012.2
#  lr:1.0e-05 updt_s:2.043 data_s:0.411". Values may carry K/M/B suffixes (step:1K).
_LEROBOT_STEP = re.compile(r"\bstep:(\S+)\s+smpl:")
_FIELD = re.compile(r"(?<!\S)([a-z_]+):(-?[0-9.]+(?:e[-+]?\d+)?[KMBT]?)(?=\s|$)")
_SUFFIX = {"K": 1e3, "M": 1e6, "B": 1e9, "T": 1e12}
_NAMES = {
    "loss": "loss",
    "grdn": "grad_norm",
    "lr": "lr",
    "updt_s": "update_s",
    "data_s": "data_s",
    "epch": "epoch",
    "smpl": "samples",
    "ep": "episodes",
}


def _number(text: str) -> float:
    if text and text[-1] in _SUFFIX:
        return float(text[:-1]) * _SUFFIX[text[-1]]
    return float(text)


def parse_lerobot_line(line: str) -> dict[str, Any] | None:
    """A progress record (``step`` plus metrics) from one ``lerobot-train`` log line, else None."""
    if not _LEROBOT_STEP.search(line):
        return None
    values: dict[str, Any] = {}
    for name, text in _FIELD.findall(line):
        try:
            values[name] = _number(text)
        except ValueError:
            continue
    if "step" not in values:
        return None
    record: dict[str, Any] = {"step": round(values.pop("step"))}
    for short, value in values.items():
        record[_NAMES.get(short, short)] = value
    return record
