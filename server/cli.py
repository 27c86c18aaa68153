"""``reflex-station`` command line (console script ``server.cli:main``; also ``python -m server.cli``).

Adding a subcommand: write a module exposing ``register(subparsers) -> None`` that calls
``subparsers.add_parser(NAME, help=...)``, adds its arguments and ``set_defaults(handler=FN)`` where
``FN(args: argparse.Namespace) -> int`` returns the exit code; then append the module's dotted name to
``SUBCOMMAND_MODULES``. Import heavy dependencies inside the handler, not at module top, so that
``reflex-station --help`` and unrelated subcommands stay fast. Handlers report expected failures as
one line on stderr (see ``fail``) and return non-zero instead of raising.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from typing import Any, TextIO

PROG = "reflex-station"

SUBCOMMAND_MODULES: tuple[str, ...] = (
    "server.commands.collect",
    "experiment.cli",
    "server.commands.hardware",
    "server.serve",
    "server.jobs.cli",
    "storage.fsck",
    "storage.compact",
    "storage.index.reindex",
    "server.commands.evaluate",
    "server.train_cli",
)
"""Dotted names of modules with a ``register(subparsers)`` function, added after the built-ins."""

Registrar = Callable[[Any], None]  # receives argparse's subparsers action

EXIT_OK = 0
EXIT_MISMATCH = 1
EXIT_UNUSABLE = 2


def fail(command: str, message: str, stream: TextIO | None = None) -> int:
    """Print ``reflex-station COMMAND: error: MESSAGE`` as exactly one line; returns exit code 2."""
    one_line = " ".join(str(message).splitlines()) or "unknown error"
    print(f"{PROG} {command}: error: {one_line}", file=stream or sys.stderr)
    return EXIT_UNUSABLE


# --- replay -----------------------------------------------------------------------------------------


def _run_replay(args: argparse.Namespace) -> int:
    from controller.replay import ReplayError, replay_log

    try:
        result = replay_log(args.log)
    except ReplayError as exc:
        return fail("replay", str(exc))
    print(result.summary())
    return EXIT_OK if result.ok else EXIT_MISMATCH


def register_replay(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="re-run the reflex controller over a step log and check it reproduces every output",
        description="Rebuild the reflex controller from the step log's header, feed it the logged "
        "inputs and check that every command, state, action and event list is reproduced exactly. "
        "Exit 0: reproduced; 1: first mismatch printed; 2: the log is missing or malformed.",
    )
    parser.add_argument("log", help="CSV step log written by the control loop")
    parser.set_defaults(handler=_run_replay)


BUILTIN_REGISTRARS: tuple[Registrar, ...] = (register_replay,)


# --- entry point ------------------------------------------------------------------------------------


def build_parser(extra: Sequence[Registrar] = ()) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="Reflex Station: teleoperation and "
                                     "labeling station with a 25 Hz tactile reflex gripper controller.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    registrars: list[Registrar] = list(BUILTIN_REGISTRARS)
    registrars += [importlib.import_module(name).register for name in SUBCOMMAND_MODULES]
    registrars += list(extra)
    for register in registrars:
        register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the subcommand; returns its exit code.

    Usage errors are argparse's (message on stderr, ``SystemExit(2)``).
    """
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
