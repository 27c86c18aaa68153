"""Station server benchmark: telemetry latency, camera stream rate/latency, server CPU.

Starts ``reflex-station serve`` (simulated station) as a subprocess on a free loopback port, then:

1. telemetry: one WebSocket client for ``--seconds``; latency = client receipt (``time.time()``) minus
   the wall time of the loop tick that produced the sample (``tick_wall_s``), p50/p95/max;
2. video: two clients each subscribe to four streams (front, wrist, both tactile) over ``/ws/video``
   while the scripted operator runs and records an episode; per-stream frame rate and latency from
   JPEG-ready (``t_encoded_wall_s``) to receipt; plus one MJPEG client on ``front`` for comparison;
3. CPU: the server process's user+system CPU time over the streaming window (``/proc/<pid>/stat``),
   in % of one core.

The telemetry figures include the age of the tactile metrics the reflex acted on and any fault
events seen (a stale tactile frame would show as ``fault:stale_frame``).

Run: ``python benchmarks/bench_server.py --seconds 10``. Client and server share the machine, so on a
2-core host the numbers are upper bounds.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from server.streams import unpack_ws_frame  # noqa: E402
from server.testing import add_user  # noqa: E402

AUTH: dict[str, str] = {}  # the benchmark operator's Authorization header (authentication is always on)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def telemetry(base: str, seconds: float) -> dict:
    lat: list[float] = []
    steps: list[int] = []
    ages: list[float] = []
    faults: set[str] = set()
    with connect(f"ws://{base}/ws/telemetry", additional_headers=AUTH) as ws:
        end = time.time() + seconds
        while time.time() < end:
            msg = json.loads(ws.recv())
            now = time.time()
            if msg.get("tick_wall_s"):
                lat.append(1e3 * (now - msg["tick_wall_s"]))
            if msg.get("tactile_age_ms") is not None and msg["state"] != "idle":
                ages.append(msg["tactile_age_ms"])
            faults.update(e for e in msg.get("events", []) if e.startswith("fault"))
            steps.append(msg["step"])
    rate = (len(steps) - 1) / seconds
    skipped = sum(b - a - 1 for a, b in itertools.pairwise(steps) if b > a)
    return {
        "samples": len(lat),
        "rate_hz": round(rate, 1),
        "skipped_steps": skipped,
        "p50_ms": round(pct(lat, 0.5), 2),
        "p95_ms": round(pct(lat, 0.95), 2),
        "max_ms": round(max(lat), 2),
        # Age of the tactile metrics the reflex acted on (station clock), outside idle; the reflex
        # faults beyond 80 ms (two periods).
        "tactile_age_ms": {
            "samples": len(ages),
            "p50": round(pct(ages, 0.5), 1),
            "p95": round(pct(ages, 0.95), 1),
            "max": round(max(ages, default=float("nan")), 1),
        },
        "fault_events": sorted(faults),
    }


def video_client(base: str, streams: str, seconds: float, out: dict) -> None:
    counts: dict[str, int] = {}
    lat: dict[str, list[float]] = {}
    with connect(f"ws://{base}/ws/video?streams={streams}", max_size=None, additional_headers=AUTH) as ws:
        end = time.time() + seconds
        while time.time() < end:
            header, _ = unpack_ws_frame(ws.recv())
            name = header["stream"]
            counts[name] = counts.get(name, 0) + 1
            lat.setdefault(name, []).append(1e3 * (time.time() - header["t_encoded_wall_s"]))
    out.update(
        {
            n: {
                "fps": round(c / seconds, 1),
                "p50_ms": round(pct(lat[n], 0.5), 2),
                "p95_ms": round(pct(lat[n], 0.95), 2),
            }
            for n, c in counts.items()
        }
    )


def mjpeg_client(base: str, seconds: float, out: dict) -> None:
    frames = 0
    mjpeg = urllib.request.Request(f"http://{base}/api/streams/front.mjpg", headers=AUTH)
    with urllib.request.urlopen(mjpeg, timeout=10) as res:
        end = time.time() + seconds
        while time.time() < end:
            line = res.readline()
            if line.startswith(b"Content-Length:"):
                n = int(line.split(b":")[1])
                res.readline()
                res.read(n)
                frames += 1
    out["front_mjpeg_fps"] = round(frames / seconds, 1)


def post(base: str, path: str, body: dict) -> dict:
    req = urllib.request.Request(
        f"http://{base}{path}",
        data=json.dumps(body).encode(),
        headers={"Content-Type": "application/json", **AUTH},
        method="POST",
    )
    with urllib.request.urlopen(req, timeout=30) as res:
        return json.loads(res.read())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine_reference import measure_reference

    reference = measure_reference()  # before the server starts: the machine, not the server's load
    print(reference.line(), flush=True)
    port = free_port()
    base = f"127.0.0.1:{port}"
    data = tempfile.mkdtemp(prefix="bench-server-")
    AUTH.update(add_user(Path(data), "bench", "operator"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--data-dir", data, "--port", str(port)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        deadline = time.time() + 60
        while True:
            try:
                urllib.request.urlopen(f"http://{base}/api/health", timeout=1).read()
                break
            except OSError:
                if time.time() > deadline:
                    raise SystemExit("server did not start") from None
                time.sleep(0.3)
        time.sleep(1.0)
        results: dict = {"benchmark": "bench_server", "machine_reference": reference.as_dict(),
                         "telemetry_idle": telemetry(base, args.seconds)}
        post(base, "/api/sim/scripted", {"record": True, "task": "benchmark episode"})
        outs: list[dict] = [{}, {}, {}]
        threads = [
            threading.Thread(
                target=video_client,
                args=(base, "front,wrist,tactile_left,tactile_right", args.seconds, outs[i]),
            )
            for i in range(2)
        ]
        threads.append(threading.Thread(target=mjpeg_client, args=(base, args.seconds, outs[2])))
        cpu0, t0 = cpu_seconds(proc.pid), time.time()
        for t in threads:
            t.start()
        results["telemetry_streaming_recording"] = telemetry(base, args.seconds)
        for t in threads:
            t.join()
        cpu = (cpu_seconds(proc.pid) - cpu0) / (time.time() - t0)
        results["video_client_1"], results["video_client_2"], results["mjpeg"] = outs
        results["server_cpu_pct_of_one_core"] = round(100 * cpu, 1)
        results["host_cpus"] = os.cpu_count()
        results["load_avg_1m"] = round(os.getloadavg()[0], 2)
        print(json.dumps(results, indent=2))
        if args.json is not None:
            args.json.write_text(json.dumps(results, indent=2) + "\n")
    finally:
        proc.terminate()
        proc.wait(20)
    return 0


if __name__ == "__main__":
    sys.exit(main())
