"""CSV step log (exact round trip, clear errors) and the replay determinism check on a real run."""

from __future__ import annotations

import csv
import io
import math
import time
from pathlib import Path

import pytest

from controller.config_loader import to_mapping
from controller.loop import ControlLoop, LoopConfig, header_for
from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds
from controller.replay import ReplayError, replay_log
from controller.steplog import (
    COLUMNS,
    StepLogError,
    StepLogHeader,
    StepLogWriter,
    StepRecord,
    read_step_log,
    record_to_row,
)
from controller.types import (
    ControlMode,
    GripperCommand,
    GripperState,
    NoiseStats,
    OperatorIntent,
    SensorNoise,
    SideMetrics,
    TactileMetrics,
)

PERIOD = 0.04


class SimClock:
    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> float:
        return self.ns / 1e9

    def advance(self, dt_s: float) -> None:
        self.ns += round(dt_s * 1e9)


class Script:
    """Scripted grasp: leader closes at step 5 (close → onset → hold), slip at 60-62, opens at 90.

    A toy plant closes the loop: contact starts below 60 mm and F_n grows 1 per mm of squeeze; the
    gripper slews at most 5 mm per step. Time advances one period per actuation (simulator style).
    """

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self.k = -1
        self.opening_mm = 70.0

    def _side(self, fn: float, squeeze: float, change: float, cop: float) -> SideMetrics:
        return SideMetrics(fn=fn, contact_area=min(1.0, 0.05 * squeeze), cop_x=cop, cop_y=-0.1 * cop,
                           shear_x_px=0.1 * squeeze, shear_y_px=-0.05 * squeeze, shear_change_px=change,
                           slip=change > 0.3, seq=self.k, t_s=self.clock())

    def tactile(self) -> TactileMetrics:
        self.k += 1
        squeeze = max(0.0, 60.0 - self.opening_mm)
        change = 1.2 if 60 <= self.k < 63 else 0.013
        return TactileMetrics(self._side(squeeze / 3, squeeze, change, 0.021),
                              self._side(1.1 * squeeze / 3, squeeze, 0.017, -0.03))

    def intent(self) -> OperatorIntent:
        return OperatorIntent(ControlMode.REFLEX, 10.0 if 5 <= self.k < 90 else 60.0)

    def gripper(self) -> GripperState:
        return GripperState(self.opening_mm, 0.2, self.clock())

    def actuate(self, command: GripperCommand) -> None:
        self.opening_mm += max(-5.0, min(5.0, command.position_mm - self.opening_mm))
        self.clock.advance(PERIOD)


def noisy_thresholds(config: ReflexConfig) -> ReflexThresholds:
    def noise(p99: float) -> SensorNoise:
        stats = NoiseStats(0.01, 0.02, p99)
        return SensorNoise(stats, stats, stats, stats, NoiseStats(0.01, 0.03, p99))

    return ReflexThresholds.from_noise(config, noise(0.1234567), noise(0.1111111))


def logged_run(path: Path, steps: int = 100) -> list[StepRecord]:
    clock = SimClock()
    script = Script(clock)
    config = ReflexConfig()
    controller = ReflexController(config, noisy_thresholds(config), initial_opening_mm=70.0)
    loop = ControlLoop(LoopConfig(log_path=path, realtime=False, spin_s=0.0), controller,
                       tactile=script.tactile, intent=script.intent, gripper=script.gripper,
                       actuate=script.actuate, clock=clock, sleep=lambda _s: None)
    with loop:
        return loop.run_steps(steps)


def odd_record(step: int) -> StepRecord:
    weird = (0.1 + 0.2, 1e-300, 5e-324, -0.0, 1 / 3, 2.0**60 + 0.5, math.pi)
    left = SideMetrics(weird[0], weird[1], weird[2], weird[3], weird[4], weird[5], weird[6], True, 7,
                       123456.789012345678)
    right = SideMetrics.failed('camera "R" timed out, retrying\nafter reset', seq=-1, t_s=1.5)
    return StepRecord(
        step=step, t_s=1.0000000000000002, tick_start_s=1.0000000000000002, deadline_s=1.0,
        compute_s=2.220446049250313e-16, period_s=math.nan, loop_hz=math.inf, overruns=3,
        metrics=TactileMetrics(left, right),
        intent=OperatorIntent(ControlMode.MANUAL, 12.345678901234567, manual_steps=-2, rearm=True),
        gripper=GripperState(33.300000000000004, -0.1, 0.9999999999999999),
        command=GripperCommand(0.30000000000000004, 1.0),
        state="holding", action="slip_tighten", events=("slip", "fault:stale, frame", 'quote"d'),
        intent_closed=True,
    )  # fmt: skip


def header() -> StepLogHeader:
    config = ReflexConfig()
    return header_for(ReflexController(config, noisy_thresholds(config)), LoopConfig())


# --- round trip -------------------------------------------------------------------------------------


def test_log_round_trip_is_bit_exact_for_floats_strings_and_nan(tmp_path):
    path = tmp_path / "odd.csv"
    records = [odd_record(0), odd_record(1)]
    with StepLogWriter(path, header()) as writer:
        writer.write_many(records)
    got_header, got = read_step_log(path)
    assert got_header == header()
    assert len(got) == 2
    for a, b in zip(records, got, strict=True):
        assert record_to_row(a) == record_to_row(b)
        assert math.isnan(b.period_s) and b.loop_hz == math.inf
        assert b.metrics.left == a.metrics.left  # no NaN on this side: plain dataclass equality
        assert math.copysign(1.0, b.metrics.left.cop_y) == -1.0  # -0.0 survives
        assert b.metrics.right.error == a.metrics.right.error and not b.metrics.right.valid
        assert (b.intent, b.gripper, b.command, b.events, b.state, b.action, b.intent_closed) == \
            (a.intent, a.gripper, a.command, a.events, a.state, a.action, a.intent_closed)


def test_header_rebuilds_the_exact_controller_config(tmp_path):
    path = tmp_path / "log.csv"
    logged_run(path, steps=3)
    got, _ = read_step_log(path)
    config = ReflexConfig()
    assert got.reflex_config == to_mapping(config)
    assert got.thresholds == to_mapping(noisy_thresholds(config))
    assert got.initial_opening_mm == 70.0
    assert got.loop_config is not None and got.loop_config["period_s"] == PERIOD
    first_line = path.read_text().splitlines()[0]
    assert first_line.startswith("# reflex-station-steplog v1 {")
    assert path.read_text().splitlines()[1].split(",") == list(COLUMNS)


def test_writer_flushes_periodically_without_close(tmp_path):
    path = tmp_path / "live.csv"
    writer = StepLogWriter(path, header(), flush_interval_s=0.05)
    try:
        assert read_step_log(path)[1] == []  # header is on disk at once, no rows yet
        writer.write(odd_record(0))
        deadline = time.monotonic() + 20.0
        records = []
        while time.monotonic() < deadline and not records:
            time.sleep(0.02)
            records = read_step_log(path)[1]
        assert [r.step for r in records] == [0]
        assert writer.written == 1
    finally:
        writer.close()


def test_writer_error_is_deferred_to_close_and_does_not_kill_the_thread(tmp_path):
    path = tmp_path / "bad.csv"
    writer = StepLogWriter(path, header())
    writer.write(odd_record(0))
    writer.write(object())  # type: ignore[arg-type]  # cannot be formatted
    writer.write(odd_record(2))
    with pytest.raises(StepLogError, match="writing the step log failed"):
        writer.close()
    _, records = read_step_log(path)
    assert [r.step for r in records] == [0]  # rows after the failure are discarded


# --- malformed logs ---------------------------------------------------------------------------------


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("".join(line + "\n" for line in lines))
    return path


def good_lines(tmp_path: Path, steps: int = 5) -> list[str]:
    path = tmp_path / "good.csv"
    logged_run(path, steps=steps)
    return path.read_text().splitlines()


def test_missing_and_empty_logs_are_step_log_errors(tmp_path):
    with pytest.raises(StepLogError, match="no such file"):
        read_step_log(tmp_path / "nope.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(StepLogError, match="empty file"):
        read_step_log(tmp_path / "empty.csv")
    with pytest.raises(StepLogError, match="directory"):
        read_step_log(tmp_path)


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda lines: ["step,t_s", *lines[1:]], r"line 1: not a reflex-station step log"),
    (lambda lines: ["# reflex-station-steplog v9 {}", *lines[1:]], r"line 1: unsupported step log version"),
    (lambda lines: ["# reflex-station-steplog v1 {not json", *lines[1:]], r"line 1: header JSON is invalid"),
    (lambda lines: ['# reflex-station-steplog v1 {"thresholds": {}}', *lines[1:]],
     r"line 1: header lacks the 'reflex_config'"),
    (lambda lines: lines[:1], r"line 2: missing CSV column header"),
    (lambda lines: [lines[0], lines[1].replace("cmd_position_mm", "cmd_pos"), *lines[2:]],
     r"line 2: CSV column header does not match"),
    (lambda lines: [*lines[:4], lines[4] + ",extra", *lines[5:]], r"line 5: expected \d+ columns, got \d+"),
    (lambda lines: [*lines[:3], lines[3].replace(",", ",,", 1).rsplit(",", 2)[0], *lines[4:]],
     r"line 4: expected \d+ columns"),
])  # fmt: skip
def test_malformed_logs_name_the_line(tmp_path, mutate, message):
    path = write_lines(tmp_path / "bad.csv", mutate(good_lines(tmp_path)))
    with pytest.raises(StepLogError, match=message):
        read_step_log(path)


def test_unparsable_number_names_line_and_column(tmp_path):
    lines = good_lines(tmp_path)
    cells = next(csv.reader([lines[4]]))
    cells[COLUMNS.index("gripper_opening_mm")] = "12.3mm"
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="").writerow(cells)
    lines[4] = buffer.getvalue()
    path = write_lines(tmp_path / "bad.csv", lines)
    expected = r"line 5: column 'gripper_opening_mm' has unparsable value '12\.3mm'"
    with pytest.raises(StepLogError, match=expected):
        read_step_log(path)


def test_bad_boolean_and_enum_cells_are_rejected(tmp_path):
    lines = good_lines(tmp_path)
    for column, value in (("left_slip", "yes"), ("intent_mode", "autopilot")):
        cells = next(csv.reader([lines[2]]))
        cells[COLUMNS.index(column)] = value
        out = tmp_path / f"bad_{column}.csv"
        with out.open("w", newline="") as fh:
            fh.write("\n".join(lines[:2]) + "\n")
            csv.writer(fh, lineterminator="\n").writerow(cells)
        with pytest.raises(StepLogError, match=rf"line 3: column '{column}'"):
            read_step_log(out)


# --- replay -----------------------------------------------------------------------------------------


def test_replay_reproduces_a_real_logged_close_hold_slip_release_run(tmp_path):
    path = tmp_path / "run.csv"
    records = logged_run(path, steps=100)
    visited = [r.state for r in records]
    for state in ("idle", "closing", "holding", "slip_correction", "releasing"):
        assert state in visited
    assert visited[-1] == "idle"  # released and back open
    assert visited.index("closing") < visited.index("holding") < visited.index("slip_correction") \
        < visited.index("releasing")
    assert any("onset" in r.events for r in records) and any("released" in r.events for r in records)
    _, logged = read_step_log(path)
    assert [record_to_row(r) for r in logged] == [record_to_row(r) for r in records]

    result = replay_log(path)
    assert result.ok, result.summary()
    assert result.steps_checked == result.steps_total == 100
    assert "replay OK: 100 of 100" in result.summary()


def tamper(path: Path, step: int, column: str, transform) -> None:
    lines = path.read_text().splitlines(keepends=True)
    rows = list(csv.reader(lines[1:]))
    row = rows[1 + step]
    assert row[0] == str(step)
    row[COLUMNS.index(column)] = transform(row[COLUMNS.index(column)])
    with path.open("w", newline="") as fh:
        fh.write(lines[0])
        csv.writer(fh, lineterminator="\n").writerows(rows)


def test_replay_detects_a_tampered_command_with_its_step(tmp_path):
    path = tmp_path / "run.csv"
    records = logged_run(path, steps=100)
    tamper(path, 40, "cmd_position_mm", lambda cell: repr(float(cell) + 1e-9))
    result = replay_log(path)
    assert not result.ok
    assert (result.mismatch.step, result.mismatch.field) == (40, "cmd_position_mm")
    assert result.mismatch.got == repr(records[40].command.position_mm)
    assert result.steps_checked == 40
    assert "step 40" in result.summary() and "cmd_position_mm" in result.summary()


def test_replay_detects_tampered_state_events_and_inputs(tmp_path):
    path = tmp_path / "run.csv"
    logged_run(path, steps=100)
    original = path.read_text()
    tamper(path, 62, "events", lambda _cell: '["slip"]')
    result = replay_log(path)
    assert (result.mismatch.step, result.mismatch.field) == (62, "events")

    path.write_text(original)
    tamper(path, 7, "state", lambda _cell: "holding")
    assert (replay_log(path).mismatch.step, replay_log(path).mismatch.field) == (7, "state")

    path.write_text(original)  # an input edit changes what the controller computes
    tamper(path, 60, "left_shear_change_px", lambda _cell: "0.0")
    mismatch = replay_log(path).mismatch
    assert mismatch is not None and mismatch.step == 60


def test_replay_rejects_empty_and_invalid_header_logs(tmp_path):
    lines = good_lines(tmp_path)
    with pytest.raises(ReplayError, match="no steps"):
        replay_log(write_lines(tmp_path / "header_only.csv", lines[:2]))
    bad_header = lines[0].replace('"onset_fn": 1.5', '"onset_fn": -1.0')
    assert bad_header != lines[0]
    with pytest.raises(ReplayError, match=r"line 1: header config is invalid: reflex_config.onset_fn"):
        replay_log(write_lines(tmp_path / "bad_cfg.csv", [bad_header, *lines[1:]]))
    with pytest.raises(ReplayError, match="no such file"):
        replay_log(tmp_path / "missing.csv")


def test_replay_rejects_non_contiguous_steps(tmp_path):
    lines = good_lines(tmp_path)
    path = write_lines(tmp_path / "gap.csv", [*lines[:3], *lines[4:]])
    with pytest.raises(ReplayError, match="not contiguous: record 1 has step 2"):
        replay_log(path)
