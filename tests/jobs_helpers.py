"""Shared helpers of the jobs tests (no tests here): a tiny indexed dataset, the ``pace`` kind (a
real small child program, ``tests/job_programs/pace.py``) and waiting for a job's state."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field

from server.jobs.builtin import default_kinds
from server.jobs.kinds import JobContext, JobKind

PACE = Path(__file__).resolve().parent / "job_programs" / "pace.py"
DATASET = "tiny-pool"


@dataclass(frozen=True, slots=True)
class PaceParams:
    steps: Annotated[int, Field(ge=1, le=100_000)] = 20
    period_s: Annotated[float, Field(ge=0.0, le=5.0)] = 0.05
    fail_at: int = -1


def _pace_command(p: PaceParams, ctx: JobContext) -> list[str]:
    argv = [
        ctx.python,
        str(PACE),
        "--steps",
        str(p.steps),
        "--period-s",
        str(p.period_s),
        "--run",
        str(ctx.run_dir),
        "--fail-at",
        str(p.fail_at),
    ]
    return argv + (["--resume"] if ctx.resume else [])


PACE_KIND = JobKind(
    name="pace",
    params_type=PaceParams,
    command=_pace_command,
    progress_files=lambda p, run: [run / "progress.jsonl"],
    total_steps=lambda p: p.steps,
    artifacts=lambda p, run: [],
    resumable=True,
    description="test program: counts steps",
)


def test_kinds() -> list[JobKind]:
    return [*default_kinds(), PACE_KIND]


test_kinds.__test__ = False  # type: ignore[attr-defined]


def write_tiny_dataset(root: Path, episodes: int = 2, frames: int = 12, tactile: bool = True) -> Path:
    from test_storage_helpers import enums, record, small_features

    from storage.writer import DatasetWriter

    with DatasetWriter(root, small_features(tactile_video=tactile), enums=enums()) as w:
        for e in range(episodes):
            record(w, e, frames, task="grasp the cup")
    return root


def index_dataset(data_dir: Path, root: Path) -> int:
    from storage.index import open_index, reindex
    from storage.index.reindex import reader_source

    with open_index(f"sqlite:///{data_dir}/index.sqlite") as db, db.transaction() as session:
        return reindex(session, root, reader_source(root)).dataset_id


def wait_for(
    predicate: Callable[[], Any], timeout_s: float = 60.0, period_s: float = 0.1, what: str = "condition"
) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(period_s)
