"""The ``flexdrive`` commands: each parses nothing itself, calls :mod:`harness.workflows`
(or the build), prints what it gets and returns the exit code (see :mod:`harness.cli`)."""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

from flexdrive_common.errors import FlexDriveError
from harness.cli import EXIT_FAULT, ROOT, err_line, say, subcommand
from harness.naming import point_label

if TYPE_CHECKING:
    from harness.workflows import FmuChoice, PointRun, ReportOutcome


# --------------------------------------------------------------------------- build
def _build_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dest", default=str(ROOT / "dist"),
                   help="output folder (default: the repository's dist/)")
    p.add_argument("--plant-n", type=int, default=None, metavar="N",
                   help="build the plant for N load inertias (file FlexibleDrive_n_loadsN.fmu)")
    p.add_argument("--controller-n", type=int, default=None, metavar="N",
                   help="build the controller for N load inertias")
    p.add_argument("--record-python", action="store_true",
                   help="name this python in the FMUs, for hosts on this machine that are not "
                        "Python (tried after $FLEXDRIVE_PYTHON, before python3 on PATH); the "
                        "bytes then depend on the machine: not for the committed dist/")
    p.add_argument("--ssp-params", metavar="FILE", default=None,
                   help="bind the controller start values of FILE (.ssv or .toml, as "
                        "`flexdrive identify --write` writes them) to SensorlessPID in "
                        "ClosedLoop.ssp (resources/SensorlessPID.ssv): an SSP importer that "
                        "applies parameter bindings (libcosim) runs mode 2 with them; "
                        "fmpy's simulate_ssp ignores bindings")


@subcommand("build", help="build every FMU into dist/ (reproducible bytes)",
            description="Build dist/FlexibleDrive.fmu and dist/SensorlessPID.fmu (n = 3), "
                        "their coupling as dist/ClosedLoop.ssp and as one FMU, "
                        "dist/ClosedLoop.fmu (fmu-manipulation-toolbox's container). "
                        "With --plant-n/--controller-n, build only those FMUs for another "
                        "number of load inertias (both with the same N: also "
                        "ClosedLoop_n_loadsN.fmu). Output: the files.",
            example="flexdrive build\n  flexdrive build --plant-n 5 --controller-n 5 --dest /tmp/fmus",
            configure=_build_args)
def cmd_build(args: argparse.Namespace) -> int:
    from harness import build as b

    if args.plant_n is None and args.controller_n is None:
        specs = b.default_specs()
    else:
        specs = []
        if args.plant_n is not None:
            specs.append(b.plant_spec(args.plant_n))
        if args.controller_n is not None:
            specs.append(b.controller_spec(args.controller_n))
    params = Path(args.ssp_params) if args.ssp_params else None
    for path in b.build(specs, Path(args.dest), record_python=args.record_python,
                        ssp_params=params):
        say(f"built {path}")
    return 0


# ---------------------------------------------------------------------------- list
@subcommand("list", help="list the scenarios with their descriptions",
            description="List the packaged scenarios (harness/scenarios/*.toml): name, "
                        "plant-only or closed loop, duration, description. Input: none. "
                        "Output: one line per scenario on stdout.",
            example="flexdrive list")
def cmd_list(args: argparse.Namespace) -> int:
    from harness.scenarios import list_scenarios

    scns = list_scenarios()
    width = max((len(s.name) for s in scns), default=0)
    for s in scns:
        kind = "closed loop" if s.closed_loop else "plant only"
        say(f"{s.name:<{width}}  {kind:<11}  {s.duration:g} s  {s.description}")
    return 0


# ----------------------------------------------------------------------------- run
def fmu_args(p: argparse.ArgumentParser, progress: bool = True) -> None:
    """``--plant``, ``--controller`` (and ``--no-progress``) of every command that runs a
    co-simulation."""
    p.add_argument("--plant", metavar="FMU", default=None,
                   help="plant FMU (default dist/FlexibleDrive.fmu), for any number of loads")
    p.add_argument("--controller", metavar="FMU", default=None,
                   help="controller FMU for closed-loop scenarios (default "
                        "dist/SensorlessPID.fmu); any FMU following docs/interface.md's coupling")
    if progress:
        p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _workers_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="a sweep's points run on N Dask worker processes (default: one per "
                        "core; 1 = one after the other in this process)")


def _fmus(args: argparse.Namespace) -> "FmuChoice":
    from harness.workflows import FmuChoice

    return FmuChoice(getattr(args, "plant", None), getattr(args, "controller", None),
                     not getattr(args, "no_progress", False), getattr(args, "workers", None))


def set_arg(p: argparse.ArgumentParser, what: str = "") -> None:
    """``--set NAME=VALUE`` (repeatable) of every command that runs a co-simulation."""
    p.add_argument("--set", metavar="NAME=VALUE", action="append", default=[], dest="sets",
                   help="override a start value (plant.k=0.12, controller.kp=2) or "
                        f"duration/step/seed{what}; repeatable")


def params_arg(p: argparse.ArgumentParser) -> None:
    """``--params FILE``: the controller start values ``flexdrive identify --write`` wrote."""
    p.add_argument("--params", metavar="FILE", default=None,
                   help="controller start values from FILE (.ssv or .toml, as `flexdrive "
                        "identify --write` writes them), each as if --set controller.NAME=VALUE; "
                        "an explicit --set wins")


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO",
                   help="a scenario name (see `flexdrive list`) or a path to a .toml file")
    p.add_argument("--out", metavar="DIR", default="runs",
                   help="folder for the trace, written as DIR/<scenario>.csv (default runs/)")
    set_arg(p)
    params_arg(p)
    p.add_argument("--check", action="store_true",
                   help="also compare the trace with the scenario's reference (exit 1 if "
                        "a signal leaves its tube)")
    fmu_args(p)
    _workers_arg(p)


def _summary(name: str, run: "PointRun") -> str:
    r = run.result
    if r is None:
        return f"{name} {run.point}: wrote {run.path}"
    warn = sum(r.extra.get("fmu_warnings", {}).values())
    return (f"{name}: {r.steps_done} steps of {r.step:g} s in {r.wall_time:.2f} s "
            f"({r.us_per_step:.0f} us/step); wrote {run.path} ({len(r.names) - 1} signals, "
            f"{r.rows} rows)" + (f"; the FMUs logged {warn} warnings (-v shows them)" if warn else ""))


@subcommand("run", help="run a scenario and write its trace (CSV)",
            description="Run SCENARIO's co-simulation (the plant alone, or the plant with a "
                        "controller FMU on the contract's coupling, 1 ms steps) and write "
                        "every recorded signal to DIR/<scenario>.csv (a quoted header, time "
                        "first, exact values). The scenario is checked against the FMUs "
                        "first (names, types, ranges). Prints a one-line summary. If an FMU "
                        "fails or the run is stopped (SIGINT, SIGTERM): exit 2, naming the "
                        "FMU, step, time and its message; the trace so far stays in "
                        "DIR/<scenario>.partial.csv, its last line saying where it stopped.",
            example="flexdrive run plant_multisine --out runs\n"
                    "  flexdrive run plant_multisine --set plant.k=0.12 --set duration=2\n"
                    "  flexdrive run my_pd.toml --controller /tmp/PD.fmu --check",
            configure=_run_args)
def cmd_run(args: argparse.Namespace) -> int:
    from harness.scenarios import load_scenario, parse_set
    from harness.workflows import run_and_check, with_params

    sets = with_params(parse_set(args.sets), args.params, args.controller)
    scn = load_scenario(args.scenario).with_overrides(sets)
    failed = faulted = 0
    for run, res, ref in run_and_check(scn, Path(args.out), _fmus(args), args.check):
        say(_summary(scn.name, run))
        if run.fault:
            err_line("run", f"{scn.name}{' ' + point_label(run.point) if run.point else ''}: "
                            f"{run.fault}")
            faulted += 1
        if res is not None:
            say(res.summary())
            if not res.passed:
                err_line("run", f"{len(res.failures)} signals leave their tubes against {ref}")
                failed += 1
    return EXIT_FAULT if faulted else (1 if failed else 0)


# ------------------------------------------------------------------------- compare
def _compare_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_csv", metavar="RUN.csv", help="the trace to check")
    p.add_argument("reference_csv", metavar="REFERENCE.csv", help="the reference trace")
    p.add_argument("--scenario", metavar="NAME", default=None,
                   help="take the per-signal tolerances from this scenario")
    for name, text in (("abs", "absolute tolerance (signal units)"),
                       ("rel", "relative tolerance (fraction of |reference value|)"),
                       ("time", "time tolerance (s)")):
        p.add_argument(f"--{name}", type=float, default=None,
                       help=f"default {text} for signals without their own "
                            "(default: the scenario's, else abs 1e-9, rel 1e-3, time 1e-3)")


@subcommand("compare", help="check a trace against a reference inside tolerance tubes",
            description="Compare every signal of REFERENCE.csv with RUN.csv: each point of "
                        "the run must lie in the reference's tube (band max(abs, rel*|value|) "
                        "widened by the time tolerance on both sides). Missing signals fail; "
                        "a partial trace (a run that did not complete) fails and says where "
                        "it stopped. Output: a headline, then each failing signal: where it "
                        "first leaves its tube and its largest excess. Exit 0 if all pass, 1 "
                        "if not.",
            example="flexdrive compare runs/plant_multisine.csv "
                    "tests/reference/plant_multisine.csv --scenario plant_multisine",
            configure=_compare_args)
def cmd_compare(args: argparse.Namespace) -> int:
    from harness.workflows import compare

    over = {k: getattr(args, k) for k in ("abs", "rel", "time") if getattr(args, k) is not None}
    res = compare(args.run_csv, args.reference_csv, args.scenario, over)
    say(res.summary())
    if res.passed:
        return 0
    first = res.partial or res.failures[0].describe()
    err_line("compare", f"{len(res.failures)} of {len(res.signals)} signals fail; first: {first}")
    return 1


# ----------------------------------------------------------------------- reference
def _reference_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("scenario", metavar="SCENARIO", nargs="?", help="the scenario to regenerate")
    g.add_argument("--all", action="store_true", help="regenerate every scenario's reference")
    fmu_args(p)


@subcommand("reference", help="regenerate tests/reference/<scenario>.csv",
            description="Run SCENARIO (or every scenario with --all) and write its trace as "
                        "the new reference, tests/reference/<reference file>. Do this only "
                        "when a change of the results is intended, and say why in the commit.",
            example="flexdrive reference plant_multisine\n  flexdrive reference --all",
            configure=_reference_args)
def cmd_reference(args: argparse.Namespace) -> int:
    from harness.errors import describe
    from harness.scenarios import list_scenarios, load_scenario
    from harness.workflows import run_points

    scns = list_scenarios() if args.all else [load_scenario(args.scenario)]
    failed = []
    for scn in scns:
        try:
            runs = run_points(scn, scn.reference_path().parent, _fmus(args), as_reference=True)
        except FlexDriveError as err:
            if not args.all:
                raise
            err_line("reference", f"{scn.name}: {describe(err)}")
            failed.append(scn.name)
            continue
        for run in runs:
            say(f"wrote {run.path} ({len(run.traces['time'])} rows)")
    if failed:
        err_line("reference", f"failed: {', '.join(failed)}")
        return 2
    return 0


# -------------------------------------------------------------------------- report
def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenarios", metavar="SCENARIO", nargs="*",
                   help="scenarios to report (default: every closed-loop scenario)")
    p.add_argument("--out", metavar="DIR", default="runs",
                   help="folder for the traces, the plots and report.md (default runs/)")
    p.add_argument("--from-csv", action="store_true",
                   help="do not run: read the traces a previous run wrote to DIR")
    p.add_argument("--no-plots", action="store_true", help="write no PNG files")
    set_arg(p, " of every scenario")
    fmu_args(p)
    _workers_arg(p)


def _print_report(outcome: "ReportOutcome") -> int:
    from harness.report import to_text

    say(to_text(outcome.reports))
    say(f"wrote {outcome.markdown}"
         + (f" and {len(outcome.figures)} plots" if outcome.figures else ""))
    for rep in outcome.reports:
        if rep.fault:
            err_line("report", f"{rep.scenario.name}: {rep.fault}")
    if outcome.faulted:
        return EXIT_FAULT
    if outcome.failed:
        err_line("report", f"targets failed in {', '.join(outcome.failed)}")
        return 1
    return 0


@subcommand("report", help="run scenarios, compute their metrics, print the report",
            description="Run each SCENARIO (default: every closed-loop scenario; a sweep on "
                        "Dask), compute its metrics against the plant's ground truth "
                        "(estimation errors per load and observer, k_hat and B_hat errors, "
                        "final error, residual vibration, settling time, overshoot, tracking "
                        "error), print them beside the paper's figures and the scenario's "
                        "targets, and write DIR/report.md and one PNG per scenario. Exit 1 "
                        "if a target fails.",
            example="flexdrive report setpoint_load3\n  flexdrive report --out runs\n"
                    "  flexdrive report fig7_flexible_estimation --from-csv --out runs",
            configure=_report_args)
def cmd_report(args: argparse.Namespace) -> int:
    from harness.workflows import report

    return _print_report(report(args.scenarios, Path(args.out), _fmus(args), args.from_csv,
                                not args.no_plots, args.sets))


# ---------------------------------------------------------------------------- demo
def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="setpoint_load3",
                   help="the closed-loop scenario to run (default setpoint_load3)")
    p.add_argument("--out", metavar="DIR", default="runs", help="output folder (default runs/)")
    p.add_argument("--no-plots", action="store_true", help="write no PNG files")
    set_arg(p)
    fmu_args(p)


@subcommand("demo", help="the main job: build the FMUs, run the closed loop, print the report",
            description="Build the FMUs from the sources into DIR/fmus/ (as `flexdrive "
                        "build` builds dist/, which it leaves as it is), run the default "
                        "closed-loop scenario on them (mode 0 on the paper's rig with "
                        "realistic sensors: both off-line experiments, identification, then "
                        "a sensorless 90 deg set-point of load 3) and print its report; DIR "
                        "gets the trace, the plot and report.md. With --plant and "
                        "--controller it builds nothing and runs those. Exit 1 if a target "
                        "fails, 3 if the controller faults.",
            example="flexdrive demo\n  flexdrive demo --scenario fig8_setpoint_load1",
            configure=_demo_args)
def cmd_demo(args: argparse.Namespace) -> int:
    from harness import build as b
    from harness.workflows import report

    fmus = _fmus(args)
    if not (args.plant and args.controller):
        # a user's build belongs in the output folder: dist/ is committed
        paths = b.build(b.default_specs(), Path(args.out) / "fmus")
        for path in paths:
            say(f"built {path}")
        by_name = {p.name: p for p in paths}
        fmus = dataclasses.replace(
            fmus, plant=args.plant or str(by_name[b.plant_spec().filename()]),
            controller=args.controller or str(by_name[b.controller_spec().filename()]))
    return _print_report(report([args.scenario], Path(args.out), fmus,
                                plots=not args.no_plots, sets=args.sets))


# ------------------------------------------------------------------------ identify
def _identify_args(p: argparse.ArgumentParser) -> None:
    set_arg(p, " (plant.k_t=0.0426, controller.J_m_nom=2e-5 ...)")
    p.add_argument("--out", metavar="DIR", default="runs", help="folder for the trace")
    p.add_argument("--write", metavar="FILE.ssv", default=None,
                   help="write the mode-2 start values (and mode = 2) to FILE.ssv, an SSP 1.0 "
                        "parameter set, and FILE.toml beside it, a [controller] table: "
                        "`flexdrive run SCENARIO --params FILE.ssv` applies them")
    fmu_args(p)


@subcommand("identify", help="run the two off-line experiments and print what they identify",
            description="Run the controller in mode 1 (experiment 1: friction and torque "
                        "constant; experiment 2: stiffness and damping) on the plant given "
                        "by --set (default: the paper's rig with realistic sensors), print "
                        "k_hat and B_hat with their 95 % intervals, the torque constant, the "
                        "friction, the paper's own regression, the true values, and the "
                        "start values for a mode-2 run (with --write, also as files for "
                        "`run --params`). Exit 3 if the controller faults (its message on "
                        "stderr; nothing written).",
            example="flexdrive identify\n  flexdrive identify --set plant.k=0.2 --set plant.k_t=0.0426"
                    "\n  flexdrive identify --set plant.k=0.2 --write runs/drive.ssv",
            configure=_identify_args)
def cmd_identify(args: argparse.Namespace) -> int:
    from harness.workflows import identify

    if args.write and Path(args.write).suffix != ".ssv":
        raise FlexDriveError(f"--write {args.write}: give a file name ending in .ssv (the "
                             ".toml fragment is written beside it)")
    found = identify(args.sets, Path(args.out), _fmus(args))
    if found.fault:
        err_line("identify", f"{found.fault}; trace: {found.trace}")
        return EXIT_FAULT
    for line in found.lines():
        say(line)
    if args.write:
        (ssv, toml), missing = found.write(Path(args.write))
        if missing:
            say(f"note: the controller FMU has no parameter {', '.join(missing)}: written "
                "anyway (a controller that has it takes it)")
        say(f"wrote {ssv} and {toml}: flexdrive run SCENARIO --params {ssv}")
    return 0


# The sweep command lives in its own module (it registers itself on import).
from harness import commands_sweep as _commands_sweep  # noqa: E402,F401
