"""Training speed of the ACT policy (issue: policy training), with the machine reference beside it.

Figures:

1. train step time and samples/s (forward + backward + AdamW, the full loss with the dynamics term)
   for the ``cpu`` preset at batch 8 and the ``paper`` preset at batch 1, at each ``--threads``
   setting (0 = torch's default pool), on random inputs of the preset's shapes (data excluded);
   with ``--device cuda`` (or auto on a GPU machine) the ``paper`` preset at batch 8 there too;
2. data loading frames/s for the ``cpu`` preset's resolution: decoding each episode's front + wrist
   video with PyAV and resizing (no cache, what the cache build costs once), then reading the same
   frames back from the memory-mapped cache (what every later step, run and seed does), and a
   whole ``ChunkSampler`` batch of 8 from the cache;
3. the wall time of training the ``cpu`` preset for the simulated experiment, read from a finished
   run's ``summary.json`` (``--experiment-run RUN``; the run is ``reflex-station train`` on 30
   simulated reflex episodes) or run here (``--experiment-dataset PATH --experiment-steps N``).

Usage: python benchmarks/bench_train.py [--dataset PATH] [--max-episodes N] [--threads 1,0] [--repeat 5]
       [--skip-paper] [--device auto|cpu|cuda] [--experiment-run RUN]
       [--experiment-dataset PATH --experiment-steps N]
Without ``--dataset`` two simulated reflex episodes are collected into a temporary directory. The
median of ``--repeat`` timed steps is reported after one warm-up step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from benchmarks.machine_reference import measure_reference
from policy.config import preset
from policy.data import ChunkSampler, FrameCache, compute_normalization, load_episode_arrays
from policy.losses import act_loss
from policy.model import ACT, count_parameters
from storage.reader import DatasetReader


def step_time(name: str, batch: int, threads: int, repeat: int, device: torch.device) -> dict:
    if threads:
        torch.set_num_threads(threads)
    cfg, optim_cfg, _ = preset(name)
    torch.manual_seed(0)
    model = ACT(cfg).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=optim_cfg.lr, weight_decay=optim_cfg.weight_decay)
    state = torch.randn(batch, 7, device=device)
    images = [torch.randn(batch, 3, cfg.image_height, cfg.image_width, device=device)
              for _ in cfg.camera_keys]
    actions = torch.randn(batch, cfg.chunk_size, 7, device=device)
    pad = torch.zeros(batch, cfg.chunk_size, dtype=torch.bool, device=device)
    times = []
    for i in range(repeat + 1):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        pred, mu, lv = model(state, images, actions, pad)
        loss = act_loss(pred, actions, pad, mu, lv, 10.0, 0.1).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t0)
    s = statistics.median(times)
    return {"preset": name, "batch": batch, "threads": threads or torch.get_num_threads(),
            "device": str(device), "parameters": count_parameters(model),
            "image_hw": [cfg.image_height, cfg.image_width], "step_s": round(s, 4),
            "samples_per_s": round(batch / s, 2)}


def data_loading(dataset: Path, max_episodes: int | None) -> dict:
    cfg, _, _ = preset("cpu")
    reader = DatasetReader(dataset)
    episodes = reader.active_episode_indices()[:max_episodes]
    with tempfile.TemporaryDirectory() as tmp:
        cache = FrameCache(Path(tmp), cfg.image_height, cfg.image_width)
        t0 = time.perf_counter()
        for e in episodes:
            for key in cfg.camera_keys:
                cache.get(reader, e, key)
        decode_s = time.perf_counter() - t0
        frames = cache.decoded_frames
        again = FrameCache(Path(tmp), cfg.image_height, cfg.image_width)
        rng = np.random.default_rng(0)
        maps = [again.get(reader, e, k) for e in episodes for k in cfg.camera_keys]
        picks = [(int(rng.integers(len(maps))), None) for _ in range(4000)]
        t0 = time.perf_counter()
        total = 0
        for m, _ in picks:
            arr = maps[m]
            frame = np.array(arr[int(rng.integers(len(arr)))])
            total += int(frame[0, 0, 0])
        cached_s = time.perf_counter() - t0
        norm = compute_normalization(reader, cfg, episodes)
        arrays = load_episode_arrays(reader, cfg, norm, again, episodes)
        sampler = ChunkSampler(arrays, cfg.chunk_size, 0)
        t0 = time.perf_counter()
        for _ in range(50):
            sampler.sample(8)
        batch_s = (time.perf_counter() - t0) / 50
    return {"episodes": len(episodes), "resolution": [cfg.image_height, cfg.image_width],
            "uncached_frames_per_s": round(frames / decode_s, 1), "uncached_frames": frames,
            "cached_frames_per_s": round(len(picks) / cached_s, 1),
            "cached_batch8_ms": round(batch_s * 1e3, 3),
            "cached_over_uncached": round((len(picks) / cached_s) / (frames / decode_s), 1)}


def collect_small(tmp: Path) -> Path:
    subprocess.run([sys.executable, "-m", "server.cli", "collect", "--mode", "reflex", "--episodes", "2",
                    "--seed", "0", "--out", str(tmp)], check=True, capture_output=True)
    return next((tmp / "datasets").iterdir())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path)
    ap.add_argument("--threads", default="1,0")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--experiment-run", type=Path)
    ap.add_argument("--experiment-dataset", type=Path)
    ap.add_argument("--experiment-steps", type=int, default=2000)
    ap.add_argument("--skip-paper", action="store_true", help="skip the paper preset on the CPU")
    ap.add_argument("--max-episodes", type=int, help="data loading: only the first N episodes")
    args = ap.parse_args()
    ref = measure_reference()
    print(ref.line())
    out: dict = {"machine_reference": ref.as_dict(), "steps": [], "data": None, "experiment": None}
    cpu = torch.device("cpu")
    default_threads = torch.get_num_threads()
    for t in [int(x) for x in args.threads.split(",")]:
        torch.set_num_threads(t or default_threads)
        row = step_time("cpu", 8, t or default_threads, args.repeat, cpu)
        print(f"cpu preset, batch 8, {row['threads']} thread(s): {row['step_s']:.3f} s/step, "
              f"{row['samples_per_s']:.1f} samples/s ({row['parameters']:,} parameters, "
              f"{row['image_hw'][0]}x{row['image_hw'][1]})")
        out["steps"].append(row)
        if not args.skip_paper:
            row = step_time("paper", 1, t or default_threads, max(2, args.repeat // 2), cpu)
            print(f"paper preset, batch 1, {row['threads']} thread(s): {row['step_s']:.3f} s/step, "
                  f"{row['samples_per_s']:.2f} samples/s ({row['parameters']:,} parameters, "
                  f"{row['image_hw'][0]}x{row['image_hw'][1]})")
            out["steps"].append(row)
    torch.set_num_threads(default_threads)
    want_cuda = args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
    if want_cuda:
        gpu = torch.device("cuda")
        for batch in (1, 8):
            row = step_time("paper", batch, 0, args.repeat, gpu)
            print(f"paper preset on {torch.cuda.get_device_name(0)}, batch {batch}: "
                  f"{row['step_s']:.4f} s/step, "
                  f"{row['samples_per_s']:.1f} samples/s")
            out["steps"].append(row)
    else:
        print("no CUDA device: the paper preset's GPU step time is not measured here")
    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset or collect_small(Path(tmp))
        d = data_loading(dataset, args.max_episodes)
        print(f"data loading at {d['resolution'][0]}x{d['resolution'][1]}, {d['episodes']} episodes: "
              f"no cache (PyAV decode + resize) {d['uncached_frames_per_s']:.0f} frames/s; from the cache "
              f"{d['cached_frames_per_s']:.0f} frames/s ({d['cached_over_uncached']}x); a batch of 8 "
              f"from the cache {d['cached_batch8_ms']:.2f} ms")
        out["data"] = d
    if args.experiment_dataset is not None:
        with tempfile.TemporaryDirectory() as tmp:
            run = Path(tmp) / "run"
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "server.cli", "train",
                            "--dataset", str(args.experiment_dataset),
                            "--preset", "cpu", "--steps", str(args.experiment_steps), "--seed", "42",
                            "--out", str(run), "--threads", "1"], check=True)
            summary = json.loads((run / "summary.json").read_text())
            summary["process_wall_s"] = time.perf_counter() - t0
    elif args.experiment_run is not None:
        summary = json.loads((args.experiment_run / "summary.json").read_text())
    else:
        summary = None
    if summary is not None:
        exp = {k: summary[k] for k in ("steps", "batch", "wall_s", "initial_val_l1", "val_l1", "val_l1_ratio",
                                       "val_gripper_mae_mm", "parameters")}
        exp["episodes"] = len(summary["train_episodes"]) + len(summary["val_episodes"])
        print(f"simulated experiment ({exp['episodes']} episodes, cpu preset, {exp['steps']} steps, batch "
              f"{exp['batch']}): {exp['wall_s'] / 60:.1f} min wall; val L1 {exp['initial_val_l1']:.4f} → "
              f"{exp['val_l1']:.4f} ({100 * exp['val_l1_ratio']:.1f} % of initial), validation gripper error "
              f"{exp['val_gripper_mae_mm']:.2f} mm")
        out["experiment"] = exp
    print(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
