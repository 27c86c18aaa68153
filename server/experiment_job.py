"""The ``experiment`` job kind: ``reflex-station experiment`` launched through the jobs service.

It is registered in ``server.jobs.builtin.default_kinds()``. The child runs the whole plan inside the
job's run directory (``RUN/experiment``: its own simulated station, index, datasets, checkpoints and
``report.html``), so one experiment never mixes its demonstrations into the station's own datasets
and the report's relative video links stay valid where it is served (``/reports/{job id}/``).
Progress is one line per finished unit (collection per mode, label, pools, each training run, each
evaluation cell, the report). A resume reruns the same command: the runner skips every step already
complete and a training run continues from its checkpoint.

``plan_file`` names a TOML plan inside the data directory (never an arbitrary path). A plan that
waits for human labels cannot run as a job: its episodes live in the job's own index, which the
labeling pages do not serve; run it with ``reflex-station experiment`` from a station's data folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field

PROGRESS = "progress.jsonl"
OUT = "experiment"
REPORT = "report.html"
Step = Literal["collect", "label", "pools", "train", "evaluate", "report"]


@dataclass(frozen=True, slots=True)
class ExperimentParams:
    """The paper's experiment chain (``reflex-station experiment``) on a built-in plan or a plan file."""

    plan: Literal["paper", "quick", "multiseed"] = "paper"
    plan_file: Annotated[str | None, Field(min_length=1, max_length=4096)] = None
    until: Step | None = None


def resolve_plan_file(plan_file: str, data_dir: Path) -> Path:
    """The plan TOML inside ``data_dir``; ``ValueError`` when it is outside or missing."""
    data_dir = Path(data_dir).resolve()
    path = (data_dir / plan_file).resolve()
    if data_dir not in path.parents:
        raise ValueError(f"plan file {plan_file!r} is outside the data directory")
    if not path.is_file():
        raise ValueError(f"no plan file {plan_file!r} under the data directory")
    return path


def load_job_plan(params: ExperimentParams, data_dir: Path) -> Any:
    from experiment.plan import default_plan, load_plan, multiseed_plan, quick_plan

    if params.plan_file is not None:
        return load_plan(resolve_plan_file(params.plan_file, data_dir))
    return {"paper": default_plan, "quick": quick_plan, "multiseed": multiseed_plan}[params.plan]()


def experiment_kind() -> Any:
    """The ``JobKind`` (imported lazily: ``server.jobs`` is the jobs service's package)."""
    from controller.config_loader import ConfigError
    from experiment.plan import Labeling
    from experiment.runner import Experiment
    from server.jobs.kinds import Artifact, JobContext, JobKind, ParamError

    def check(params: ExperimentParams, ctx: JobContext) -> None:
        if params.plan_file is not None and params.plan != "paper":
            raise ParamError(("plan_file",), "give a built-in plan or a plan file, not both")
        try:
            plan = load_job_plan(params, ctx.data_dir)
        except ValueError as exc:  # ConfigError is a ValueError too
            field = "plan_file" if not isinstance(exc, ConfigError) or params.plan_file else "plan"
            raise ParamError((field,), str(exc)) from None
        if plan.label.panel is Labeling.HUMAN:
            raise ParamError(("plan_file",), "a plan labeled by humans cannot run as a job (its episodes "
                             "are in the job's own index); run `reflex-station experiment` instead")

    def command(params: ExperimentParams, ctx: JobContext) -> list[str]:
        argv = [ctx.python, "-m", "server.cli", "experiment"]
        if params.plan_file is not None:
            argv.append(str(resolve_plan_file(params.plan_file, ctx.data_dir)))
        elif params.plan != "paper":
            argv.append(f"--{params.plan}")
        argv += ["--out", str(ctx.run_dir / OUT), "--progress", str(ctx.run_dir / PROGRESS)]
        if params.until is not None:
            argv += ["--until", params.until]
        return argv

    def total_steps(params: ExperimentParams) -> int:
        # A plan file is not read here (no data directory at hand): its records carry the total.
        if params.plan_file is not None:
            return 0
        return Experiment(load_job_plan(params, Path(".")), Path(".")).total_units()

    def artifacts(params: ExperimentParams, run_dir: Path) -> list[Artifact]:
        out = []
        for name, kind in ((REPORT, "report"), ("trials.jsonl", "table"), ("plan.json", "summary")):
            path = run_dir / OUT / name
            if path.is_file():
                out.append(Artifact(kind, path, name))
        return out

    return JobKind(
        name="experiment", params_type=ExperimentParams, command=command, check=check,
        progress_files=lambda p, run: [run / PROGRESS], total_steps=total_steps,
        artifacts=artifacts, resumable=True,
        description="the paper's experiments end to end in the simulated station, with the report "
                    "at /reports/{job id}/ (progress: collection, training runs, evaluation cells)",
    )
