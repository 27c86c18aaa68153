"""Recording benchmark: 30 fps, two 480x640 RGB + two 240x320 tactile streams, next to a 25 Hz loop.

Measures, for ``--seconds`` of recording (default 60):
* refused (dropped) frames — target 0;
* the 25 Hz loop's period deviation p99 while recording vs. the same loop alone — target unchanged;
* ``add_frame`` call time (the producer never waits on the encoder);
* stop → durable episode (``save_episode``) — target <= 1 s;
* the same frames through lerobot 0.6.1's own ``add_frame``/``save_episode``/``finalize`` (default
  settings, in the Python 3.12 venv, as a subprocess) and the ratio of the stop-to-durable times.

The 25 Hz loop is the real ``controller.loop.ControlLoop`` running the real reflex with its step log.
Usage: python benchmarks/bench_recording.py [--seconds 60] [--no-lerobot] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

FPS = 30
LOOP_PERIOD_S = 0.04
FRONT = (480, 640, 3)
TACTILE = (240, 320, 3)
REPO = Path(__file__).resolve().parent.parent


class Synthetic:
    """Moving content (a textured scene panning 3 px/frame plus a moving square) — deterministic."""

    def __init__(self, shape: tuple[int, int, int], seed: int) -> None:
        rng = np.random.default_rng(seed)
        h, w, _ = shape
        pad = 3 * 40 * FPS
        y, x = np.mgrid[0:h, 0:w + pad]
        base = np.stack([(x * 0.7 + y * 0.3) % 256, (y * 0.9) % 256, (x * 0.2 + 80) % 256], -1)
        noise = rng.integers(0, 40, (h // 8, (w + pad) // 8, 3)).repeat(8, 0).repeat(8, 1)
        self.base = (base + noise[:h, : w + pad]).astype(np.uint8)
        self.shape = shape

    def frame(self, i: int) -> np.ndarray:
        h, w, _ = self.shape
        off = (3 * i) % (self.base.shape[1] - w)
        img = np.ascontiguousarray(self.base[:, off:off + w])
        s = h // 6
        cy, cx = (h // 2 + int(h / 4 * np.sin(i / 15))), (w // 2 + int(w / 4 * np.cos(i / 20)))
        img[max(0, cy - s):cy + s, max(0, cx - s):cx + s] = (200, 40, 40)
        return img


def streams() -> dict[str, Synthetic]:
    return {"front": Synthetic(FRONT, 1), "wrist": Synthetic(FRONT, 2),
            "tactile_left": Synthetic(TACTILE, 3), "tactile_right": Synthetic(TACTILE, 4)}


class LoopProbe:
    """The real 25 Hz ``ControlLoop`` stepping the real reflex (``bench_loop``'s rig: prebuilt grasp
    metrics, a toy gripper), with its CSV step log on; reports the period deviation of its ticks."""

    def __init__(self) -> None:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_loop import Rig

        from controller.loop import ControlLoop, LoopConfig
        from controller.reflex import ReflexConfig, ReflexController, ReflexThresholds

        self._dir = Path(tempfile.mkdtemp(prefix="bench_recording_loop_"))
        rig = Rig(time.monotonic)
        config = ReflexConfig()
        self.loop = ControlLoop(
            LoopConfig(period_s=LOOP_PERIOD_S, ring_size=10_000, log_path=self._dir / "steplog.csv"),
            ReflexController(config, ReflexThresholds.default(config)),
            tactile=rig.tactile, intent=rig.intent, gripper=rig.gripper, actuate=rig.actuate,
        )

    def start(self) -> LoopProbe:
        self.loop.start()
        return self

    def stop(self) -> dict[str, float]:
        self.loop.stop()
        periods = np.asarray([r.period_s for r in self.loop.history()], dtype=float)
        stats = self.loop.stats
        self.loop.close()
        shutil.rmtree(self._dir, ignore_errors=True)
        dev = np.abs(periods[np.isfinite(periods)] - LOOP_PERIOD_S)
        return {"ticks": int(stats.ticks), "overruns": int(stats.overruns),
                "period_dev_p50_ms": float(np.percentile(dev, 50) * 1e3),
                "period_dev_p99_ms": float(np.percentile(dev, 99) * 1e3),
                "period_dev_max_ms": float(dev.max() * 1e3)}


def station_frame(i: int, images: dict[str, np.ndarray]) -> dict:
    from controller.types import Frame, SideMetrics, TactileMetrics
    from storage.features import station_frame as build

    def side(k: float) -> SideMetrics:
        return SideMetrics(0.2 * k, 0.1, 0.0, 0.0, 0.5, 0.1, 0.01, False, i, i / FPS)

    cams = {c: Frame(img, i, time.monotonic()) for c, img in images.items()}
    st = np.full(7, i * 1e-3, np.float32)
    return build(state=st, action=st, leader_command=np.zeros(6, np.float32),
                 metrics=TactileMetrics(side(1.0), side(1.2)), reflex_state="holding", cameras=cams,
                 t_s=time.monotonic())


def run_ours(seconds: float, root: Path) -> dict:
    from storage.features import reflex_state_names, station_features
    from storage.writer import DatasetWriter

    gen = streams()
    n = int(seconds * FPS)
    probe = LoopProbe().start()
    time.sleep(min(10.0, seconds / 3))
    baseline = probe.stop()

    writer = DatasetWriter(root, station_features(), enums={"reflex.state": reflex_state_names()})
    probe = LoopProbe().start()
    writer.start_episode("benchmark")
    add_s, refused = [], 0
    t0 = time.monotonic()
    for i in range(n):
        delay = t0 + i / FPS - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        frame = station_frame(i, {c: g.frame(i) for c, g in gen.items()})
        a = time.perf_counter()
        refused += not writer.add_frame(frame).accepted
        add_s.append(time.perf_counter() - a)
    record_wall = time.monotonic() - t0
    stop = time.perf_counter()
    report = writer.save_episode()
    durable_s = time.perf_counter() - stop
    recording = probe.stop()
    writer.close()
    add = np.asarray(add_s) * 1e3
    size = sum(p.stat().st_size for p in root.rglob("*.mp4"))
    return {"frames_offered": n, "frames_saved": report.length, "refused_frames": refused,
            "report_refused_frames": report.refused_frames, "max_queue_depth": report.max_queue_depth,
            "record_wall_s": record_wall, "stop_to_durable_s": durable_s,
            "add_frame_ms_p50": float(np.percentile(add, 50)),
            "add_frame_ms_p99": float(np.percentile(add, 99)),
            "add_frame_ms_max": float(add.max()), "loop_alone": baseline, "loop_recording": recording,
            "video_mb": size / 1e6}


def run_lerobot(seconds: float, root: Path) -> dict:
    """Runs inside the lerobot 0.6.1 venv: the same frames through LeRobotDataset's own recorder."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    gen = streams()
    n = int(seconds * FPS)
    feats = {"observation.state": {"dtype": "float32", "shape": (7,), "names": None},
             "action": {"dtype": "float32", "shape": (7,), "names": None}}
    for cam, g in gen.items():
        feats[f"observation.images.{cam}"] = {"dtype": "video", "shape": g.shape,
                                               "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create("local/bench", fps=FPS, features=feats, root=root, use_videos=True)
    add_s = []
    for i in range(n):
        frame = {"task": "benchmark", "observation.state": np.full(7, i * 1e-3, np.float32),
                 "action": np.full(7, i * 1e-3, np.float32)}
        for cam, g in gen.items():
            frame[f"observation.images.{cam}"] = g.frame(i)[..., ::-1].copy()  # ours got BGR Frames
        a = time.perf_counter()
        ds.add_frame(frame)
        add_s.append(time.perf_counter() - a)
    stop = time.perf_counter()
    ds.save_episode()
    ds.finalize()  # lerobot's parquet files have no footer (not durable) until finalize
    durable_s = time.perf_counter() - stop
    add = np.asarray(add_s) * 1e3
    return {"frames": n, "stop_to_durable_s": durable_s, "add_frame_ms_p50": float(np.percentile(add, 50)),
            "add_frame_ms_p99": float(np.percentile(add, 99))}


def lerobot_python() -> Path | None:
    sys.path.insert(0, str(REPO / "tests" / "lerobot_compat"))
    from venv_helper import venv_python

    return venv_python(build=False)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--no-lerobot", action="store_true")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--lerobot-child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.lerobot_child:
        print(json.dumps(run_lerobot(args.seconds, args.lerobot_child)))
        return 0
    sys.path.insert(0, str(REPO))
    work = Path(tempfile.mkdtemp(prefix="bench-recording-"))
    try:
        result = {"seconds": args.seconds, "ours": run_ours(args.seconds, work / "ours")}
        python = None if args.no_lerobot else lerobot_python()
        if python is not None:
            proc = subprocess.run([str(python), __file__, "--seconds", str(args.seconds), "--lerobot-child",
                                   str(work / "lerobot")], capture_output=True, text=True,
                                  env={"HF_HUB_OFFLINE": "1", "SVT_LOG": "1", "PATH": "/usr/bin:/bin"})
            try:
                result["lerobot"] = json.loads(proc.stdout.strip().splitlines()[-1])
                result["durable_ratio_lerobot_over_ours"] = (result["lerobot"]["stop_to_durable_s"]
                                                             / result["ours"]["stop_to_durable_s"])
            except (IndexError, ValueError):
                result["lerobot"] = {"error": (proc.stdout + proc.stderr)[-2000:]}
        elif not args.no_lerobot:
            result["lerobot"] = "skipped: lerobot venv not built (bash tests/lerobot_compat/build_venv.sh)"
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text)
    ours = result["ours"]
    ok = ours["refused_frames"] == 0 and ours["stop_to_durable_s"] <= 1.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
