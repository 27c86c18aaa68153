"""Per-step record of the control loop and its self-contained CSV log.

File layout (``v1``)::

    # reflex-station-steplog v1 {"reflex_config": {...}, "thresholds": {...}, ...}
    step,t_s,tick_start_s,...          <- CSV header row (``COLUMNS``)
    0,12.5,12.5,...                    <- one row per control step

The first line carries everything needed to rebuild the controller (its config, thresholds and initial
opening), so ``reflex-station replay LOG`` needs nothing but the file. Floats are written with
``repr`` and therefore read back bit-identically; ``events`` and ``*_error`` cells are JSON.

``StepLogWriter`` formats and writes on its own thread, fed by an unbounded queue: the loop only
enqueues a record and never waits for the disk.
"""

from __future__ import annotations

import csv
import json
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from controller.types import (
    ControlMode,
    GripperCommand,
    GripperState,
    OperatorIntent,
    SideMetrics,
    TactileMetrics,
)

MAGIC = "# reflex-station-steplog"
VERSION = "v1"


class StepLogError(ValueError):
    """A step log is missing, truncated or malformed (the message names the line)."""


@dataclass(frozen=True, slots=True)
class StepRecord:
    """Everything one control step consumed and produced, plus its wall-clock timing.

    Timing fields are on the loop's injected monotonic clock: ``tick_start_s`` when the tick began,
    ``deadline_s`` when it was scheduled (equal to ``tick_start_s`` for unpaced ``run_steps``),
    ``compute_s`` the time spent reading inputs, stepping the controller and actuating,
    ``period_s`` since the previous tick's start (NaN on the first), ``loop_hz`` the moving-average
    loop frequency (NaN until a period is known) and ``overruns`` the cumulative overrun count.
    ``state`` and ``action`` are the controller's enum values as strings.
    """

    step: int
    t_s: float
    tick_start_s: float
    deadline_s: float
    compute_s: float
    period_s: float
    loop_hz: float
    overruns: int
    metrics: TactileMetrics
    intent: OperatorIntent
    gripper: GripperState
    command: GripperCommand
    state: str
    action: str
    events: tuple[str, ...]
    intent_closed: bool


@dataclass(frozen=True)
class StepLogHeader:
    """Self-description of a log: plain mappings of the controller config (``to_mapping`` output)."""

    reflex_config: Mapping[str, Any]
    thresholds: Mapping[str, Any]
    initial_opening_mm: float
    loop_config: Mapping[str, Any] | None = None
    meta: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(
            {
                "reflex_config": dict(self.reflex_config),
                "thresholds": dict(self.thresholds),
                "initial_opening_mm": self.initial_opening_mm,
                "loop_config": None if self.loop_config is None else dict(self.loop_config),
                "meta": dict(self.meta),
            },
            sort_keys=True,
        )

    @classmethod
    def from_json(cls, text: str) -> StepLogHeader:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise StepLogError(f"line 1: header JSON is invalid ({exc.msg} at column {exc.colno})") from None
        if not isinstance(data, dict):
            raise StepLogError("line 1: header JSON must be an object")
        for key in ("reflex_config", "thresholds"):
            if not isinstance(data.get(key), dict):
                raise StepLogError(f"line 1: header lacks the '{key}' object")
        opening = data.get("initial_opening_mm")
        if isinstance(opening, bool) or not isinstance(opening, int | float):
            raise StepLogError("line 1: header lacks a numeric 'initial_opening_mm'")
        loop_config = data.get("loop_config")
        if loop_config is not None and not isinstance(loop_config, dict):
            raise StepLogError("line 1: header 'loop_config' must be an object or null")
        meta = data.get("meta", {})
        if not isinstance(meta, dict):
            raise StepLogError("line 1: header 'meta' must be an object")
        return cls(data["reflex_config"], data["thresholds"], float(opening), loop_config, meta)


# --- cell codecs ------------------------------------------------------------------------------------


def _f(value: float) -> str:
    return repr(float(value))


def _b(value: bool) -> str:
    return "true" if value else "false"


def _parse_float(cell: str) -> float:
    return float(cell)


def _parse_int(cell: str) -> int:
    return int(cell)


def _parse_bool(cell: str) -> bool:
    if cell == "true":
        return True
    if cell == "false":
        return False
    raise ValueError(f"expected true or false, got {cell!r}")


def _parse_error(cell: str) -> str | None:
    value = json.loads(cell)
    if value is not None and not isinstance(value, str):
        raise ValueError("expected a JSON string or null")
    return value


def _parse_events(cell: str) -> tuple[str, ...]:
    value = json.loads(cell)
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ValueError("expected a JSON array of strings")
    return tuple(value)


def _parse_mode(cell: str) -> ControlMode:
    return ControlMode(cell)


_SIDE_FIELDS: tuple[tuple[str, Callable[[str], Any]], ...] = (
    ("fn", _parse_float),
    ("contact_area", _parse_float),
    ("cop_x", _parse_float),
    ("cop_y", _parse_float),
    ("shear_x_px", _parse_float),
    ("shear_y_px", _parse_float),
    ("shear_change_px", _parse_float),
    ("slip", _parse_bool),
    ("seq", _parse_int),
    ("t_s", _parse_float),
    ("error", _parse_error),
)

# Derived cells are written for people reading the CSV; the reader checks they parse, then ignores
# them because they are recomputed from the stored inputs.
_DERIVED = frozenset({"fn_min", "left_shear_mag_px", "right_shear_mag_px"})


def _side_columns(prefix: str) -> tuple[str, ...]:
    names = [f"{prefix}_{name}" for name, _ in _SIDE_FIELDS]
    names.insert(7, f"{prefix}_shear_mag_px")  # next to the shear components
    return tuple(names)


COLUMNS: tuple[str, ...] = (
    "step", "t_s", "tick_start_s", "deadline_s", "compute_s", "period_s", "loop_hz", "overruns",
    "state", "action", "events", "intent_closed", "cmd_position_mm", "cmd_effort_nm",
    "fn_min", *_side_columns("left"), *_side_columns("right"),
    "intent_mode", "intent_leader_gripper_mm", "intent_manual_steps", "intent_rearm",
    "gripper_opening_mm", "gripper_effort_nm", "gripper_t_s",
)  # fmt: skip


def _side_cells(m: SideMetrics) -> list[str]:
    return [
        _f(m.fn), _f(m.contact_area), _f(m.cop_x), _f(m.cop_y), _f(m.shear_x_px), _f(m.shear_y_px),
        _f(m.shear_change_px), _f(m.shear_mag_px), _b(m.slip), str(int(m.seq)), _f(m.t_s),
        json.dumps(m.error),
    ]  # fmt: skip


def record_to_row(r: StepRecord) -> list[str]:
    """CSV cells of ``r`` in ``COLUMNS`` order."""
    return [
        str(int(r.step)), _f(r.t_s), _f(r.tick_start_s), _f(r.deadline_s), _f(r.compute_s),
        _f(r.period_s), _f(r.loop_hz), str(int(r.overruns)),
        str(r.state), str(r.action), json.dumps(list(r.events)), _b(r.intent_closed),
        _f(r.command.position_mm), _f(r.command.effort_nm),
        _f(r.metrics.fn_min), *_side_cells(r.metrics.left), *_side_cells(r.metrics.right),
        r.intent.mode.value, _f(r.intent.leader_gripper_mm), str(int(r.intent.manual_steps)),
        _b(r.intent.rearm),
        _f(r.gripper.opening_mm), _f(r.gripper.effort_nm), _f(r.gripper.t_s),
    ]  # fmt: skip


_PARSERS: dict[str, Callable[[str], Any]] = {
    "step": _parse_int, "overruns": _parse_int, "intent_manual_steps": _parse_int,
    "state": str, "action": str, "events": _parse_events,
    "intent_closed": _parse_bool, "intent_rearm": _parse_bool, "intent_mode": _parse_mode,
}  # fmt: skip
for _side in ("left", "right"):
    for _name, _parser in _SIDE_FIELDS:
        _PARSERS[f"{_side}_{_name}"] = _parser


def row_to_record(row: list[str], line: int) -> StepRecord:
    """Parse one CSV row; ``StepLogError`` names ``line`` and the offending column."""
    if len(row) != len(COLUMNS):
        raise StepLogError(f"line {line}: expected {len(COLUMNS)} columns, got {len(row)}")
    v: dict[str, Any] = {}
    for name, cell in zip(COLUMNS, row, strict=True):
        parser = _PARSERS.get(name, _parse_float)
        try:
            v[name] = parser(cell)
        except (ValueError, TypeError) as exc:
            reason = str(exc) if parser not in (_parse_float, _parse_int) else "not a number"
            raise StepLogError(
                f"line {line}: column '{name}' has unparsable value {cell!r} ({reason})"
            ) from None

    def side(prefix: str) -> SideMetrics:
        return SideMetrics(*(v[f"{prefix}_{name}"] for name, _ in _SIDE_FIELDS))

    return StepRecord(
        step=v["step"], t_s=v["t_s"], tick_start_s=v["tick_start_s"], deadline_s=v["deadline_s"],
        compute_s=v["compute_s"], period_s=v["period_s"], loop_hz=v["loop_hz"], overruns=v["overruns"],
        metrics=TactileMetrics(side("left"), side("right")),
        intent=OperatorIntent(v["intent_mode"], v["intent_leader_gripper_mm"], v["intent_manual_steps"],
                              v["intent_rearm"]),
        gripper=GripperState(v["gripper_opening_mm"], v["gripper_effort_nm"], v["gripper_t_s"]),
        command=GripperCommand(v["cmd_position_mm"], v["cmd_effort_nm"]),
        state=v["state"], action=v["action"], events=v["events"], intent_closed=v["intent_closed"],
    )  # fmt: skip


def header_line(header: StepLogHeader) -> str:
    return f"{MAGIC} {VERSION} {header.to_json()}\n"


def read_step_log(path: str | Path) -> tuple[StepLogHeader, list[StepRecord]]:
    """Read a whole log. Raises ``StepLogError`` (with the line number) for any defect."""
    path = Path(path)
    try:
        fh = path.open("r", encoding="utf-8", newline="")
    except FileNotFoundError:
        raise StepLogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise StepLogError(f"{path}: is a directory, not a step log") from None
    except OSError as exc:
        raise StepLogError(f"{path}: cannot open ({exc.strerror or exc})") from None
    try:
        with fh:
            return _read(fh, path)
    except UnicodeDecodeError:
        raise StepLogError(f"{path}: not a text file (invalid UTF-8)") from None


def _read(fh: TextIO, path: Path) -> tuple[StepLogHeader, list[StepRecord]]:
    first = fh.readline()
    if not first:
        raise StepLogError(f"{path}: empty file, not a step log")
    prefix = f"{MAGIC} "
    if not first.startswith(prefix):
        raise StepLogError(f"{path}: line 1: not a reflex-station step log (missing '{MAGIC}' header)")
    version, _, payload = first[len(prefix):].partition(" ")
    if version != VERSION:
        raise StepLogError(f"{path}: line 1: unsupported step log version {version!r} (expected {VERSION})")
    try:
        header = StepLogHeader.from_json(payload)
    except StepLogError as exc:
        raise StepLogError(f"{path}: {exc}") from None
    reader = csv.reader(fh)
    try:
        columns = next(reader, None)
        if columns is None:
            raise StepLogError(f"{path}: line 2: missing CSV column header")
        if tuple(columns) != COLUMNS:
            missing = [c for c in COLUMNS if c not in columns]
            extra = [c for c in columns if c not in COLUMNS]
            if missing:
                detail = f"missing {missing[:3]}"
            else:
                detail = f"unexpected {extra[:3]}" if extra else "wrong order"
            raise StepLogError(f"{path}: line 2: CSV column header does not match v1 ({detail})")
        records: list[StepRecord] = []
        for row in reader:
            line = reader.line_num + 1  # +1 for the JSON header line read before the csv reader
            if not row:
                continue
            try:
                records.append(row_to_record(row, line))
            except StepLogError as exc:
                raise StepLogError(f"{path}: {exc}") from None
    except csv.Error as exc:
        raise StepLogError(f"{path}: line {reader.line_num + 1}: malformed CSV ({exc})") from None
    return header, records


_STOP = object()


class StepLogWriter:
    """Appends ``StepRecord`` rows to a CSV log from a background thread.

    ``write`` only enqueues (unbounded ``SimpleQueue``: ``put`` never blocks), so the control loop is
    never delayed by formatting or the disk. Rows are flushed every ``flush_interval_s`` and on
    ``close``. The file and its header are created synchronously in the constructor, so an unwritable
    path fails at start-up rather than silently at 25 Hz. A write error on the thread is kept in
    ``error`` (later rows are discarded) and raised by ``close``.
    """

    def __init__(self, path: str | Path, header: StepLogHeader, flush_interval_s: float = 0.5) -> None:
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("w", encoding="utf-8", newline="")
        self._fh.write(header_line(header))
        self._csv = csv.writer(self._fh, lineterminator="\n")
        self._csv.writerow(COLUMNS)
        self._fh.flush()
        self._flush_interval_s = flush_interval_s
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._written = 0
        self._error: BaseException | None = None
        self._closed = False
        self._close_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="steplog-writer", daemon=True)
        self._thread.start()

    @property
    def written(self) -> int:
        """Rows written to the file so far (not necessarily flushed)."""
        return self._written

    @property
    def error(self) -> BaseException | None:
        return self._error

    @property
    def native_id(self) -> int | None:
        """OS thread id of the writer thread (to adjust its scheduling)."""
        return self._thread.native_id

    def write(self, record: StepRecord) -> None:
        """Enqueue ``record``; never blocks. Ignored after ``close``."""
        if not self._closed:
            self._queue.put(record)

    def write_many(self, records: Iterable[StepRecord]) -> None:
        for record in records:
            self.write(record)

    def _run(self) -> None:
        # The writer's own flush timer is wall-clock I/O housekeeping, not control logic.
        last_flush = time.monotonic()
        dirty = False
        while True:
            try:
                item = self._queue.get(timeout=self._flush_interval_s)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None and self._error is None:
                try:
                    self._csv.writerow(record_to_row(item))
                    self._written += 1
                    dirty = True
                except Exception as exc:  # keep the thread alive so the queue keeps draining
                    self._error = exc
            now = time.monotonic()
            if dirty and now - last_flush >= self._flush_interval_s and self._error is None:
                try:
                    self._fh.flush()
                except OSError as exc:
                    self._error = exc
                last_flush, dirty = now, False

    def close(self) -> None:
        """Write everything queued, flush and close the file. Idempotent; raises a deferred error."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            self._queue.put(_STOP)
            self._thread.join()
            try:
                self._fh.flush()
            except OSError as exc:
                self._error = self._error or exc
            finally:
                self._fh.close()
        if self._error is not None:
            raise StepLogError(f"{self.path}: writing the step log failed: {self._error}") from self._error

    def __enter__(self) -> StepLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def floats_identical(a: float, b: float) -> bool:
    """Exact equality that also treats NaN as equal to NaN (the log stores NaN timing cells)."""
    return a == b or (math.isnan(a) and math.isnan(b))
