"""The whole experiment chain on the --quick plan: collect → label → pools → train → evaluate → report.

One run is shared by the tests (it takes minutes on two cores). Its first attempt is interrupted at the
first evaluation, as a crash would; the second attempt must resume without redoing earlier steps.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import pytest

from experiment.plan import quick_plan
from experiment.report import TrialRecord
from experiment.runner import Experiment, ExperimentError, run_cli


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("quick")
    calls: list[str] = []

    def crash_at_evaluate(args: Sequence[str], log: Path) -> None:
        calls.append(args[0])
        if args[0] == "evaluate":
            raise ExperimentError("simulated crash at the first evaluation")
        run_cli(args, log)

    with pytest.raises(ExperimentError, match="simulated crash"):
        Experiment(quick_plan(), out, run=crash_at_evaluate, stream=io.StringIO()).run_all()
    assert calls.count("collect") == 2 and calls.count("train") == 4
    assert not (out / "steps" / "evaluate.json").exists()
    stream = io.StringIO()
    report = Experiment(quick_plan(), out, stream=stream).run_all()
    assert report == out / "report.html"
    return out, stream.getvalue()


def test_resume_skips_the_steps_already_done(run: tuple[Path, str]) -> None:
    out, said = run
    for step in ("collect", "label", "pools", "train"):
        assert f"[{step}] done earlier" in said
    # Each collect and train command ran once in all: nothing was redone on the second attempt.
    logs = "".join(p.read_text() for p in (out / "logs").glob("*.log"))
    assert logs.count("$ reflex-station collect") == 2
    assert logs.count("$ reflex-station train") == 4


def test_trials_are_paired_across_policies_and_gripper_modes(run: tuple[Path, str]) -> None:
    out, _ = run
    trials = [TrialRecord.from_json(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    plan = quick_plan()
    assert len(trials) == len(plan.train.variants) * len(plan.evaluate.arbiter) * plan.evaluate.trials
    seeds = defaultdict(set)
    for t in trials:
        seeds[t.trial].add(t.scene_seed)
        assert t.outcome_source == "simulated panel" and t.outcome in ("stable", "loose", "drop")
    assert all(len(s) == 1 for s in seeds.values()), seeds


def test_report_holds_the_run_and_the_papers_numbers(run: tuple[Path, str]) -> None:
    out, _ = run
    text = (out / "report.html").read_text(encoding="utf-8")
    assert "simulated</b> five-annotator panel" in text
    assert "Experiment 1a" in text and "Paper" in text and "<svg" in text
    pools = json.loads((out / "steps" / "pools.json").read_text())
    assert pools["band"]["source"].startswith("measured on")  # the band came from the reflex demos
    assert "measured on demos_reflex" in text


def test_bad_plan_names_the_field(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text("[train]\nsteps = 0\n")
    proc = subprocess.run([sys.executable, "-m", "server.cli", "experiment", str(plan), "--out",
                           str(tmp_path / "out")], capture_output=True, text=True, check=False)
    assert proc.returncode == 2
    assert "train.steps" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_a_rerun_with_other_evaluation_settings_refuses_the_recorded_cells(run: tuple[Path, str]) -> None:
    import dataclasses

    out, _ = run
    plan = quick_plan()
    changed = dataclasses.replace(plan, evaluate=dataclasses.replace(
        plan.evaluate, g_open_margin_mm=plan.evaluate.g_open_margin_mm + 1.0))
    saved_plan = (out / "plan.json").read_bytes()
    calls: list[str] = []
    try:
        with pytest.raises(ExperimentError, match="other settings \\(changed: thresholds\\)"):
            Experiment(changed, out, run=lambda args, log: calls.append(args[0]),
                       stream=io.StringIO()).run_all()
    finally:
        (out / "plan.json").write_bytes(saved_plan)
    assert calls == []  # nothing ran: the stale cells were refused before any trial
    # The same plan again is still complete.
    said = io.StringIO()
    Experiment(plan, out, run=lambda args, log: calls.append(args[0]), stream=said).run_all()
    assert "[evaluate] done earlier" in said.getvalue() and calls == []


def test_trials_last_a_stated_multiple_of_the_longest_demonstration(run: tuple[Path, str],
                                                                     tmp_path: Path) -> None:
    """Without a plan value, every cell's trials last duration_factor x the longest collected
    demonstration (a policy is not cut off before its slowest demonstrations' pace), and the report
    prints the length and its rule."""
    import dataclasses
    import math

    import pyarrow.parquet as pq

    out, _ = run
    plan = quick_plan()
    auto = dataclasses.replace(plan, evaluate=dataclasses.replace(plan.evaluate, duration_s=None,
                                                                  duration_factor=1.5))
    longest_s = 0.0
    for name in ("demos_reflex", "demos_manual"):
        root = out / "station" / "datasets" / name
        fps = json.loads((root / "meta" / "info.json").read_text())["fps"]
        for path in (root / "meta" / "episodes").rglob("*.parquet"):
            longest_s = max(longest_s, max(pq.read_table(path).column("length").to_pylist()) / fps)
    expected = math.ceil(10 * 1.5 * longest_s - 1e-9) / 10
    assert Experiment(auto, out, stream=io.StringIO()).trial_duration_s() == pytest.approx(expected)
    assert Experiment(plan, out, stream=io.StringIO()).trial_duration_s() == plan.evaluate.duration_s
    with pytest.raises(ExperimentError, match="no collected demonstration"):
        Experiment(auto, tmp_path / "empty", stream=io.StringIO()).trial_duration_s()
    import html

    text = html.unescape((out / "report.html").read_text(encoding="utf-8"))
    assert "Evaluation settings" in text
    assert '"trial_duration_s": 12.0' in text and '"trial_duration_rule": "plan"' in text


def test_a_plan_with_more_cells_evaluates_them(run: tuple[Path, str]) -> None:
    """The evaluate step counts as done only when every cell of the plan is: a plan that adds a
    condition to a finished run evaluates the new cells (it was taken as done, and the report then
    failed on the missing datasets)."""
    import dataclasses

    from experiment.plan import Condition

    out, _ = run
    plan = quick_plan()
    record = json.loads((out / "steps" / "evaluate.json").read_text())
    assert Experiment(plan, out, stream=io.StringIO()).valid_evaluate(record)
    more = dataclasses.replace(plan, evaluate=dataclasses.replace(
        plan.evaluate, conditions=(*plan.evaluate.conditions, Condition.OOD)))
    assert not Experiment(more, out, stream=io.StringIO()).valid_evaluate(record)
