"""The ``cardiopace`` command.

Subcommands print JSON with ``--json`` and readable text otherwise. Bad input (a missing
file or column, NaN in data, orders out of range) ends with a one-line error on stderr
and exit status 2; an internal failure of a computation (a design that fails) exits 1.

Each command group declares its subcommands in its own module: :mod:`.science`
(``identify``, ``er-estimate``, ``design``), :mod:`.sim` (``simulate``), :mod:`.bench` (the
benchmarks) and :mod:`.serve` (``serve``, ``create-clinician``, ``report``).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from cardiopace import __version__
from cardiopace.cli import bench, science, serve, sim
from cardiopace.cli.common import CliError, Parser
from cardiopace.science.errors import InvalidInputError, ScienceError

__all__ = ["COMMANDS", "main"]

COMMANDS = (
    "identify",
    "er-estimate",
    "design",
    "simulate",
    "bench",
    "report",
    "bench-vo2",
    "bench-personal",
    "serve",
    "bench-load",
    "create-clinician",
    "bench-core",
)
"""The subcommands, in the order of ``cardiopace --help``."""


def _parser() -> argparse.ArgumentParser:
    """The ``cardiopace`` parser: every command group's subcommands."""
    p = Parser(
        prog="cardiopace",
        description="Heart-rate and VO2 steered rhythmic exercise: the science core's tools.",
    )
    p.add_argument("--version", action="version", version=f"cardiopace {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    adders = {**science.PARSERS, **sim.PARSERS, **bench.PARSERS, **serve.PARSERS}
    assert set(adders) == set(COMMANDS), set(adders) ^ set(COMMANDS)
    for name in COMMANDS:
        adders[name](sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line on ``argv`` (default: the process's arguments); returns the exit
    status."""
    parser = _parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        rc: int = args.func(args)
    except (CliError, InvalidInputError) as exc:
        print(f"cardiopace {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except ScienceError as exc:
        print(f"cardiopace {args.command}: failed: {_one_line(exc)}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # the reader of stdout went away (``cardiopace er-estimate ... | head``)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    return rc


def _one_line(exc: BaseException) -> str:
    """The exception's message on one line."""
    return " ".join(str(exc).split())
