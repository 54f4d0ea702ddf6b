"""Command-line interface: ``flexdrive <command>`` (see ``flexdrive --help``).

Exit codes: 0 pass, 1 a comparison or a target failed, 2 a usage or run error (with a
one-line reason on stderr).

Adding a command (``identify``, ``report`` ...) is one small function::

    def _identify_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("run_csv", help="...")

    @subcommand("identify", help="one line for the command list",
                description="what it does, its inputs and its outputs",
                example="flexdrive identify runs/x.csv", configure=_identify_args)
    def cmd_identify(args: argparse.Namespace) -> int:
        ...            # return 0, or 1 when a check fails; raise FlexDriveError on errors
        return 0

Commands appear in ``--help`` in the order they are defined. Only this module prints;
everything else logs.
"""
from __future__ import annotations

import argparse
import logging
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NoReturn, Sequence

from flexdrive_common.errors import FlexDriveError

log = logging.getLogger("harness")

ROOT = Path(__file__).resolve().parent.parent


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


def _say(text: str) -> None:
    print(text)


# --------------------------------------------------------------------------- build
def _build_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dest", default=str(ROOT / "dist"),
                   help="output folder (default: the repository's dist/)")
    p.add_argument("--plant-n", type=int, default=None, metavar="N",
                   help="build the plant for N load inertias (file FlexibleDrive_n_loadsN.fmu)")
    p.add_argument("--controller-n", type=int, default=None, metavar="N",
                   help="build the controller for N load inertias")


@subcommand("build", help="build every FMU into dist/ (reproducible bytes)",
            description="Build dist/FlexibleDrive.fmu and dist/SensorlessPID.fmu (n = 3). "
                        "With --plant-n/--controller-n, build only those FMUs for another "
                        "number of load inertias. Output: the .fmu files.",
            example="flexdrive build\n  flexdrive build --plant-n 5 --dest /tmp/fmus",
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
    for path in b.build(specs, Path(args.dest)):
        _say(f"built {path}")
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
        _say(f"{s.name:<{width}}  {kind:<11}  {s.duration:g} s  {s.description}")
    return 0


# ----------------------------------------------------------------------------- run
def _fmu_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plant", metavar="FMU", default=None,
                   help="plant FMU (default dist/FlexibleDrive.fmu)")
    p.add_argument("--controller", metavar="FMU", default=None,
                   help="controller FMU for closed-loop scenarios (default "
                        "dist/SensorlessPID.fmu); any FMU following INTERFACE.md's coupling")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO",
                   help="a scenario name (see `flexdrive list`) or a path to a .toml file")
    p.add_argument("--out", metavar="DIR", default="runs",
                   help="folder for the trace, written as DIR/<scenario>.csv (default runs/)")
    p.add_argument("--set", metavar="NAME=VALUE", action="append", default=[], dest="sets",
                   help="override a start value (plant.k=0.12, controller.kp=2) or "
                        "duration/step/seed; repeatable")
    p.add_argument("--check", action="store_true",
                   help="also compare the trace with the scenario's reference (exit 1 if "
                        "a signal leaves its tube)")
    _fmu_args(p)
    _workers_arg(p)


def _workers_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="a sweep's points run on N Dask worker processes (default: one per "
                        "core; 1 = one after the other in this process)")


def _run(scn: "object", out: Path, args: argparse.Namespace) -> "object":
    """Run with the FMUs of ``args``; on an FMU failure, say where the partial trace is."""
    from harness.errors import CoSimulationError
    from harness.scenarios import run_scenario

    try:
        return run_scenario(scn, out, plant=args.plant, controller=args.controller,
                            progress=not args.no_progress)
    except CoSimulationError as err:
        rows = 0
        if out.is_file():
            with out.open(encoding="utf-8") as f:
                rows = max(sum(1 for _ in f) - 1, 0)
        raise CoSimulationError(err.role, err.function, err.status, err.step, err.time,
                                err.fmu_message + f" [trace up to the failure: {out}, "
                                f"{rows} rows]") from err


@subcommand("run", help="run a scenario and write its trace (CSV)",
            description="Run SCENARIO's co-simulation (the plant alone, or the plant with a "
                        "controller FMU on the contract's coupling, 1 ms steps) and write "
                        "every recorded signal to DIR/<scenario>.csv (a quoted header, time "
                        "first, exact values). Prints a one-line summary. If an FMU fails "
                        "mid-way: exit 2, naming the FMU, step, time and its message; the "
                        "CSV keeps every row before the failure.",
            example="flexdrive run plant_multisine --out runs\n"
                    "  flexdrive run plant_multisine --set plant.k=0.12 --set duration=2\n"
                    "  flexdrive run my_pd.toml --controller /tmp/PD.fmu --check",
            configure=_run_args)
def cmd_run(args: argparse.Namespace) -> int:
    from harness.scenarios import check_reference, load_scenario, parse_set

    scn = load_scenario(args.scenario).with_overrides(parse_set(args.sets))
    failed = 0
    for point, out, traces, r in _run_points(scn, Path(args.out), args):
        if r is not None:
            warn = sum(r.extra.get("fmu_warnings", {}).values())
            _say(f"{scn.name}: {r.steps_done} steps of {r.step:g} s in {r.wall_time:.2f} s "
                 f"({r.us_per_step:.0f} us/step); wrote {out} ({len(r.names) - 1} signals, "
                 f"{r.rows} rows)"
                 + (f"; the FMUs logged {warn} warnings (-v shows them)" if warn else ""))
        else:
            _say(f"{scn.name} {point}: wrote {out}")
        if args.check:
            ref = _reference_file(scn, point)
            res = check_reference(scn, traces, ref)
            _say(res.summary())
            if not res.passed:
                print(f"flexdrive run: {len(res.failures)} signals leave their tubes "
                      f"against {ref}", file=sys.stderr)
                failed += 1
    return 1 if failed else 0


def _reference_file(scn: "object", point: dict) -> Path:
    """The reference CSV of one sweep point (the scenario's own without a sweep)."""
    from harness.sweep import point_label

    path = scn.reference_path()
    return path if not point else path.with_name(f"{path.stem}_{point_label(point)}.csv")


def _run_points(scn: "object", out_dir: Path, args: argparse.Namespace,
                as_reference: bool = False) -> list[tuple[dict, Path, dict, "object"]]:
    """Run a scenario, or every point of its sweep (on Dask, ``--workers``), writing
    ``out_dir/<name>[_<point>].csv`` (or the reference files); returns
    ``(point, csv, traces, result or None)`` per point."""
    from harness.sweep import point_label, run_sweep

    if not scn.sweep:
        out = _reference_file(scn, {}) if as_reference else out_dir / f"{scn.name}.csv"
        run = _run(scn, out, args)
        return [({}, out, run.traces, run.result)]
    if args.plant or args.controller:
        raise FlexDriveError("a sweep runs dist/'s FMUs (--plant/--controller apply to "
                             "single runs)")
    target = scn.reference_path().parent if as_reference else out_dir
    workers = getattr(args, "workers", None)
    runs = run_sweep(scn, target, scheduler="sync" if workers == 1 else "processes",
                     workers=workers)
    out = []
    for r in runs:
        path = _reference_file(scn, r.point) if as_reference else r.csv_path
        if as_reference and r.csv_path != path:
            r.csv_path.replace(path)
        out.append((r.point, path, r.traces, None))
    log.info("sweep %s: %s", scn.name, ", ".join(point_label(r.point) for r in runs))
    return out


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
                        "widened by the time tolerance on both sides). Missing signals fail. "
                        "Output: a headline, then each failing signal: where it first leaves "
                        "its tube and its largest excess. Exit 0 if all pass, 1 if not.",
            example="flexdrive compare runs/plant_multisine.csv "
                    "tests/reference/plant_multisine.csv --scenario plant_multisine",
            configure=_compare_args)
def cmd_compare(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from harness.comparison import compare_files
    from harness.scenarios import DEFAULT_TOLERANCE, load_scenario

    tols, default = {}, DEFAULT_TOLERANCE
    if args.scenario:
        scn = load_scenario(args.scenario)
        tols, default = scn.tolerances, scn.default_tolerance
    over = {k: getattr(args, k) for k in ("abs", "rel", "time") if getattr(args, k) is not None}
    if over:
        default = replace(default, **over)
    res = compare_files(args.run_csv, args.reference_csv, tols, default)
    _say(res.summary())
    if not res.passed:
        worst = res.failures[0]
        print(f"flexdrive compare: {len(res.failures)} of {len(res.signals)} signals fail; "
              f"first: {worst.describe()}", file=sys.stderr)
        return 1
    return 0


# ----------------------------------------------------------------------- reference
def _reference_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("scenario", metavar="SCENARIO", nargs="?", help="the scenario to regenerate")
    g.add_argument("--all", action="store_true", help="regenerate every scenario's reference")
    _fmu_args(p)


@subcommand("reference", help="regenerate tests/reference/<scenario>.csv",
            description="Run SCENARIO (or every scenario with --all) and write its trace as "
                        "the new reference, tests/reference/<reference file>. Do this only "
                        "when a change of the results is intended, and say why in the commit.",
            example="flexdrive reference plant_multisine\n  flexdrive reference --all",
            configure=_reference_args)
def cmd_reference(args: argparse.Namespace) -> int:
    from harness.scenarios import list_scenarios, load_scenario

    scns = list_scenarios() if args.all else [load_scenario(args.scenario)]
    failed = []
    for scn in scns:
        try:
            points = _run_points(scn, scn.reference_path().parent, args, as_reference=True)
        except FlexDriveError as err:
            if not args.all:
                raise
            print(f"flexdrive reference: {scn.name}: {err}", file=sys.stderr)
            failed.append(scn.name)
            continue
        for _, path, traces, _ in points:
            _say(f"wrote {path} ({len(traces['time'])} rows)")
    if failed:
        print(f"flexdrive reference: failed: {', '.join(failed)}", file=sys.stderr)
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
    _fmu_args(p)
    _workers_arg(p)


def _report(names: Sequence[str], args: argparse.Namespace) -> int:
    from harness.recording import read_trace
    from harness.report import evaluate, to_markdown, to_text
    from harness.scenarios import list_scenarios, load_scenario

    scns = ([load_scenario(n) for n in names] if names
            else [s for s in list_scenarios() if s.closed_loop])
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    reports, figures = [], {}
    for scn in scns:
        if args.from_csv:
            from harness.sweep import point_label

            runs = []
            for point in scn.sweep_points():
                stem = scn.name + (f"_{point_label(point)}" if point else "")
                path = out_dir / f"{stem}.csv"
                if not path.is_file():
                    raise FlexDriveError(f"{path} does not exist: run without --from-csv")
                runs.append((point, read_trace(path)))
        else:
            runs = [(p, tr) for p, _, tr, _ in _run_points(scn, out_dir, args)]
        reports.append(evaluate(scn, runs))
        if not args.no_plots:
            from harness.plots import plot_scenario

            figures[scn.name] = plot_scenario(scn, runs, out_dir / f"{scn.name}.png")
    md = out_dir / "report.md"
    md.write_text(to_markdown(reports, figures), encoding="utf-8")
    _say(to_text(reports))
    _say(f"wrote {md}" + (f" and {len(figures)} plots" if figures else ""))
    bad = [r.scenario.name for r in reports if not r.passed]
    if bad:
        print(f"flexdrive report: targets failed in {', '.join(bad)}", file=sys.stderr)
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
    return _report(args.scenarios, args)


# ---------------------------------------------------------------------------- demo
def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="setpoint_load3",
                   help="the closed-loop scenario to run (default setpoint_load3)")
    p.add_argument("--out", metavar="DIR", default="runs", help="output folder (default runs/)")
    p.add_argument("--no-plots", action="store_true", help="write no PNG files")


@subcommand("demo", help="the main job: build the FMUs, run the closed loop, print the report",
            description="Build dist/ (the FMUs and the SSP file), run the default closed-loop "
                        "scenario (mode 0 on the paper's rig with realistic sensors: both "
                        "off-line experiments, identification, then a sensorless 90 deg "
                        "set-point of load 3) and print its report; DIR gets the trace, the "
                        "plot and report.md. Exit 1 if a target fails.",
            example="flexdrive demo\n  flexdrive demo --scenario fig8_setpoint_load1",
            configure=_demo_args)
def cmd_demo(args: argparse.Namespace) -> int:
    from harness import build as b

    for path in b.build():
        _say(f"built {path}")
    args.plant = args.controller = None
    args.no_progress, args.from_csv, args.workers = False, False, None
    return _report([args.scenario], args)


# ------------------------------------------------------------------------ identify
def _identify_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", metavar="NAME=VALUE", action="append", default=[], dest="sets",
                   help="plant or controller start values (plant.k=0.12, plant.k_t=0.0426, "
                        "controller.J_m_nom=2e-5 ...); repeatable")
    p.add_argument("--out", metavar="DIR", default="runs", help="folder for the trace")
    _fmu_args(p)


@subcommand("identify", help="run the two off-line experiments and print what they identify",
            description="Run the controller in mode 1 (experiment 1: friction and torque "
                        "constant; experiment 2: stiffness and damping) on the plant given "
                        "by --set (default: the paper's rig with realistic sensors), print "
                        "k_hat and B_hat with their 95 % intervals, the torque constant, the "
                        "friction, the paper's own regression, the true values, and the "
                        "start values for a mode-2 run.",
            example="flexdrive identify\n  flexdrive identify --set plant.k=0.2 --set plant.k_t=0.0426",
            configure=_identify_args)
def cmd_identify(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from harness.report import plant_parameter
    from harness.scenarios import load_scenario, parse_set

    scn = load_scenario("table2_identification")
    scn = replace(scn, name="identify", sweep={}).with_overrides(parse_set(args.sets))
    args.check = False
    (_, out, tr, _), = _run_points(scn, Path(args.out), args)
    v = {k.removeprefix("controller."): float(tr[k][-1]) for k in tr if k.startswith("controller.")}
    k_true = plant_parameter(scn, "k")
    _say(f"k_hat  = {v['k_hat']:.6g} +- {v['k_hat_ci']:.2g} N.m/rad   (plant: {k_true:.6g}, "
         f"error {100 * (v['k_hat'] - k_true) / k_true:+.3f} %)")
    _say(f"B_hat  = {v['B_hat']:.3g} +- {v['B_hat_ci']:.2g} N.m.s/rad   (plant: "
         f"{plant_parameter(scn, 'B'):.3g}; barely identifiable, NOTES.md)")
    _say(f"k_t    = {v['k_t_hat']:.6g} N.m/A      (plant: {plant_parameter(scn, 'k_t'):.6g})")
    _say(f"tau_c  = {v['tau_coulomb_hat']:.3g} N.m        (plant: "
         f"{plant_parameter(scn, 'tau_coulomb'):.3g})")
    _say(f"b_visc = {v['b_visc_hat']:.3g} N.m.s/rad  (plant: {plant_parameter(scn, 'b_visc'):.3g})")
    _say(f"paper's Eq. 15, gamma-corrected: k = {v['k_hat_paper']:.6g} N.m/rad")
    _say(f"trace: {out}")
    _say("mode 2 with these: --set controller.mode=2 "
         f"--set controller.k_hat_start={v['k_hat']!r} "
         f"--set controller.B_hat_start={max(v['B_hat'], 0.0)!r} "
         f"--set controller.k_t_nom={v['k_t_hat']!r} "
         f"--set controller.tau_coulomb_start={max(v['tau_coulomb_hat'], 0.0)!r} "
         f"--set controller.b_visc_start={max(v['b_visc_hat'], 0.0)!r}")
    return 0


# ---------------------------------------------------------------------------- main
def make_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered sub-command."""
    parser = _Parser(
        prog="flexdrive",
        description="Build, run and check the sensorless flexible-drive FMUs. "
                    "Start with `flexdrive list`, then `flexdrive run SCENARIO`.",
        epilog="exit codes: 0 pass, 1 a comparison or target failed, 2 usage or run error. "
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
    """Entry point; exit codes: 0 pass, 1 comparison or target failed, 2 usage or run error."""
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
    except FlexDriveError as err:
        print(f"flexdrive {args.command}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"flexdrive {args.command}: interrupted", file=sys.stderr)
        return 2
    finally:
        fmu_log.setLevel(saved)


if __name__ == "__main__":
    sys.exit(main())
