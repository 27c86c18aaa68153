"""``reflex-station evaluate`` (registered in ``server.cli``): loads the checkpoint, runs the trials of
``policy.deploy.evaluate`` and writes the table. The trial logic stays in ``policy.deploy.evaluate``;
this module only wires it to the command line and to recording.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any, TextIO

from policy.deploy.evaluate import (
    COMMAND,
    EXIT_FAILED,
    EXIT_OK,
    EvaluateOptions,
    _check,
    _options,
    add_arguments,
    run_trials,
    write_outputs,
)


def run(args: argparse.Namespace, stream: TextIO | None = None, errors: TextIO | None = None) -> int:
    from server.cli import fail

    stream = stream or sys.stdout
    errors = errors or sys.stderr
    options = _options(args)
    problem = _check(options)
    if problem is not None:
        return fail(COMMAND, problem, errors)
    from controller.policy_runtime import schedule_for
    from policy.deploy.checkpoints import CheckpointError, load_checkpoint

    if getattr(args, "threads", 0) < 0:
        return fail(COMMAND, f"--threads must be >= 0, got {args.threads}", errors)
    if getattr(args, "threads", 0):
        import torch  # one thread per evaluation when several run side by side (experiment workers)

        torch.set_num_threads(args.threads)

    try:
        policy = load_checkpoint(options.checkpoint, schedule_for(options.schedule).period_s, options.device)
    except CheckpointError as exc:
        return fail(COMMAND, str(exc), errors)
    try:
        return _run_loaded(options, policy, stream, errors)
    finally:
        close = getattr(policy, "close", None)
        if callable(close):  # a policy server process
            close()


def _run_loaded(options: EvaluateOptions, policy: Any, stream: TextIO, errors: TextIO) -> int:
    from server.cli import fail

    started = time.perf_counter()
    from controller.sim.episode import EpisodeError
    from controller.sim.render_process import RenderProcessError
    from storage.errors import DatasetError

    try:
        if options.out is None:
            rows = run_trials(options, policy, stream)
        else:
            from storage.episode_recorder import EpisodeRecorder
            from storage.index.db import default_url

            root = options.out / "datasets" / options.dataset_name
            try:
                recorder = EpisodeRecorder(
                    root, options.db or default_url(options.out), tactile_video=options.tactile_video
                )
            except DatasetError as exc:
                return fail(COMMAND, f"{root}: {exc}", errors)
            with recorder:
                rows = run_trials(options, policy, stream, recorder)
            print(f"recorded {len(rows)} episode(s) into {root}", file=stream)
        report = options.report or options.out
        if report is not None:
            write_outputs(report, options, str(policy.spec.checkpoint_id), rows)
            print(
                f"wrote {report / 'trials.csv'} and {report / 'summary.json'} "
                f"({time.perf_counter() - started:.1f} s)",
                file=stream,
            )
    except (EpisodeError, RenderProcessError, DatasetError, OSError) as exc:
        print(f"reflex-station {COMMAND}: error: {' '.join(str(exc).splitlines())}", file=errors)
        return EXIT_FAILED
    return EXIT_OK


def register(subparsers: Any) -> None:
    """Hook for ``server.cli`` (``SUBCOMMAND_MODULES``)."""
    parser = subparsers.add_parser(
        COMMAND,
        help="evaluate a policy in the simulated station (policy-only or policy + arbiter)",
        description="Run policy trials in the simulated station and print each trial's suggested outcome "
        "and a summary with Wilson intervals; trial i uses the same scene for every policy and mode.",
    )
    add_arguments(parser)
    parser.set_defaults(handler=run)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"reflex-station {COMMAND}")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
