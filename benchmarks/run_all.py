"""Run every benchmark with short settings and write one JSON + Markdown summary.

Each benchmark runs as its own subprocess (``sys.executable``, this repository on ``PYTHONPATH``) with
the short flags below, a time limit, and ``--json`` when its ``--help`` offers it. A benchmark that
fails, times out or is missing is reported as such and the others still run. The machine reference
(``machine_reference.py``) is measured here before and after the whole run, and each benchmark's own
reference line (every benchmark prints one) is picked up from its output, so figures from different
machines or days can be read as ratios (see benchmarks/README.md).

    python benchmarks/run_all.py [--out benchmarks/results/NAME] [--only bench_tactile,bench_loop]
        [--timeout-s 900]

Writes ``OUT/summary.json``, ``OUT/summary.md`` and each benchmark's full output ``OUT/NAME.log``
(and ``OUT/NAME.json`` where it writes one). Exit status 1 when a benchmark failed or timed out, else
0 (missed targets are figures, not failures; a script not in this tree is listed as missing).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from machine_reference import measure_reference  # noqa: E402

_REFERENCE_LINE = re.compile(r"machine reference: ([0-9.]+) ms total")


@dataclass(frozen=True, slots=True)
class Bench:
    """One benchmark: its script, the short flags to run it with, and what to put in the summary.

    ``optional_flags``: flags added only when the script's ``--help`` lists them (scripts owned by
    others may not offer them yet); ``headline`` picks the figures for the Markdown table from the
    script's JSON output.
    """

    name: str
    flags: tuple[str, ...] = ()
    optional_flags: tuple[tuple[str, ...], ...] = ()
    headline: Callable[[dict[str, Any]], dict[str, Any]] | None = None


@dataclass
class Outcome:
    name: str
    status: str  # ok | failed | timeout | missing
    returncode: int | None
    wall_s: float
    command: list[str]
    machine_reference_ms: float | None = None
    headline: dict[str, Any] = field(default_factory=dict)
    json_path: str | None = None
    log_path: str | None = None
    tail: str = ""


def _tactile(data: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for size, block in data.get("sizes", {}).items():
        rows = {t["label"]: t for t in block["timings"]}
        for mode, suffix in (("parallel", ""), ("sequential", "_sequential")):
            deployed = rows.get(f"lk (deployed) ({mode})", {})
            out[f"{size} {mode} deployed median ms"] = round(deployed.get("median_ms", float("nan")), 2)
            out[f"{size} {mode} speed-up over before #19"] = round(block[f"speedup_over_before{suffix}"], 2)
            out[f"{size} {mode} farneback / deployed"] = round(block[f"farneback_over_deployed{suffix}"], 1)
        acc = {a["pipeline"]: a for a in block["accuracy"]}
        for name in ("before #19: dis", "lk (deployed)"):
            if name in acc:
                out[f"{size} shear err px ({name})"] = round(acc[name]["shear_error_mean_px"], 3)
    out["targets"] = data.get("targets")
    return out


def _recording(data: dict[str, Any]) -> dict[str, Any]:
    ours = data.get("ours", {})
    out: dict[str, Any] = {"refused": ours.get("refused_frames"), "frames": ours.get("frames_offered"),
                           "stop_to_durable_s": round(ours.get("stop_to_durable_s", float("nan")), 2),
                           "lerobot / ours stop-to-durable": data.get("durable_ratio_lerobot_over_ours")}
    out.update({k: None if v is None else round(v, 2) for k, v in (data.get("ratios") or {}).items()})
    paired = (ours.get("paired") or {}).get("loop_excess") or {}
    if paired.get("n"):
        out["paired loop excess late/tick (recording - alone)"] = round(paired["mean"], 4)
        out["paired pairs worse while recording"] = f"{paired['worse_while_recording']}/{paired['n']}"
    if "ratios_in_process" in data:
        out.update({f"{k} (encoders in-process)": None if v is None else round(v, 2)
                    for k, v in data["ratios_in_process"].items()})
    return out


def _loop(data: dict[str, Any]) -> dict[str, Any]:
    keys = ("ticks", "late_over_2ms", "pacer_late_over_2ms", "late_ratio_loop_over_pacer",
            "late_without_a_platform_stall", "period_dev_p99_ms", "overruns", "targets_met")
    return {k: data.get(k) for k in keys}


def _server(data: dict[str, Any]) -> dict[str, Any]:
    tele = data.get("telemetry_streaming_recording", {})
    return {"server_cpu_pct_of_one_core": data.get("server_cpu_pct_of_one_core"),
            "telemetry (recording)": {k: v for k, v in tele.items() if "ms" in k} if isinstance(tele, dict)
            else tele}


def _acceptance(data: dict[str, Any]) -> dict[str, Any]:
    return {"checks": data.get("checks")}


BENCHES: tuple[Bench, ...] = (
    Bench("bench_tactile", ("--seconds", "1", "--cv-threads", "1"), headline=_tactile),
    Bench("bench_loop", ("--seconds", "10"), headline=_loop),
    Bench("bench_recording", ("--seconds", "5", "--repeats", "3", "--compare-in-process"),
          headline=_recording),
    Bench("bench_server", ("--seconds", "5"), headline=_server),
    # Owned by another issue (#14): run with the short flags their --help offers.
    Bench("bench_sim", ("--repeat", "1")),
    Bench("acceptance_sim", ("--reflex", "4", "--manual", "4"), headline=_acceptance),
    Bench("sim_sensitivity", optional_flags=(("--episodes", "2"), ("--seeds", "2"), ("--quick",))),
)


def _help_text(script: Path, env: dict[str, str]) -> str:
    try:
        proc = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True,
                              timeout=120, env=env, cwd=REPO)
    except subprocess.TimeoutExpired:
        return ""
    return proc.stdout + proc.stderr


def run_one(bench: Bench, out_dir: Path, timeout_s: float, env: dict[str, str]) -> Outcome:
    script = HERE / f"{bench.name}.py"
    command = [sys.executable, str(script), *bench.flags]
    if not script.is_file():
        return Outcome(bench.name, "missing", None, 0.0, command, tail=f"{script.name} is not in this tree")
    help_text = _help_text(script, env)
    for flags in bench.optional_flags:
        if re.search(rf"(^|\s){re.escape(flags[0])}\b", help_text):
            command += list(flags)
    json_path = out_dir / f"{bench.name}.json"
    if re.search(r"(^|\s)--json\b", help_text):
        command += ["--json", str(json_path)]
    log_path = out_dir / f"{bench.name}.log"
    start = time.monotonic()
    print(f"[run_all] {bench.name}: {' '.join(command[1:])}", flush=True)
    try:
        proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, env=env, cwd=REPO)
        output, returncode = proc.stdout + proc.stderr, proc.returncode
        status = "ok" if returncode == 0 else "failed"
    except subprocess.TimeoutExpired as exc:
        output = (exc.stdout or b"").decode(errors="replace") if isinstance(exc.stdout, bytes) \
            else (exc.stdout or "")
        returncode, status = None, "timeout"
    wall_s = time.monotonic() - start
    log_path.write_text(output)
    outcome = Outcome(bench.name, status, returncode, wall_s, command, log_path=str(log_path),
                      tail="\n".join(output.strip().splitlines()[-8:]))
    match = _REFERENCE_LINE.search(output)
    if match:
        outcome.machine_reference_ms = float(match.group(1))
    if json_path.is_file():
        outcome.json_path = str(json_path)
        try:
            data = json.loads(json_path.read_text())
        except ValueError:
            data = None
        if isinstance(data, dict):
            if outcome.machine_reference_ms is None and isinstance(data.get("machine_reference"), dict):
                outcome.machine_reference_ms = data["machine_reference"].get("score_ms")
            if bench.headline is not None:
                try:
                    outcome.headline = bench.headline(data)
                except (KeyError, TypeError, ValueError) as exc:
                    outcome.headline = {"summary error": f"{type(exc).__name__}: {exc}"}
    # bench_recording exits 1 when its own targets are missed but still reports: keep its figures.
    if status == "failed" and outcome.headline:
        outcome.status = "ok (targets missed)"
    print(f"[run_all] {bench.name}: {outcome.status} in {wall_s:.0f} s", flush=True)
    return outcome


def markdown(summary: dict[str, Any]) -> str:
    before, after = summary["machine_reference_before"], summary["machine_reference_after"]
    lines = ["# Benchmark summary", "",
             f"- started {summary['started_utc']}, host CPUs {summary['host_cpus']}, "
             f"load average at start {summary['load_avg_1m_at_start']}",
             f"- machine reference before: {before['score_ms']:.1f} ms, after: {after['score_ms']:.1f} ms "
             "(smaller = faster; a figure compares across runs only as a ratio, see benchmarks/README.md)",
             "", "| benchmark | status | wall s | machine ref ms | figures |", "|---|---|---|---|---|"]
    for o in summary["benchmarks"]:
        figures = "; ".join(f"{k}: {v}" for k, v in o["headline"].items()) if o["headline"] else \
            o["tail"].replace("\n", " / ")[-300:]
        ref = "" if o["machine_reference_ms"] is None else f"{o['machine_reference_ms']:.1f}"
        lines.append(f"| {o['name']} | {o['status']} | {o['wall_s']:.0f} | {ref} | "
                     f"{figures.replace('|', '/')} |")
    failed = [o["name"] for o in summary["benchmarks"] if o["status"] in ("failed", "timeout")]
    missing = [o["name"] for o in summary["benchmarks"] if o["status"] == "missing"]
    lines += ["", f"Failed or timed out: {', '.join(failed) if failed else 'none'}.",
              f"Not in this tree: {', '.join(missing) if missing else 'none'}.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default benchmarks/results/<UTC time>)")
    parser.add_argument("--only", default="", help="comma-separated benchmark names to run")
    parser.add_argument("--timeout-s", type=float, default=900.0, help="time limit per benchmark")
    args = parser.parse_args(argv)
    only = {n.strip() for n in args.only.split(",") if n.strip()}
    unknown = only - {b.name for b in BENCHES}
    if unknown:
        parser.error(f"unknown benchmarks {sorted(unknown)}; known: {[b.name for b in BENCHES]}")
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    out_dir = args.out or HERE / "results" / stamp
    out_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)}
    load = os.getloadavg()[0]
    reference_before = measure_reference()
    print(f"[run_all] {reference_before.line()}", flush=True)
    outcomes = [run_one(b, out_dir, args.timeout_s, env) for b in BENCHES if not only or b.name in only]
    reference_after = measure_reference()
    summary = {"started_utc": stamp, "host_cpus": os.cpu_count(), "load_avg_1m_at_start": round(load, 2),
               "machine_reference_before": reference_before.as_dict(),
               "machine_reference_after": reference_after.as_dict(),
               "benchmarks": [asdict(o) for o in outcomes]}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    (out_dir / "summary.md").write_text(markdown(summary))
    print(f"[run_all] summary: {out_dir / 'summary.json'} and {out_dir / 'summary.md'}")
    return 1 if any(o.status in ("failed", "timeout") for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main())
