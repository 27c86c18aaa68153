"""Determinism check: re-run a fresh reflex controller over a step log's inputs and compare outputs.

The log header carries the controller's config, thresholds and initial opening, so the check needs
only the file. Every logged command (position, effort), state, action, events list and intent latch
must be reproduced exactly (floats compared by ``repr``, i.e. bit for bit); the first difference is
reported with its step and column.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.config_loader import ConfigError, from_mapping
from controller.reflex import ReflexConfig, ReflexController, ReflexOutput, ReflexThresholds
from controller.steplog import StepLogError, StepRecord, read_step_log


class ReplayError(ValueError):
    """The log cannot be replayed at all (missing, empty, malformed, or an invalid header config)."""


@dataclass(frozen=True, slots=True)
class Mismatch:
    """First logged output the replay did not reproduce; ``field`` is the step-log column name."""

    step: int
    field: str
    expected: str
    got: str

    def describe(self) -> str:
        return f"step {self.step}: {self.field} expected {self.expected} got {self.got}"


@dataclass(frozen=True, slots=True)
class ReplayResult:
    path: Path
    steps_total: int
    steps_checked: int
    """Steps reproduced exactly (all of them when ``ok``)."""
    mismatch: Mismatch | None = None

    @property
    def ok(self) -> bool:
        return self.mismatch is None

    def summary(self) -> str:
        if self.mismatch is None:
            return (f"replay OK: {self.steps_checked} of {self.steps_total} steps reproduced exactly "
                    f"({self.path})")
        return (f"replay MISMATCH at {self.mismatch.describe()} "
                f"({self.steps_checked} of {self.steps_total} steps matched before it; {self.path})")


def _float_text(x: float) -> str:
    return repr(float(x))


# (column, logged value, replayed value, formatter): compared in this order, first difference wins.
_CHECKS: tuple[tuple[str, Callable[[StepRecord], Any], Callable[[ReflexOutput], Any],
                     Callable[[Any], str]], ...] = (
    ("cmd_position_mm", lambda r: r.command.position_mm, lambda o: o.command.position_mm, _float_text),
    ("cmd_effort_nm", lambda r: r.command.effort_nm, lambda o: o.command.effort_nm, _float_text),
    ("state", lambda r: r.state, lambda o: o.state.value, str),
    ("action", lambda r: r.action, lambda o: o.action.value, str),
    ("events", lambda r: list(r.events), lambda o: list(o.events), json.dumps),
    ("intent_closed", lambda r: r.intent_closed, lambda o: o.intent_closed, lambda b: str(bool(b)).lower()),
)  # fmt: skip


def build_controller(header_reflex: dict[str, Any], header_thresholds: dict[str, Any],
                     initial_opening_mm: float) -> ReflexController:
    """Fresh controller from a log header's mappings (``ConfigError`` names a bad field)."""
    config = from_mapping(ReflexConfig, header_reflex, "reflex_config")
    thresholds = from_mapping(ReflexThresholds, header_thresholds, "thresholds")
    return ReflexController(config, thresholds, initial_opening_mm)


def compare_step(record: StepRecord, output: ReflexOutput) -> Mismatch | None:
    for column, logged, replayed, fmt in _CHECKS:
        expected, got = fmt(logged(record)), fmt(replayed(output))
        if expected != got:
            return Mismatch(record.step, column, expected, got)
    return None


def replay_records(controller: ReflexController, records: list[StepRecord],
                   path: Path = Path("<memory>")) -> ReplayResult:
    """Step ``controller`` over ``records`` (inputs) and compare with their logged outputs."""
    for i, record in enumerate(records):
        if record.step != i:
            raise ReplayError(f"{path}: step log is not contiguous: record {i} has step {record.step}")
        try:
            output = controller.step(record.metrics, record.intent, record.gripper, record.t_s)
        except Exception as exc:  # the logged run produced an output here, so this is a divergence
            got = f"{type(exc).__name__}: {exc}"
            return ReplayResult(path, len(records), i, Mismatch(record.step, "exception", "an output", got))
        mismatch = compare_step(record, output)
        if mismatch is not None:
            return ReplayResult(path, len(records), i, mismatch)
    return ReplayResult(path, len(records), len(records))


def replay_log(path: str | Path) -> ReplayResult:
    """Replay the step log at ``path``. ``ReplayError`` when it cannot be replayed at all."""
    path = Path(path)
    try:
        header, records = read_step_log(path)
    except StepLogError as exc:
        raise ReplayError(str(exc)) from None
    if not records:
        raise ReplayError(f"{path}: step log has a header but no steps")
    try:
        controller = build_controller(dict(header.reflex_config), dict(header.thresholds),
                                      header.initial_opening_mm)
    except ConfigError as exc:
        raise ReplayError(f"{path}: line 1: header config is invalid: {exc}") from None
    return replay_records(controller, records, path)
