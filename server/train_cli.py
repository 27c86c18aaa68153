"""``reflex-station train``: ACT (+ the paper's gripper dynamics loss) on a station dataset.

Exit 0 on success, 2 on bad input (one line on stderr), 1 when training itself fails.
The work is ``policy.train.run_training`` / ``run_plan``; this module only parses and reports.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from typing import Any

from server.cli import EXIT_OK, fail


def _parse_seeds(text: str) -> list[int]:
    from policy.config import PAPER_SEEDS

    if text.strip().lower() == "paper":
        return list(PAPER_SEEDS)
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds takes comma-separated integers or 'paper', got {text!r}") \
            from None
    if not seeds:
        raise argparse.ArgumentTypeError("--seeds needs at least one seed")
    return seeds


def build_config(args: argparse.Namespace, seed: int) -> Any:
    import dataclasses

    from policy.config import TrainConfig, apply_overrides, preset

    policy, optim, default_batch = preset(args.preset, args.inputs)
    cfg = TrainConfig(dataset=args.dataset, out=args.out, steps=args.steps, seed=seed,
                      selection=args.selection, include_interrupted=args.include_interrupted,
                      data_dir=args.data_dir, db_url=args.db, policy=policy,
                      optim=optim,
                      dyn_loss=args.dyn_loss, batch=args.batch or default_batch, device=args.device,
                      resume=args.resume, cache_dir=args.cache_dir, threads=args.threads)
    for name in ("val_every", "ckpt_every"):
        if getattr(args, name) is not None:
            cfg = dataclasses.replace(cfg, **{name: getattr(args, name)})
    return apply_overrides(cfg, args.set or []).validate()


def _run(args: argparse.Namespace) -> int:
    from controller.config_loader import ConfigError
    from policy.checkpoint import CheckpointError
    from policy.data import DataError
    from policy.train import RunExistsError, run_plan, run_training

    if (args.seed is None) == (args.seeds is None):
        return fail("train", "give exactly one of --seed S or --seeds S1,S2,...")
    try:
        cfg = build_config(args, args.seed if args.seed is not None else args.seeds[0])
        if args.seeds is not None:
            run_plan(cfg, args.seeds)
        else:
            run_training(cfg)
    except (ConfigError, DataError, CheckpointError, RunExistsError) as exc:
        return fail("train", str(exc))
    except KeyboardInterrupt:
        print("reflex-station train: interrupted; resume with --resume", file=sys.stderr)
        return 1
    except Exception as exc:  # a failure of training itself, not of the request
        traceback.print_exc()
        print(f"reflex-station train: training failed: {exc}", file=sys.stderr)
        return 1
    return EXIT_OK


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train", help="train an ACT policy (optionally with the paper's gripper dynamics loss)",
        description="Train ACT on a station dataset. RUN = --out (one seed) or OUT/seed-<S> (--seeds). "
        "Writes RUN/progress.jsonl, RUN/checkpoints/step-XXXXXXXX/ (safetensors, config, normalization, "
        "dataset fingerprint, train state) and RUN/summary.json.")
    p.add_argument("--dataset", required=True,
                   help="dataset path, or a name under DATA_DIR/datasets or in the index")
    p.add_argument("--selection", type=int, help="a screened selection id from the index (its episodes only)")
    p.add_argument("--include-interrupted", action="store_true",
                   help="also train on episodes flagged interrupted (partial, recovered after a crash or "
                   "kill); left out by default")
    p.add_argument("--preset", choices=("cpu", "paper"), default="cpu",
                   help="cpu: small, 96x128 (trains on 2 cores); paper: the paper's 18M ACT at 480x640")
    p.add_argument("--dyn-loss", type=float, default=0.0, metavar="LAMBDA",
                   help="weight of the gripper dynamics loss (the paper's Experiment 2: 0.1; default 0: off)")
    p.add_argument("--inputs", choices=("rgb", "rgb+tactile"), default="rgb",
                   help="rgb: front + wrist + state (tactile-free); rgb+tactile adds both tactile images")
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--batch", type=int, help="batch size (default: the preset's, 8)")
    p.add_argument("--seed", type=int)
    p.add_argument("--seeds", type=_parse_seeds, help="comma-separated seeds run in turn, or 'paper' "
                   "(42,3407,2025,7,123)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue RUN from checkpoints/latest")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda[:N]")
    p.add_argument("--val-every", type=int, help="validation period in steps (default 100)")
    p.add_argument("--ckpt-every", type=int, help="checkpoint period in steps (default 500)")
    p.add_argument("--data-dir", default="station-data", help="station data directory (for dataset names)")
    p.add_argument("--db", help="index database URL (default sqlite:///DATA_DIR/index.sqlite)")
    p.add_argument("--cache-dir", help="decoded-frame cache (default ~/.cache/reflex-station/frames)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override any config field, e.g. --set dim_model=64 --set lr=3e-4 (repeatable)")
    p.set_defaults(handler=_run)
