"""The ``flexdrive sweep`` command (robustness maps on Dask): parses, calls
:func:`harness.workflows.sweep`, prints the summary, returns the exit code."""
from __future__ import annotations

import argparse
from pathlib import Path

from harness.cli import EXIT_FAULT, err_line, say, subcommand
from harness.commands import fmu_args, set_arg
from harness.naming import sweep_dir


def _sweep_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO",
                   help="a scenario name (see `flexdrive list`) or a .toml file, without a [sweep]")
    p.add_argument("--vary", metavar="NAME=LO:HI|NAME=a,b,c", action="append", default=[],
                   required=True, help="a range (sampled) or a grid of a start value: "
                   "plant.NAME, controller.NAME or seed; repeatable")
    p.add_argument("--samples", type=int, default=16, metavar="N",
                   help="quasi-random samples of the ranges (default 16), for each grid point")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="seed of the quasi-random sequence (default 0); the runs' own seed "
                        "is the scenario's (--set seed=N, --vary seed=1,2,3)")
    p.add_argument("--sampler", choices=("halton", "sobol"), default="halton",
                   help="scrambled quasi-random sequence (scipy.stats.qmc; default halton)")
    set_arg(p, " for every point")
    fmu_args(p, progress=False)
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="W",
                       help="a local Dask cluster of W worker processes (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS", default=None,
                       help="run on the existing Dask cluster at ADDRESS (tcp://host:8786), "
                            "unchanged; the FMUs go to its workers with the sweep")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="folder of results.csv, summary.txt, sweep.png (default runs/<scenario>_sweep); "
                        "run again with the same arguments to complete a stopped sweep")
    p.add_argument("--metric", metavar="NAME", default=None,
                   help="metric to rank the worst points by and to map (default: the first "
                        "target's)")
    p.add_argument("--axes", metavar="A,B", default=None,
                   help="the one or two varied names to map over (default: the first two)")
    p.add_argument("--limit", type=int, default=None, metavar="N",
                   help="run at most N of the points the table lacks, then stop")
    p.add_argument("--no-plots", action="store_true", help="write no PNG")


@subcommand("sweep", help="robustness map: a scenario over sampled plant and controller values",
            description="Run SCENARIO at many points: each --vary NAME=LO:HI is sampled "
                        "quasi-randomly (scrambled Halton or Sobol, seeded), each NAME=a,b,c "
                        "is a grid, and the points are the grids' product with the samples. "
                        "Every point is checked against the FMUs first (names, types, "
                        "ranges: exit 2 before anything runs). The points run on Dask (a "
                        "local cluster of one process per core, or --scheduler); each worker "
                        "opens the FMUs once. DIR/results.csv gets one row per point as it "
                        "finishes (the varied values, pass/fail per target, every metric of "
                        "the scenario's kind, the error of a run that failed: the sweep goes "
                        "on); a restart with the same arguments skips the points it holds. "
                        "Prints and writes the summary (pass rate, the worst points) and "
                        "DIR/sweep.png (pass/fail and the metric over two varied names). "
                        "Exit 0 when every point ran and met every target, 3 if the "
                        "controller faulted at a point, else 1 if not.",
            example="flexdrive sweep setpoint_load3 --vary plant.k=0.12:0.2 "
                    "--vary plant.tau_coulomb=0:4e-4 --samples 32\n"
                    "  flexdrive sweep setpoint_load3 --vary controller.controlled_mass=1,2,3 "
                    "--vary plant.k=0.14:0.18 --samples 8 --scheduler tcp://10.0.0.5:8786",
            configure=_sweep_args)
def cmd_sweep(args: argparse.Namespace) -> int:
    from harness.workflows import SweepSpec, sweep

    spec = SweepSpec(tuple(args.vary), tuple(args.sets), args.samples, args.seed, args.sampler,
                     args.metric, tuple(a.strip() for a in args.axes.split(",")) if args.axes
                     else None, args.limit, not args.no_plots)
    out = Path(args.out) if args.out else sweep_dir(args.scenario)
    res = sweep(args.scenario, spec, out, args.workers, args.scheduler, args.plant,
                args.controller)
    for line in res.summary.lines():
        say(line)
    say(f"ran {res.ran} points ({res.skipped} were in the table already); wrote {res.table}, "
        f"{res.summary_path}" + (f", {res.figure}" if res.figure else ""))
    s = res.summary
    if res.faulted:
        err_line("sweep", f"the controller faulted or stopped short at {len(res.faulted)} of "
                          f"{s.points} points; first: {res.faulted[0]}")
        return EXIT_FAULT
    return 0 if s.passed == s.points else 1
