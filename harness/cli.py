"""Command-line interface: ``flexdrive <command>`` (see ``flexdrive --help``).

Exit codes: 0 pass, 1 a comparison or a target failed, 2 a usage or run error (with a
one-line reason on stderr), 3 the controller faulted (its ``fault`` output, phase 9) or
never reached the phase the scenario expects (control, phase 4; the identification's
end, phase 3, in mode 1): the run completed and its trace is kept, and stderr gives the
controller's message or the phase it stopped in.

The commands are in :mod:`harness.commands`; each parses its arguments, calls
:mod:`harness.workflows`, prints and returns the exit code. Adding one is one small
function there::

    def _identify_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("run_csv", help="...")

    @subcommand("identify", help="one line for the command list",
                description="what it does, its inputs and its outputs",
                example="flexdrive identify runs/x.csv", configure=_identify_args)
    def cmd_identify(args: argparse.Namespace) -> int:
        ...            # return 0, or 1 when a check fails; raise FlexDriveError on errors
        return 0

Commands appear in ``--help`` in the order they are defined. Only this module and
:mod:`harness.commands` print;
everything else logs.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NoReturn, Sequence

from flexdrive_common.errors import FlexDriveError
from harness.errors import ControllerFault, describe


log = logging.getLogger("harness")

ROOT = Path(__file__).resolve().parent.parent
#: The exit code of a run whose controller faulted or never reached its phase.
EXIT_FAULT = 3


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error (exit 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


@dataclass(frozen=True)
class Subcommand:
    """One ``flexdrive`` command: its help texts, its arguments and what it runs."""

    name: str
    help: str
    description: str
    example: str
    configure: Callable[[argparse.ArgumentParser], None] | None
    run: Callable[[argparse.Namespace], int]


COMMANDS: list[Subcommand] = []


def subcommand(name: str, *, help: str, description: str, example: str,
               configure: Callable[[argparse.ArgumentParser], None] | None = None
               ) -> Callable[[Callable[[argparse.Namespace], int]], Callable[[argparse.Namespace], int]]:
    """Register ``run(args) -> exit code`` as the command ``name``."""
    def register(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        COMMANDS[:] = [c for c in COMMANDS if c.name != name]
        COMMANDS.append(Subcommand(name, help, description, example, configure, run))
        return run
    return register


def say(text: str) -> None:
    """A line of a command's output (stdout)."""
    print(text)


def err_line(command: str, text: str) -> None:
    """The one line on stderr that says why a command failed."""
    print(f"flexdrive {command}: {text}", file=sys.stderr)


# ---------------------------------------------------------------------------- main
def make_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered sub-command."""
    parser = _Parser(
        prog="flexdrive",
        description="Build, run and check the sensorless flexible-drive FMUs. "
                    "Start with `flexdrive list`, then `flexdrive run SCENARIO`.",
        epilog="exit codes: 0 pass, 1 a comparison or target failed, 2 usage or run error, "
               "3 the controller faulted or never reached control (its message on stderr). "
               "`flexdrive COMMAND --help` explains each command.")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="log progress details and every FMU message")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for c in COMMANDS:
        p = sub.add_parser(c.name, help=c.help, description=textwrap.fill(c.description, 79),
                           epilog=f"example:\n  {c.example}",
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if c.configure is not None:
            c.configure(p)
        p.set_defaults(func=c.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; exit codes: 0 pass, 1 comparison or target failed, 2 usage or run
    error, 3 the controller faulted."""
    parser = make_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on usage errors, 0 on --help
        return int(exc.code or 0)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    # Without -v the FMUs' own messages are not echoed: a failure's message is part of
    # the one-line reason, warnings are counted in the run summary.
    fmu_log = logging.getLogger("harness.fmu")
    saved = fmu_log.level
    fmu_log.setLevel(logging.DEBUG if args.verbose else logging.CRITICAL + 1)
    try:
        return args.func(args)
    except ControllerFault as err:
        err_line(args.command, describe(err))
        return EXIT_FAULT
    except FlexDriveError as err:
        err_line(args.command, describe(err))
        return 2
    except KeyboardInterrupt as err:  # the run's note says where the partial trace is
        err_line(args.command, describe(err))
        return 2
    finally:
        fmu_log.setLevel(saved)


def run(argv: Sequence[str] | None = None) -> NoReturn:
    """The ``flexdrive`` console script (and ``python -m harness.cli``): :func:`main`, then
    an exit with its code.  Output piped into a reader that stops early (``| head``) ends
    the command quietly, as a Unix tool does, not with a traceback."""
    try:
        code = main(argv)
        sys.stdout.flush()
    except BrokenPipeError:
        # the reader is gone: point stdout at devnull so the interpreter's own flush at
        # exit does not raise again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 141  # 128 + SIGPIPE, what a shell reports for a tool stopped this way
    sys.exit(code)


# The commands register themselves (harness.commands uses `subcommand` above).
from harness import commands as _commands  # noqa: E402,F401

if __name__ == "__main__":  # `python -m harness.cli`: the commands registered in harness.cli
    from harness.cli import run as _run

    _run()
