"""The ``evaluate`` job kind (server.evaluate_job) against the jobs service's kind interface.

Skipped until the jobs package (``server.jobs``, issue #11) is in the tree."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("server.jobs.kinds")

from server.evaluate_job import EvaluateParams, evaluate_kind, resolve_checkpoint
from server.jobs.kinds import JobContext, KindRegistry, ParamError, ParamErrors


def _ctx(tmp_path: Path) -> JobContext:
    return JobContext(job_id=7, attempt=1, run_dir=tmp_path / "jobs" / "7", data_dir=tmp_path,
                      index_url=f"sqlite:///{tmp_path}/index.sqlite", python="python")


def test_kind_registers_beside_the_builtins() -> None:
    from server.jobs.builtin import default_kinds

    assert "evaluate" in KindRegistry([*default_kinds(), evaluate_kind()]).names()


def test_params_are_validated_and_paths_stay_inside_the_data_dir(tmp_path: Path) -> None:
    kind = evaluate_kind()
    with pytest.raises(ParamErrors):
        kind.parse({"checkpoint": "x", "trials": 0})
    with pytest.raises(ParamErrors):
        kind.parse({"checkpoint": "x", "condition": "mars"})
    ctx = _ctx(tmp_path)
    for bad in ("../etc", "/etc", "replay:../x", "replay:nope#0"):
        with pytest.raises(ParamError):
            kind.check(EvaluateParams(checkpoint=bad), ctx)
    with pytest.raises(ParamError, match="g_close_mm"):
        (tmp_path / "datasets" / "demo").mkdir(parents=True)
        kind.check(EvaluateParams(checkpoint="replay:demo", g_close_mm=66.0, g_open_mm=60.0), ctx)


def test_command_runs_the_evaluate_cli_into_the_run_dir(tmp_path: Path) -> None:
    (tmp_path / "datasets" / "demo").mkdir(parents=True)
    kind = evaluate_kind()
    params = kind.parse({"checkpoint": "replay:demo#0", "trials": 3, "seed": 5, "arbiter": False,
                         "g_close_mm": 60})
    ctx = _ctx(tmp_path)
    kind.check(params, ctx)
    argv = kind.command(params, ctx)
    assert argv[:4] == ["python", "-m", "server.cli", "evaluate"]
    opts = dict(zip(argv[4::2], argv[5::2], strict=False))
    assert opts["--checkpoint"] == f"replay:{tmp_path.resolve() / 'datasets' / 'demo'}#0"
    assert opts["--arbiter"] == "off" and opts["--trials"] == "3" and opts["--seed"] == "5"
    assert opts["--report"] == str(ctx.run_dir) and opts["--progress"] == str(ctx.run_dir / "progress.jsonl")
    assert opts["--dataset"] == "eval-job-7" and opts["--g-close-mm"] == "60.0"
    assert kind.total_steps(params) == 3
    assert resolve_checkpoint("datasets", tmp_path) == str((tmp_path / "datasets").resolve())
