"""The built-in job kinds: ``export``, ``train`` (our ACT, the contract's ``train`` command),
``lerobot-train`` (the real ``lerobot-train`` in a separate Python environment) and ``evaluate``
(``server/evaluate_job.py``: policy trials in the simulated station).

Variants are the paper's policy variants (Table "Policy variants"): ``reflex`` (reflex-data policy),
``screened-manual`` (visually screened manual-data policy: train on a screened selection),
``reflex+dyn`` (reflex data + the gripper dynamics loss) and ``tactile-images`` (vision + left/right
tactile images). Only ``tactile-images`` uses the tactile videos; every other variant is
tactile-free, so ``lerobot-train`` exports the data without them.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field

from server.jobs.kinds import Artifact, JobContext, JobKind, ParamError
from server.jobs.sources import resolve_source

Variant = Literal["reflex", "screened-manual", "reflex+dyn", "tactile-images"]
VARIANT_INPUTS: dict[str, str] = {
    "reflex": "rgb",
    "screened-manual": "rgb",
    "reflex+dyn": "rgb",
    "tactile-images": "rgb+tactile",
}
DatasetName = Annotated[
    str | None, Field(min_length=1, max_length=4096, description="dataset name in the index, or its path")
]
SelectionId = Annotated[int | None, Field(ge=1, le=2**63 - 1, description="a screened selection's id")]
OutputName = Annotated[str | None, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")]
Steps = Annotated[int, Field(ge=1, le=100_000_000)]
Seed = Annotated[int, Field(ge=0, le=2**32 - 1)]
Override = Annotated[str, Field(pattern=r"^[a-z_][a-z0-9_.]*=[^\s=]+$", max_length=256)]
PROGRESS = "progress.jsonl"


def _cli(ctx: JobContext, *args: str) -> list[str]:
    return [ctx.python, "-m", "server.cli", *args]


def _tactile_video_keys() -> list[str]:
    from storage.features import TACTILE_CAMERAS, image_key

    return [image_key(c) for c in TACTILE_CAMERAS]


def _present(root: Path, keys: list[str]) -> list[str]:
    from storage.reader import DatasetReader

    have = set(DatasetReader(root).video_keys)
    return [k for k in keys if k in have]


# ------------------------------------------------------------------------------------------- export


@dataclass(frozen=True, slots=True)
class ExportParams:
    """Export a dataset's episodes (or a screened selection) as a new LeRobot v3.0 dataset under
    ``<data dir>/datasets/<output_name>``, indexed when done."""

    dataset: DatasetName = None
    selection_id: SelectionId = None
    episodes: Annotated[list[Annotated[int, Field(ge=0)]] | None, Field(min_length=1, max_length=100_000)] = (
        None
    )
    output_name: OutputName = None
    drop_tactile_video: bool = False


def _export_dest(params: ExportParams, ctx: JobContext) -> Path:
    name = params.output_name or f"export-job-{ctx.job_id}"
    return (ctx.data_dir / "datasets" / name).resolve()


def _check_export(params: ExportParams, ctx: JobContext) -> None:
    resolve_source(ctx.index, ctx.data_dir, params.dataset, params.selection_id, params.episodes,
                   include_interrupted=True)  # an export copies what it is given; training filters
    dest = _export_dest(params, ctx)
    if params.output_name and dest.exists():
        raise ParamError(("output_name",), f"{dest} exists; an export is written to a new directory")


def _export_command(params: ExportParams, ctx: JobContext) -> list[str]:
    source = resolve_source(ctx.index, ctx.data_dir, params.dataset, params.selection_id, params.episodes,
                            include_interrupted=True)
    drop = _present(source.root, _tactile_video_keys()) if params.drop_tactile_video else []
    rule = {
        "job_id": ctx.job_id,
        "source_dataset": source.name,
        "selection_id": source.selection_id,
        "dropped_video_keys": drop,
    }
    argv = _cli(
        ctx,
        "export-dataset",
        "--source",
        str(source.root),
        "--episodes",
        ",".join(map(str, source.episode_indices)),
        "--out",
        str(_export_dest(params, ctx)),
        "--progress",
        str(ctx.run_dir / PROGRESS),
        "--rule-json",
        json.dumps(rule),
        "--db",
        ctx.index_url,
    )
    for key in drop:
        argv += ["--drop-video", key]
    return argv


def _export_artifacts(params: ExportParams, run_dir: Path) -> list[Artifact]:
    out = []
    record = run_dir / "export.json"
    if record.is_file():
        info = json.loads(record.read_text())
        out.append(
            Artifact(
                "dataset",
                Path(info["root"]),
                Path(info["root"]).name,
                {"episodes": info.get("episodes"), "frames": info.get("frames")},
            )
        )
    return out


EXPORT = JobKind(
    name="export",
    params_type=ExportParams,
    command=_export_command,
    check=_check_export,
    progress_files=lambda p, run: [run / PROGRESS],
    total_steps=lambda p: 0,
    artifacts=_export_artifacts,
    resumable=False,
    description="export a dataset or a screened selection as a new LeRobot v3.0 dataset (progress: frames)",
)


# -------------------------------------------------------------------------------------------- train


@dataclass(frozen=True, slots=True)
class TrainParams:
    """Our ACT with the paper's gripper dynamics loss (``reflex-station train``, from ``policy``)."""

    dataset: DatasetName = None
    selection_id: SelectionId = None
    variant: Variant = "reflex"
    preset: Literal["cpu", "paper"] = "cpu"
    steps: Steps = 2000
    batch: Annotated[int | None, Field(ge=1, le=4096)] = None
    seeds: Annotated[list[Seed], Field(min_length=1, max_length=32)] = field(default_factory=lambda: [42])
    dyn_loss_weight: Annotated[float, Field(gt=0, le=100)] = 0.1
    """Weight of the gripper dynamics loss, used by the ``reflex+dyn`` variant only."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    val_every: Annotated[int | None, Field(ge=1)] = None
    ckpt_every: Annotated[int | None, Field(ge=1)] = None
    overrides: Annotated[list[Override], Field(max_length=64)] = field(default_factory=list)
    """``KEY=VALUE`` config overrides passed as ``--set`` (e.g. ``dim_model=64``)."""
    include_interrupted: bool = False
    """Also train on episodes flagged interrupted (partial, recovered after a crash); out by default."""


def _train_runs(params: TrainParams, run_dir: Path) -> list[Path]:
    out = run_dir / "train"
    return [out] if len(params.seeds) == 1 else [out / f"seed-{s}" for s in params.seeds]


def _check_train(params: TrainParams, ctx: JobContext) -> None:
    if len(set(params.seeds)) != len(params.seeds):
        raise ParamError(("seeds",), "seeds repeat")
    if params.variant == "screened-manual" and params.selection_id is None:
        raise ParamError(("selection_id",), "the screened-manual variant trains on a screened selection")
    resolve_source(ctx.index, ctx.data_dir, params.dataset, params.selection_id,
                   include_interrupted=params.include_interrupted)


def _train_command(params: TrainParams, ctx: JobContext) -> list[str]:
    source = resolve_source(ctx.index, ctx.data_dir, params.dataset, params.selection_id,
                            include_interrupted=params.include_interrupted)
    argv = _cli(ctx, "train", "--dataset", str(source.root))
    if params.selection_id is not None:
        argv += ["--selection", str(params.selection_id)]
    if params.include_interrupted:
        argv += ["--include-interrupted"]
    argv += [
        "--preset",
        params.preset,
        "--inputs",
        VARIANT_INPUTS[params.variant],
        "--steps",
        str(params.steps),
    ]
    if params.variant == "reflex+dyn":
        argv += ["--dyn-loss", repr(params.dyn_loss_weight)]
    if params.batch is not None:
        argv += ["--batch", str(params.batch)]
    if len(params.seeds) == 1:
        argv += ["--seed", str(params.seeds[0])]
    else:
        argv += ["--seeds", ",".join(map(str, params.seeds))]
    argv += [
        "--out",
        str(ctx.run_dir / "train"),
        "--device",
        params.device,
        "--data-dir",
        str(ctx.data_dir),
        "--db",
        ctx.index_url,
    ]
    if params.val_every is not None:
        argv += ["--val-every", str(params.val_every)]
    if params.ckpt_every is not None:
        argv += ["--ckpt-every", str(params.ckpt_every)]
    for item in params.overrides:
        argv += ["--set", item]
    if ctx.resume:
        argv.append("--resume")
    return argv


def _train_artifacts(params: TrainParams, run_dir: Path) -> list[Artifact]:
    out: list[Artifact] = []
    for seed, run in zip(params.seeds, _train_runs(params, run_dir), strict=True):
        ckpts = run / "checkpoints"
        if ckpts.is_dir():
            for ckpt in sorted(p for p in ckpts.iterdir() if p.is_dir() and p.name.startswith("step-")):
                if (ckpt / "model.safetensors").is_file():
                    out.append(
                        Artifact(
                            "checkpoint",
                            ckpt,
                            f"seed {seed} {ckpt.name}",
                            {"seed": seed, "step": int(ckpt.name[5:])},
                        )
                    )
        if (run / "summary.json").is_file():
            out.append(Artifact("summary", run / "summary.json", f"seed {seed} summary", {"seed": seed}))
    return out


TRAIN = JobKind(
    name="train",
    params_type=TrainParams,
    command=_train_command,
    check=_check_train,
    progress_files=lambda p, run: [r / PROGRESS for r in _train_runs(p, run)],
    total_steps=lambda p: p.steps * len(p.seeds),
    artifacts=_train_artifacts,
    resumable=True,
    description="ACT with the gripper dynamics loss (reflex-station train); one run per seed",
)


# ------------------------------------------------------------------------------------ lerobot-train


LerobotArg = Annotated[str, Field(pattern=r"^--[A-Za-z0-9_.]+=\S*$", max_length=512)]


@dataclass(frozen=True, slots=True)
class LerobotTrainParams:
    """The real ``lerobot-train`` on an export of the data with only the streams the variant uses."""

    dataset: DatasetName = None
    selection_id: SelectionId = None
    variant: Variant = "reflex"
    policy: Literal["act", "pi05"] = "act"
    steps: Steps = 2000
    batch: Annotated[int, Field(ge=1, le=4096)] = 8
    seed: Seed = 1000
    device: Literal["auto", "cpu", "cuda"] = "auto"
    chunk_size: Annotated[int, Field(ge=1, le=1000)] = 100
    pretrained_backbone: bool = False
    """False passes ``--policy.pretrained_backbone_weights=null`` (no download: a station offline)."""
    log_freq: Annotated[int, Field(ge=1)] = 10
    save_freq: Annotated[int | None, Field(ge=1)] = None
    extra_args: Annotated[list[LerobotArg], Field(max_length=64)] = field(default_factory=list)
    include_interrupted: bool = False
    """Also train on episodes flagged interrupted (partial, recovered after a crash); out by default."""


def _check_lerobot(params: LerobotTrainParams, ctx: JobContext) -> None:
    if params.variant == "reflex+dyn":
        raise ParamError(
            ("variant",),
            "lerobot's policies have no gripper dynamics loss; train the "
            "reflex+dyn variant with the 'train' kind",
        )
    if params.variant == "screened-manual" and params.selection_id is None:
        raise ParamError(("selection_id",), "the screened-manual variant trains on a screened selection")
    if not ctx.lerobot_python or not Path(ctx.lerobot_python).is_file():
        raise ParamError(
            ("kind",),
            "no lerobot Python environment is configured: start the server with "
            "--lerobot-python PATH (tests/lerobot_compat/build_venv.sh builds one)",
        )
    if params.policy == "act" and params.chunk_size > 1000:
        raise ParamError(("chunk_size",), "too large")
    source = resolve_source(ctx.index, ctx.data_dir, params.dataset, params.selection_id,
                            include_interrupted=params.include_interrupted)
    if params.variant == "tactile-images" and len(_present(source.root, _tactile_video_keys())) < 2:
        raise ParamError(
            ("variant",), f"{source.name} has no tactile videos to train the tactile-images variant on"
        )


def _lerobot_command(params: LerobotTrainParams, ctx: JobContext) -> list[str]:
    source = resolve_source(ctx.index, ctx.data_dir, params.dataset, params.selection_id,
                            include_interrupted=params.include_interrupted)
    drop = [] if params.variant == "tactile-images" else _present(source.root, _tactile_video_keys())
    assert ctx.lerobot_python is not None
    run = ctx.run_dir
    lerobot_args = [
        "--dataset.repo_id=local/reflex_station_job",
        f"--dataset.root={run / 'dataset'}",
        "--dataset.video_backend=pyav",
        f"--policy.type={params.policy}",
        "--policy.push_to_hub=false",
        f"--steps={params.steps}",
        f"--batch_size={params.batch}",
        f"--seed={params.seed}",
        "--num_workers=0",
        f"--log_freq={params.log_freq}",
        f"--save_freq={params.save_freq or params.steps}",
        f"--output_dir={run / 'lerobot'}",
        f"--job_name=reflex_job_{ctx.job_id}",
        "--wandb.enable=false",
    ]
    if params.policy == "act":
        lerobot_args += [
            f"--policy.chunk_size={params.chunk_size}",
            f"--policy.n_action_steps={params.chunk_size}",
        ]
        if not params.pretrained_backbone:
            lerobot_args.append("--policy.pretrained_backbone_weights=null")
    if params.device != "auto":
        lerobot_args.append(f"--policy.device={params.device}")
    lerobot_args += list(params.extra_args)
    argv = _cli(
        ctx,
        "lerobot-train-job",
        "--source",
        str(source.root),
        "--episodes",
        ",".join(map(str, source.episode_indices)),
        "--dataset-out",
        str(run / "dataset"),
        "--lerobot-python",
        ctx.lerobot_python,
        "--output-dir",
        str(run / "lerobot"),
        "--progress",
        str(run / PROGRESS),
        "--total-steps",
        str(params.steps),
    )
    for key in drop:
        argv += ["--drop-video", key]
    if ctx.resume:
        argv.append("--resume")
    return [*argv, "--", *lerobot_args]


def _lerobot_artifacts(params: LerobotTrainParams, run_dir: Path) -> list[Artifact]:
    out: list[Artifact] = []
    if (run_dir / "dataset" / "meta" / "info.json").is_file():
        out.append(Artifact("dataset", run_dir / "dataset", "exported training data"))
    ckpts = run_dir / "lerobot" / "checkpoints"
    if ckpts.is_dir():
        for ckpt in sorted(p for p in ckpts.iterdir() if p.is_dir() and p.name.isdigit()):
            model = ckpt / "pretrained_model"
            if (model / "model.safetensors").is_file():
                out.append(Artifact("checkpoint", model, f"step {int(ckpt.name)}", {"step": int(ckpt.name)}))
    return out


LEROBOT_TRAIN = JobKind(
    name="lerobot-train",
    params_type=LerobotTrainParams,
    command=_lerobot_command,
    check=_check_lerobot,
    progress_files=lambda p, run: [run / PROGRESS],
    total_steps=lambda p: p.steps,
    artifacts=_lerobot_artifacts,
    resumable=True,
    description="the real lerobot-train (ACT, or pi05 on a GPU box) in a configured lerobot environment",
)


def default_kinds() -> list[JobKind]:
    from server.evaluate_job import evaluate_kind  # #12's kind: policy trials in the simulated station
    from server.experiment_job import experiment_kind  # the paper's experiment chain and its report

    return [TRAIN, LEROBOT_TRAIN, EXPORT, evaluate_kind(), experiment_kind()]


def shell_line(argv: list[str]) -> str:
    return shlex.join(argv)
