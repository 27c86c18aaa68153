"""``reflex-station collect``: argument errors exit 2 with a clear message; a run prints and writes."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest

from server import cli
from server.commands import collect


def _error(capsys, argv) -> str:
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    return capsys.readouterr().err


def test_argument_errors_exit_2_with_a_message(capsys):
    assert "--episodes: must be at least 1, got -3" in _error(
        capsys, ["collect", "--mode", "reflex", "--episodes", "-3"]
    )
    assert "--episodes: expected a whole number" in _error(
        capsys, ["collect", "--mode", "reflex", "--episodes", "x"]
    )
    assert "--mode: invalid choice: 'auto'" in _error(capsys, ["collect", "--mode", "auto"])
    assert "--object: invalid choice: 'mug'" in _error(
        capsys, ["collect", "--mode", "manual", "--object", "mug"]
    )
    assert "--seed: must be >= 0" in _error(capsys, ["collect", "--mode", "manual", "--seed", "-1"])
    assert "--mode" in _error(capsys, ["collect"])  # required


def test_unwritable_out_exits_2_before_running(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["collect", "--mode", "reflex", "--out", str(blocker)]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    assert cli.main(["collect", "--mode", "reflex", "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("reflex-station collect: error: --out") and "not writable" in err
    assert err.count("\n") == 1


def test_collect_runs_episodes_prints_a_table_and_writes_a_summary(tmp_path):
    out = tmp_path / "run"
    parser = collect.argparse.ArgumentParser()
    collect.add_arguments(parser)
    args = parser.parse_args(["--mode", "reflex", "--episodes", "2", "--seed", "7", "--out", str(out)])
    stream = io.StringIO()
    assert collect.run(args, stream=stream) == 0
    text = stream.getvalue()
    lines = [line for line in text.splitlines() if line.strip().startswith(("0 ", "1 "))]
    assert len(lines) == 2 and " 7 " in lines[0] and " 8 " in lines[1]
    assert "summary: stable" in text
    with (out / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["seed"] for r in rows] == ["7", "8"]
    assert all(r["label"] in ("stable", "loose", "drop") for r in rows)
    assert [r["episode_index"] for r in rows] == ["0", "1"] and len({r["run_id"] for r in rows}) == 1
    # Visible dents are reported beside the irreversible ones (a loose grasp can dent a cup elastically).
    dents = sum(r["dent_visible"] == "True" for r in rows)
    irreversible = sum(r["deformed"] == "True" for r in rows)
    assert f"deformation: visible dent {dents}, irreversible {irreversible}" in text
    payload = json.loads((out / "summary.json").read_text())
    run = payload["runs"][0]
    assert run["command"]["mode"] == "reflex" and run["summary"]["episodes"] == 2
    assert run["summary"]["visible_deformation"] == dents
    assert sum(run["summary"]["counts"].values()) == 2
    assert len(run["episodes"]) == 2

    # A second run into the same folder appends (as the dataset does); the first run's results stay.
    args = parser.parse_args(["--mode", "manual", "--episodes", "1", "--seed", "20", "--out", str(out)])
    assert collect.run(args, stream=io.StringIO()) == 0
    with (out / "episodes.csv").open() as fh:
        rows2 = list(csv.DictReader(fh))
    assert rows2[:2] == rows
    assert rows2[2]["seed"] == "20" and rows2[2]["mode"] == "manual"
    assert rows2[2]["dataset"] != rows[0]["dataset"] and rows2[2]["episode_index"] == "0"
    assert rows2[2]["run_id"] != rows[0]["run_id"]
    payload2 = json.loads((out / "summary.json").read_text())
    assert payload2["runs"][0] == run and len(payload2["runs"]) == 2
    assert payload2["total"]["episodes"] == 3 and payload2["total"]["runs"] == 2


def test_summary_of_an_earlier_layout_is_kept(tmp_path):
    out = tmp_path / "old"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"command": {"mode": "reflex"}, "summary": {"episodes": 4,
                                                  "counts": {"stable": 4}}, "episodes": []}))
    (out / "episodes.csv").write_text("seed,label\n1,stable\n")
    options = collect.CollectOptions("reflex", 0, 0, "plastic_cup", False, out, None, None, True, False)
    collect.write_outputs(out, options, [], run_id="R")
    payload = json.loads((out / "summary.json").read_text())
    assert payload["runs"][0]["summary"]["episodes"] == 4 and payload["runs"][1]["run_id"] == "R"
    assert payload["total"]["episodes"] == 4
    assert (out / "episodes.before-R.csv").read_text() == "seed,label\n1,stable\n"


def test_recorder_receives_every_frame(tmp_path: Path):
    received: list[int] = []
    closed: list[object] = []

    class Sink:
        def __call__(self, record) -> None:
            received.append(record.index)

        def close(self, result) -> None:
            closed.append(result)

    options = collect.CollectOptions("manual", 1, 3, "paper_cup", False, None)
    results = collect.collect_episodes(options, io.StringIO(), recorder=lambda _i, _runner: Sink())
    assert received == list(range(results[0].frames))
    assert closed == results


def test_a_failing_render_process_exits_1_with_the_reason_and_saves_nothing(tmp_path, capsys, monkeypatch):
    from controller.sim import render_process

    def refuse(self, stream, cup_name, payload, seq):
        raise render_process.RenderProcessError("the render process is not answering (test)")

    monkeypatch.setattr(render_process.RenderProcess, "submit", refuse)
    monkeypatch.setattr(collect.os, "cpu_count", lambda: 2)  # the render process is used on 2+ cores
    out = tmp_path / "station"
    assert cli.main(["collect", "--mode", "reflex", "--episodes", "1", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("reflex-station collect: error: the render process is not answering")
    assert err.count("\n") == 1
    assert not (out / "episodes.csv").exists()
    assert not list((out / "datasets").rglob("*.parquet"))  # the running episode was discarded
