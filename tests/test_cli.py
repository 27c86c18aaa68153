"""``reflex-station`` CLI: replay exit codes and messages, usage errors, subcommand registration."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

from controller.loop import ControlLoop, LoopConfig
from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds
from controller.steplog import COLUMNS
from controller.types import (
    ControlMode,
    GripperCommand,
    GripperState,
    OperatorIntent,
    SideMetrics,
    TactileMetrics,
)
from server import cli

REPO = Path(__file__).resolve().parents[1]
PERIOD = 0.04


def write_run(path: Path, steps: int = 60) -> None:
    """Real controller over a short scripted grasp: close at step 3, contact, hold, open at 45."""
    state = {"k": -1, "opening": 70.0, "ns": 0}

    def now() -> float:
        return state["ns"] / 1e9

    def side(fn: float) -> SideMetrics:
        return SideMetrics(fn, min(1.0, fn / 10), 0.01, 0.0, 0.1 * fn, 0.0, 0.02, False, state["k"], now())

    def tactile() -> TactileMetrics:
        state["k"] += 1
        squeeze = max(0.0, 64.0 - state["opening"])
        return TactileMetrics(side(squeeze / 2), side(squeeze / 2.2))

    def intent() -> OperatorIntent:
        return OperatorIntent(ControlMode.REFLEX, 5.0 if 3 <= state["k"] < 45 else 50.0)

    def gripper() -> GripperState:
        return GripperState(state["opening"], 0.1, now())

    def actuate(command: GripperCommand) -> None:
        state["opening"] += max(-4.0, min(4.0, command.position_mm - state["opening"]))
        state["ns"] += round(PERIOD * 1e9)

    controller = ReflexController(ReflexConfig(), ReflexThresholds.default())
    with ControlLoop(LoopConfig(log_path=path, realtime=False, spin_s=0.0), controller, tactile=tactile,
                     intent=intent, gripper=gripper, actuate=actuate, clock=now,
                     sleep=lambda _s: None) as loop:
        records = loop.run_steps(steps)
    assert {"closing", "holding", "releasing"} <= {r.state for r in records}


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def test_replay_ok_exits_zero_with_one_line_summary(tmp_path, capsys):
    log = tmp_path / "run.csv"
    write_run(log)
    assert cli.main(["replay", str(log)]) == 0
    out = capsys.readouterr()
    assert out.out.count("\n") == 1
    assert out.out.startswith("replay OK: 60 of 60 steps")
    assert out.err == ""


def test_replay_mismatch_exits_one_and_names_step_and_field(tmp_path, capsys):
    log = tmp_path / "run.csv"
    write_run(log)
    lines = log.read_text().splitlines(keepends=True)
    rows = list(csv.reader(lines[1:]))
    column = COLUMNS.index("cmd_effort_nm")
    rows[1 + 17][column] = "1.5"  # data row of step 17
    with log.open("w", newline="") as fh:
        fh.write(lines[0])
        csv.writer(fh, lineterminator="\n").writerows(rows)
    assert cli.main(["replay", str(log)]) == 1
    out = capsys.readouterr().out
    assert "MISMATCH" in out and "step 17" in out and "cmd_effort_nm expected 1.5 got 1.0" in out


@pytest.mark.parametrize("content", [None, "", "garbage\n", "# reflex-station-steplog v1 {}\n"])
def test_unusable_log_exits_two_with_one_line_reason_and_no_traceback(tmp_path, content):
    log = tmp_path / "log.csv"
    if content is not None:
        log.write_text(content)
    proc = run_cli("replay", str(log))
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("reflex-station replay: error: ")
    assert "Traceback" not in proc.stderr


def test_header_only_and_truncated_logs_exit_two(tmp_path, capsys):
    log = tmp_path / "run.csv"
    write_run(log)
    lines = log.read_text().splitlines(keepends=True)
    (tmp_path / "header.csv").write_text("".join(lines[:2]))
    (tmp_path / "cut.csv").write_text("".join(lines[:10]) + lines[10][: len(lines[10]) // 2] + "\n")
    assert cli.main(["replay", str(tmp_path / "header.csv")]) == 2
    assert "no steps" in capsys.readouterr().err
    assert cli.main(["replay", str(tmp_path / "cut.csv")]) == 2
    err = capsys.readouterr().err
    assert "line 11" in err and err.count("\n") == 1


def test_tampered_log_via_subprocess_exits_one(tmp_path):
    log = tmp_path / "run.csv"
    write_run(log)
    text = log.read_text().splitlines(keepends=True)
    rows = list(csv.reader(text[1:]))
    rows[1 + 30][COLUMNS.index("action")] = "protect_loosen"
    with log.open("w", newline="") as fh:
        fh.write(text[0])
        csv.writer(fh, lineterminator="\n").writerows(rows)
    proc = run_cli("replay", str(log))
    assert proc.returncode == 1
    assert "step 30: action expected protect_loosen" in proc.stdout
    assert "Traceback" not in proc.stdout + proc.stderr


def test_usage_errors_are_argparse_errors():
    with pytest.raises(SystemExit) as info:
        cli.main([])
    assert info.value.code == 2
    proc = run_cli("replay")
    assert proc.returncode == 2 and "usage: reflex-station replay" in proc.stderr
    proc = run_cli("frobnicate")
    assert proc.returncode == 2 and "invalid choice" in proc.stderr
    proc = run_cli("--help")
    assert proc.returncode == 0 and "replay" in proc.stdout


def test_extra_subcommands_register_through_one_function(capsys):
    def register(subparsers) -> None:
        parser = subparsers.add_parser("echo", help="print the words")
        parser.add_argument("words", nargs="+")
        parser.set_defaults(handler=lambda args: print(" ".join(args.words)) or 3)

    args = cli.build_parser(extra=[register]).parse_args(["echo", "a", "b"])
    assert args.handler(args) == 3
    assert capsys.readouterr().out == "a b\n"
    assert cli.fail("echo", "two\nlines") == 2
    assert capsys.readouterr().err == "reflex-station echo: error: two lines\n"
