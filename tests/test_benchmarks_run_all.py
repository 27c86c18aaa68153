"""benchmarks/run_all.py: runs each script, tolerates a failing or missing one, writes the summary."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import run_all  # noqa: E402

_GOOD = '''
import argparse, json
parser = argparse.ArgumentParser()
parser.add_argument("--json")
parser.add_argument("--quick", action="store_true")
args = parser.parse_args()
print("machine reference: 12.5 ms total (python loop 1 ms, matmul 1 ms, cv blur 1 ms; smaller = faster)")
json.dump({"machine_reference": {"score_ms": 12.5}, "value": 3, "quick": args.quick}, open(args.json, "w"))
'''
_BAD = 'import sys\nprint("boom")\nsys.exit(2)\n'


@pytest.fixture
def fake_benchmarks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    scripts = tmp_path / "scripts"
    scripts.mkdir()
    (scripts / "good.py").write_text(_GOOD)
    (scripts / "bad.py").write_text(_BAD)
    monkeypatch.setattr(run_all, "HERE", scripts)
    monkeypatch.setattr(run_all, "BENCHES", (
        run_all.Bench("good", optional_flags=(("--quick",), ("--not-offered", "1")),
                      headline=lambda data: {"value": data["value"], "quick": data["quick"]}),
        run_all.Bench("bad"),
        run_all.Bench("absent"),
    ))
    return tmp_path


def test_run_all_reports_each_benchmark_and_tolerates_failures(fake_benchmarks: Path) -> None:
    out = fake_benchmarks / "out"
    assert run_all.main(["--out", str(out), "--timeout-s", "120"]) == 1  # "bad" failed
    summary = json.loads((out / "summary.json").read_text())
    by_name = {b["name"]: b for b in summary["benchmarks"]}
    assert by_name["good"]["status"] == "ok"
    assert by_name["good"]["headline"] == {"value": 3, "quick": True}  # optional flag it offers
    assert "--not-offered" not in by_name["good"]["command"]
    assert by_name["good"]["machine_reference_ms"] == 12.5
    assert by_name["bad"]["status"] == "failed" and by_name["bad"]["returncode"] == 2
    assert "boom" in by_name["bad"]["tail"]
    assert by_name["absent"]["status"] == "missing"
    assert summary["machine_reference_before"]["score_ms"] > 0
    markdown = (out / "summary.md").read_text()
    assert "| good | ok |" in markdown and "Failed or timed out: bad." in markdown
    assert "Not in this tree: absent." in markdown


def test_only_selects_and_rejects_unknown_names(fake_benchmarks: Path) -> None:
    out = fake_benchmarks / "only"
    assert run_all.main(["--out", str(out), "--only", "good"]) == 0
    assert [b["name"] for b in json.loads((out / "summary.json").read_text())["benchmarks"]] == ["good"]
    with pytest.raises(SystemExit):
        run_all.main(["--out", str(out), "--only", "nope"])
