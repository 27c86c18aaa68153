"""Kill -9 soak: ``serve`` killed while recording (or saving) and ``collect`` killed mid-run, over and
over, all appending to one dataset; after every restart nothing that was reported saved is missing,
recording starts again at once (no ``fsck`` by hand), and at the end the real lerobot 0.6.1 loads
everything.

Run: ``python benchmarks/soak_kill9.py --kills 20`` (20 kills of ``serve`` and 20 of ``collect``;
``--kills 1`` is the suite's short version, ``tests/test_kill9_soak.py``). Prints one line per
cycle and a JSON summary; exit 1 if any check failed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

DATASET = "station"


@dataclass
class SoakState:
    data: Path
    token: str
    saved: set[int] = field(default_factory=set)
    """Episode indices a ``serve`` reported saved (its ``recording/stop`` answered 200)."""
    collect_saved: int = 0
    """Episodes ``collect`` printed as finished (each row is printed after its save)."""
    failures: list[str] = field(default_factory=list)
    cycles: list[dict[str, Any]] = field(default_factory=list)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _api(base: str, token: str, method: str, path: str, body: Any = None,
         timeout_s: float = 60) -> tuple[int, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method, headers={
        "Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as res:
            return res.status, json.loads(res.read() or b"null")
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"null")


def _on_disk(data: Path) -> tuple[int, set[int]]:
    from storage.dataset import load_info
    from storage.writer import load_deleted

    root = data / "datasets" / DATASET
    if not (root / "meta" / "info.json").is_file():
        return 0, set()
    return int(load_info(root)["total_episodes"]), set(load_deleted(root))


def _check_saved(state: SoakState, where: str) -> None:
    total, deleted = _on_disk(state.data)
    lost = sorted(e for e in state.saved if e >= total or e in deleted)
    if lost:
        state.failures.append(f"{where}: episodes reported saved are missing on disk: {lost}")


def serve_cycle(state: SoakState, rng: random.Random, n: int) -> None:
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    log = open(state.data / f"serve-{n}.log", "w")  # noqa: SIM115 (closed below)
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--data-dir", str(state.data),
                             "--port", str(port), "--viewer-port", "0"], stdout=log, stderr=subprocess.STDOUT,
                            env=_env(), cwd=REPO)
    started = time.monotonic()
    cycle: dict[str, Any] = {"kind": "serve", "n": n}
    try:
        while True:
            try:
                if _api(base, state.token, "GET", "/api/health", timeout_s=2)[0] == 200:
                    break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() - started > 180:
                state.failures.append(f"serve {n}: did not start (see {log.name})")
                return
            time.sleep(0.3)
        cycle["start_s"] = round(time.monotonic() - started, 1)
        _check_saved(state, f"serve {n} after restart")
        status, listed = _api(base, state.token, "GET", "/api/episodes")
        indexed = {e["episode_index"] for e in listed["episodes"] if e["dataset"] == DATASET}
        if not state.saved <= indexed:
            state.failures.append(f"serve {n}: saved episodes not in the index: "
                                  f"{sorted(state.saved - indexed)}")
        # One episode saved normally, then a second one killed while recording or while saving.
        status, body = _api(base, state.token, "POST", "/api/recording/start", {"task": f"soak {n}"})
        if status != 200:
            state.failures.append(f"serve {n}: recording did not start after the restart: {status} {body}")
            return
        time.sleep(rng.uniform(1.2, 2.5))
        status, body = _api(base, state.token, "POST", "/api/recording/stop")
        if status == 200:
            state.saved.add(int(body["episode"]["episode_index"]))
        status, _ = _api(base, state.token, "POST", "/api/recording/start", {"task": f"soak {n} killed"})
        time.sleep(rng.uniform(0.3, 2.5))
        if rng.random() < 0.5:  # kill while the save is under way
            answer: dict[str, Any] = {}

            def stop() -> None:
                with contextlib.suppress(OSError):
                    answer["r"] = _api(base, state.token, "POST", "/api/recording/stop", timeout_s=30)

            t = threading.Thread(target=stop)
            t.start()
            time.sleep(rng.uniform(0.0, 0.4))
            proc.send_signal(signal.SIGKILL)
            t.join(30)
            if answer.get("r", (0,))[0] == 200:
                state.saved.add(int(answer["r"][1]["episode"]["episode_index"]))
            cycle["killed"] = "saving"
        else:
            proc.send_signal(signal.SIGKILL)
            cycle["killed"] = "recording"
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        log.close()
        state.cycles.append(cycle)


def collect_cycle(state: SoakState, rng: random.Random, n: int, max_s: float = 90.0) -> None:
    before, _ = _on_disk(state.data)
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "collect", "--out", str(state.data),
                             "--dataset", DATASET, "--mode", rng.choice(["reflex", "manual"]),
                             "--episodes", "3", "--seed", str(100 + 3 * n)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(), cwd=REPO)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout or []), daemon=True)
    reader.start()
    delay = rng.uniform(5.0, max_s)  # collect needs ~10 s to start on a loaded 2-core machine
    try:
        proc.wait(delay)
        killed = False
        if proc.returncode != 0:
            state.failures.append(f"collect {n}: exited {proc.returncode} before the kill")
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        killed = True
    reader.join(10)
    # Rows of the table: "  i   seed label ..." (printed after the episode was saved).
    rows = [ln for ln in lines if ln[:4].strip().isdigit()]
    state.collect_saved += len(rows)
    after, _ = _on_disk(state.data)
    if after < before + len(rows):
        state.failures.append(f"collect {n}: printed {len(rows)} saved episode(s), the dataset grew by "
                              f"{after - before}")
    state.cycles.append({"kind": "collect", "n": n, "killed": killed, "after_s": round(delay, 1),
                         "saved_rows": len(rows)})


def lerobot_loads(data: Path) -> dict[str, Any]:
    sys.path.insert(0, str(REPO / "tests" / "lerobot_compat"))
    from venv_helper import run_check, venv_python

    python = venv_python(build=True)
    if python is None:
        return {"ok": False, "reason": "no lerobot venv"}
    return run_check(python, [data / "datasets" / DATASET])


def soak(kills: int, seed: int = 0, data: Path | None = None, check_lerobot: bool = True,
         collect_max_s: float = 90.0) -> dict[str, Any]:
    from server.auth import USERS_FILE, UserStore

    data = Path(data or tempfile.mkdtemp(prefix="soak-kill9-"))
    data.mkdir(parents=True, exist_ok=True)
    token = UserStore(data / USERS_FILE).add("soak", "operator")
    state = SoakState(data, token)
    rng = random.Random(seed)
    started = time.monotonic()
    for n in range(kills):
        serve_cycle(state, rng, n)
        print(json.dumps(state.cycles[-1]), flush=True)
        collect_cycle(state, rng, n, collect_max_s)
        print(json.dumps(state.cycles[-1]), flush=True)
    # A last clean start recovers what the last kill left, and must still hold everything.
    from storage.recovery import recover_dataset

    recover_dataset(data / "datasets" / DATASET)
    _check_saved(state, "end")
    total, _ = _on_disk(data)
    from storage.fsck import check

    report = check(data / "datasets" / DATASET)
    if not report.clean:
        state.failures.append("fsck after the soak: " + "; ".join(report.lines()))
    summary: dict[str, Any] = {
        # Kills actually sent: a collect that finished before its random kill moment was not killed.
        "kills": sum(1 for c in state.cycles if c.get("killed")), "cycles": 2 * kills,
        "episodes_on_disk": total, "serve_saved": len(state.saved),
        "collect_saved": state.collect_saved, "wall_s": round(time.monotonic() - started, 1),
        "data": str(data),
    }
    if check_lerobot:
        result = lerobot_loads(data)
        summary["lerobot_ok"] = bool(result.get("ok"))
        if not result.get("ok"):
            state.failures.append(f"lerobot could not load the dataset: {json.dumps(result)[:600]}")
    summary["failures"] = state.failures
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20, help="kills of serve, and as many of collect")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, default=None, help="data directory (default: a new temp dir)")
    parser.add_argument("--no-lerobot", action="store_true", help="skip the lerobot 0.6.1 load check")
    parser.add_argument("--collect-max-s", type=float, default=90.0,
                        help="collect is killed at a random moment 5..this many seconds after its start "
                        "(a collect episode takes 20-40 s on a loaded 2-core machine)")
    args = parser.parse_args(argv)
    from benchmarks.machine_reference import measure_reference

    print(measure_reference().line(), flush=True)
    summary = soak(args.kills, args.seed, args.data, check_lerobot=not args.no_lerobot,
                   collect_max_s=args.collect_max_s)
    print(json.dumps(summary, indent=2))
    return 1 if summary["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
