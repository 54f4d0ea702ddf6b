"""Command-line interface: ``flexdrive <command>`` (see ``flexdrive --help``)."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Sequence

from flexdrive_common.errors import FlexDriveError

log = logging.getLogger("harness")


def _cmd_build(args: argparse.Namespace) -> int:
    from harness import build as b

    if args.plant_n is None and args.controller_n is None:
        specs = b.default_specs()
    else:
        specs = []
        if args.plant_n is not None:
            specs.append(b.plant_spec(args.plant_n))
        if args.controller_n is not None:
            specs.append(b.controller_spec(args.controller_n))
    for path in b.build(specs, Path(args.dest)):
        print(f"built {path}")
    return 0


def make_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command."""
    parser = argparse.ArgumentParser(
        prog="flexdrive",
        description="Build, run and check the sensorless flexible-drive FMUs.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("build", help="build every FMU into dist/ (reproducible bytes)",
                       description="Build dist/FlexibleDrive.fmu and dist/SensorlessPID.fmu "
                                   "(n = 3). With --plant-n/--controller-n, build only those "
                                   "FMUs for another number of load inertias.")
    p.add_argument("--dest", default=str(Path(__file__).resolve().parent.parent / "dist"),
                   help="output folder (default: the repository's dist/)")
    p.add_argument("--plant-n", type=int, default=None, metavar="N",
                   help="build the plant for N load inertias (file FlexibleDrive_n_loadsN.fmu)")
    p.add_argument("--controller-n", type=int, default=None, metavar="N",
                   help="build the controller for N load inertias")
    p.set_defaults(func=_cmd_build)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; exit codes: 0 pass, 1 comparison or target failed, 2 usage or run error."""
    parser = make_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on usage errors, 0 on --help
        return int(exc.code or 0)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except FlexDriveError as err:
        print(f"flexdrive {args.command}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
