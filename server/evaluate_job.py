"""The ``evaluate`` job kind: ``reflex-station evaluate`` launched through the jobs service (#11).

It is registered in ``server.jobs.builtin.default_kinds()``. The child records every trial as an
episode into ``<data dir>/datasets/eval-job-<id>`` and the shared index (so trials enter the blind
labeling queue), writes ``trials.csv`` / ``summary.json`` into the job's run directory and appends one
progress line per trial to ``<run dir>/progress.jsonl`` (``step`` = trials done of ``total_steps``).

``checkpoint`` names something inside the data directory only — a trained run or checkpoint
directory given relative to it (e.g. ``jobs/7/train``), or ``replay:<dataset name>#<episode>`` — so a
client can never point the child at an arbitrary path.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field

PROGRESS = "progress.jsonl"
REPLAY = "replay:"


@dataclass(frozen=True, slots=True)
class EvaluateParams:
    """Policy trials in the simulated station (``reflex-station evaluate``)."""

    checkpoint: Annotated[str, Field(min_length=1, max_length=4096)]
    trials: Annotated[int, Field(ge=1, le=10_000)] = 20
    condition: Literal["id", "ood", "disturbance"] = "id"
    arbiter: bool = True
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = 0
    schedule: Literal["act", "pi05"] = "act"
    g_close_mm: Annotated[float | None, Field(ge=0, le=70)] = None
    g_open_mm: Annotated[float | None, Field(ge=0, le=70)] = None
    device: Literal["auto", "cpu", "cuda"] = "cpu"


def resolve_checkpoint(checkpoint: str, data_dir: Path) -> str:
    """The ``--checkpoint`` argument for the child; ``ValueError`` when it is not inside ``data_dir``."""
    data_dir = Path(data_dir).resolve()
    if checkpoint.startswith(REPLAY):
        name, _, episode = checkpoint[len(REPLAY):].partition("#")
        if not name or "/" in name or name.startswith("."):
            raise ValueError("a replay checkpoint is replay:<dataset name>[#episode]")
        root = data_dir / "datasets" / name
        if not root.is_dir():
            raise ValueError(f"no dataset {name!r} under {data_dir / 'datasets'}")
        if episode and not episode.isdigit():
            raise ValueError(f"replay episode {episode!r} is not a whole number")
        return f"{REPLAY}{root}" + (f"#{episode}" if episode else "")
    path = (data_dir / checkpoint).resolve()
    if data_dir != path and data_dir not in path.parents:
        raise ValueError(f"checkpoint {checkpoint!r} is outside the data directory")
    if not path.is_dir():
        raise ValueError(f"checkpoint {checkpoint!r} is not a directory under the data directory")
    return str(path)


def evaluate_kind() -> Any:
    """The ``JobKind`` (imported lazily: ``server.jobs`` is the jobs service's package)."""
    from server.jobs.kinds import Artifact, JobContext, JobKind, ParamError

    def dataset_name(ctx: JobContext) -> str:
        return f"eval-job-{ctx.job_id}"

    def check(params: EvaluateParams, ctx: JobContext) -> None:
        try:
            resolve_checkpoint(params.checkpoint, ctx.data_dir)
        except ValueError as exc:
            raise ParamError(("checkpoint",), str(exc)) from None
        g_close = 55.0 if params.g_close_mm is None else params.g_close_mm
        g_open = 65.0 if params.g_open_mm is None else params.g_open_mm
        if g_open <= g_close:
            raise ParamError(("g_open_mm",), "must be > g_close_mm")

    def command(params: EvaluateParams, ctx: JobContext) -> list[str]:
        argv = [ctx.python, "-m", "server.cli", "evaluate",
                "--checkpoint", resolve_checkpoint(params.checkpoint, ctx.data_dir),
                "--trials", str(params.trials), "--condition", params.condition,
                "--arbiter", "on" if params.arbiter else "off", "--seed", str(params.seed),
                "--schedule", params.schedule, "--device", params.device,
                "--out", str(ctx.data_dir), "--db", ctx.index_url, "--dataset", dataset_name(ctx),
                "--report", str(ctx.run_dir), "--progress", str(ctx.run_dir / PROGRESS)]
        if params.g_close_mm is not None:
            argv += ["--g-close-mm", repr(params.g_close_mm)]
        if params.g_open_mm is not None:
            argv += ["--g-open-mm", repr(params.g_open_mm)]
        return argv

    def artifacts(params: EvaluateParams, run_dir: Path) -> list[Artifact]:
        out = []
        for name, kind in (("summary.json", "summary"), ("trials.csv", "table")):
            if (run_dir / name).is_file():
                out.append(Artifact(kind, run_dir / name, name))
        return out

    return JobKind(
        name="evaluate", params_type=EvaluateParams, command=command, check=check,
        progress_files=lambda p, run: [run / PROGRESS], total_steps=lambda p: p.trials,
        artifacts=artifacts, resumable=False,
        description="policy trials in the simulated station, policy-only or + arbiter (progress: trials)",
    )
