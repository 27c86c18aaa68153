"""LeRobot 0.6.1 compatibility check, run INSIDE the Python 3.12 lerobot venv (not the station's 3.11).

For each dataset root: ``LeRobotDataset(repo_id, root=ROOT)`` must load offline; every index must
decode every camera at its timestamp (pyav backend, and torchcodec when it can load); ``item["task"]``
must be the episode's task string; parquet values and decoded frames are compared with the expected
values in an optional ``.npz`` (written by the test that recorded the dataset). Optionally runs
``lerobot-train --policy.type=act`` for a few CPU steps and a ``LeRobotDataset.resume`` round on a copy.

Prints one JSON object; exit 0 when every check passed, 1 otherwise.
Usage: python check_dataset.py ROOT [ROOT ...] [--expected ROOT=FILE.npz ...] [--train] [--resume]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import traceback
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np


def _load(root: Path, backend: str | None, **kw):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/reflex_station_check", root=root, video_backend=backend, **kw)


def check_root(root: Path, expected: Path | None, backend: str, max_abs_mean: float) -> dict:
    info = json.loads((root / "meta" / "info.json").read_text())
    if info["total_episodes"] == 0:  # nothing saved yet (lerobot cannot open an empty dataset either)
        return {"root": str(root), "skipped": "no saved episode"}
    ds = _load(root, backend)
    out: dict = {"root": str(root), "backend": backend, "frames": len(ds), "episodes": ds.num_episodes}
    assert len(ds) == info["total_frames"], f"len {len(ds)} != total_frames {info['total_frames']}"
    assert ds.num_episodes == info["total_episodes"]
    cams = ds.meta.video_keys
    exp = np.load(expected, allow_pickle=False) if expected else None
    worst = 0.0
    decoded = 0
    for idx in range(len(ds)):
        item = ds[idx]
        ep = int(item["episode_index"])
        fi = int(item["frame_index"])
        assert isinstance(item["task"], str), f"index {idx}: task is {type(item['task']).__name__}, not str"
        assert abs(float(item["timestamp"]) - fi / ds.fps) < 1e-4
        for cam in cams:
            img = item[cam]
            h, w, _ = ds.meta.features[cam]["shape"]
            assert tuple(img.shape) == (3, h, w), f"{cam} at {idx}: shape {tuple(img.shape)}"
            decoded += 1
            if exp is not None:
                want = exp[f"ep{ep}/{cam}"][fi].astype(np.float32) / 255.0
                got = img.numpy().transpose(1, 2, 0)
                err = float(np.abs(got - want).mean())
                worst = max(worst, err)
                assert err < max_abs_mean, f"{cam} ep {ep} frame {fi}: mean abs error {err:.4f}"
        if exp is not None:
            assert item["task"] == str(exp[f"ep{ep}/task"]), f"index {idx}: task {item['task']!r}"
            np.testing.assert_array_equal(item["observation.state"].numpy(),
                                          exp[f"ep{ep}/observation.state"][fi])
            np.testing.assert_array_equal(item["action"].numpy(), exp[f"ep{ep}/action"][fi])
    out.update(decoded_images=decoded, worst_mean_abs_error=worst, cameras=cams)
    # An episode subset loads and indexes too (training on non-deleted episodes uses this).
    if ds.num_episodes > 1:
        sub = _load(root, backend, episodes=[ds.num_episodes - 1])
        item = sub[len(sub) - 1]
        assert int(item["episode_index"]) == ds.num_episodes - 1
        out["subset_frames"] = len(sub)
    stats = ds.meta.stats
    for key in ds.meta.features:
        assert key in stats, f"stats.json lacks {key}"
        for s in ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"):
            assert s in stats[key], f"stats.json {key} lacks {s}"
    return out


def torchcodec_env() -> dict | None:
    """LD_LIBRARY_PATH that lets torchcodec load PyAV's bundled FFmpeg (reference §10.2), or None."""
    import av

    libs = Path(av.__file__).resolve().parent.parent / "av.libs"
    if not libs.is_dir():
        return None
    link_dir = Path(tempfile.mkdtemp(prefix="tc-ffmpeg-"))
    for soname in ("libavutil.so.59", "libavcodec.so.61", "libavformat.so.61", "libavdevice.so.61",
                   "libavfilter.so.10", "libswscale.so.8", "libswresample.so.5"):
        stem = soname.split(".so")[0]
        found = sorted(libs.glob(f"{stem}-*.so*")) or sorted(libs.glob(f"{stem}*.so*"))
        if found:
            (link_dir / soname).symlink_to(found[0])
    env = dict(os.environ)
    env["LD_LIBRARY_PATH"] = f"{link_dir}:{libs}:{env.get('LD_LIBRARY_PATH', '')}"
    return env


def run_train(root: Path, steps: int) -> dict:
    out_dir = Path(tempfile.mkdtemp(prefix="act-train-")) / "out"
    exe = Path(sys.executable).with_name("lerobot-train")
    cmd = [str(exe), "--dataset.repo_id=local/reflex_station_check", f"--dataset.root={root}",
           "--dataset.video_backend=pyav", "--policy.type=act", "--policy.device=cpu",
           "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null",
           "--policy.chunk_size=10", "--policy.n_action_steps=10", f"--steps={steps}", "--batch_size=2",
           "--num_workers=0", "--log_freq=1", f"--save_freq={steps}", f"--output_dir={out_dir}",
           "--job_name=act_check", "--wandb.enable=false"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    ok = proc.returncode == 0 and (out_dir / "checkpoints").is_dir()
    result = {"train_rc": proc.returncode, "train_ok": ok}
    if not ok:
        result["train_tail"] = (proc.stdout + proc.stderr)[-4000:]
    shutil.rmtree(out_dir.parent, ignore_errors=True)
    return result


def run_resume(root: Path) -> dict:
    """lerobot itself appends one episode to a copy of our dataset; the result must still load."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    copy = Path(tempfile.mkdtemp(prefix="resume-")) / "ds"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns(".staging", ".reflex-station.lock"))
    ds = LeRobotDataset.resume("local/reflex_station_check", root=copy, video_backend="pyav")
    feats = ds.meta.features
    for _ in range(3):
        frame = {"task": "lerobot resume"}
        for key, ft in feats.items():
            if key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
                continue
            shape = tuple(ft["shape"])
            if ft["dtype"] == "video":
                frame[key] = np.zeros(shape, dtype=np.uint8)
            else:
                frame[key] = np.zeros(shape, dtype=ft["dtype"])
        ds.add_frame(frame)
    ds.save_episode()
    ds.finalize()
    again = _load(copy, "pyav")
    item = again[len(again) - 1]
    result = {"resume_ok": item["task"] == "lerobot resume", "resume_episodes": again.num_episodes}
    shutil.rmtree(copy.parent, ignore_errors=True)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("roots", nargs="+", type=Path)
    parser.add_argument("--expected", action="append", default=[], help="ROOT=FILE.npz")
    parser.add_argument("--backend", default="pyav")
    parser.add_argument("--torchcodec", action="store_true", help="also check with torchcodec (subprocess)")
    parser.add_argument("--train", action="store_true")
    parser.add_argument("--train-steps", type=int, default=2)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--max-abs-mean", type=float, default=0.06)
    args = parser.parse_args(argv)
    expected = {Path(a.split("=", 1)[0]).resolve(): Path(a.split("=", 1)[1]) for a in args.expected}
    results: list[dict] = []
    ok = True
    for root in args.roots:
        try:
            res = check_root(root, expected.get(root.resolve()), args.backend, args.max_abs_mean)
            res["ok"] = True
        except Exception as exc:
            res = {"root": str(root), "ok": False, "error": f"{type(exc).__name__}: {exc}",
                   "traceback": traceback.format_exc()[-3000:]}
            ok = False
        results.append(res)
    summary: dict = {"lerobot_checks": results}
    if args.torchcodec and ok:
        env = torchcodec_env()
        cmd = [sys.executable, __file__, *map(str, args.roots), "--backend", "torchcodec",
               *[f"--expected={e}" for e in args.expected]]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900) if env else None
        if proc is None:
            summary["torchcodec"] = "skipped: PyAV libraries not found"
        else:
            try:
                summary["torchcodec"] = json.loads(proc.stdout.strip().splitlines()[-1])
            except (ValueError, IndexError):
                summary["torchcodec"] = {"ok": False, "tail": (proc.stdout + proc.stderr)[-3000:]}
            tc_ok = proc.returncode == 0
            summary["torchcodec_ok"] = tc_ok
            ok = ok and tc_ok
    if args.resume and ok:
        try:
            summary.update(run_resume(args.roots[0]))
        except Exception as exc:
            summary.update(resume_ok=False, resume_error=f"{type(exc).__name__}: {exc}",
                           resume_traceback=traceback.format_exc()[-3000:])
        ok = ok and summary["resume_ok"]
    if args.train and ok:
        summary.update(run_train(args.roots[0], args.train_steps))
        ok = ok and summary["train_ok"]
    summary["ok"] = ok
    print(json.dumps(summary))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
