"""``reflex-station experiment [PLAN.toml] --out DIR``: the paper's experiments in the simulated station.

    reflex-station experiment [PLAN.toml] --out DIR [--quick | --multiseed] [--until STEP] [--progress FILE]

Without a plan file the paper's default plan runs (``experiment.plan.default_plan``); ``--quick`` runs
the whole chain at toy sizes, ``--multiseed`` the additional-seed robustness plan. A rerun skips the
steps already complete. The report is ``DIR/report.html``.

Exit status: 0 done, 2 a bad plan or arguments (one line on stderr naming the field), 1 a step failed
(its log under ``DIR/logs/`` says why; what earlier steps produced is kept).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from controller.config_loader import ConfigError

COMMAND = "experiment"
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _error(message: str) -> None:
    print(f"reflex-station {COMMAND}: error: {' '.join(message.splitlines())}", file=sys.stderr)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from experiment.runner import STEPS

    parser.add_argument("plan", nargs="?", type=Path, default=None, help="plan TOML (default: the paper's)")
    parser.add_argument("--out", type=Path, required=True, help="output folder (resumable)")
    preset = parser.add_mutually_exclusive_group()
    preset.add_argument("--quick", action="store_true", help="the whole chain at toy sizes")
    preset.add_argument("--multiseed", action="store_true", help="every variant over the paper's 5 seeds")
    parser.add_argument("--until", choices=STEPS, default=None, help="stop after this step")
    parser.add_argument("--progress", type=Path, default=None,
                        help="append one JSON line per finished unit (the jobs service reads it)")


def run(args: argparse.Namespace) -> int:
    from experiment.plan import default_plan, load_plan, multiseed_plan, quick_plan
    from experiment.runner import Experiment, ExperimentError

    try:
        if args.plan is not None and (args.quick or args.multiseed):
            raise ConfigError("", "give a plan file or --quick/--multiseed, not both")
        if args.plan is not None:
            plan = load_plan(args.plan)
        else:
            plan = quick_plan() if args.quick else multiseed_plan() if args.multiseed else default_plan()
    except ConfigError as exc:
        _error(f"plan: {exc}")
        return EXIT_USAGE
    if args.out.exists() and not args.out.is_dir():
        _error(f"--out {args.out} is not a folder")
        return EXIT_USAGE
    try:
        plan.validate()
    except ConfigError as exc:
        _error(f"plan: {exc}")
        return EXIT_USAGE
    try:
        report = Experiment(plan, args.out, progress=args.progress).run_all(until=args.until)
    except ExperimentError as exc:
        _error(str(exc))
        return EXIT_FAILED
    if report is not None:
        print(f"report: {report}")
    return EXIT_OK


def register(subparsers: Any) -> None:
    """Hook for ``server.cli`` (``SUBCOMMAND_MODULES``)."""
    parser = subparsers.add_parser(COMMAND, help="run the paper's experiments in the simulated station",
                                   description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    parser.set_defaults(handler=run)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"reflex-station {COMMAND}")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
