"""What the CLI's commands do, as functions with typed arguments (the CLI parses, calls
these, prints what they return and turns it into an exit code)."""
from __future__ import annotations

import logging
import shlex
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from harness.comparison import ComparisonResult, compare_files
from harness.errors import HarnessError, is_fault
from harness.naming import CONTROLLER_FMU, figure_path, point_label, report_path, trace_path
from harness.scenarios import DEFAULT_TOLERANCE, Scenario, list_scenarios, load_scenario, parse_set

log = logging.getLogger(__name__)


@dataclass
class PointRun:
    """One run of a scenario (a sweep point, or ``{}``): its trace file, its traces and
    the master's result (None for a sweep's points, which run in worker processes)."""

    point: dict[str, Any]
    path: Path
    traces: dict[str, np.ndarray]
    result: Any = None
    fault: str = ""  # why the controller did not end where expected (harness.runner)


@dataclass(frozen=True)
class FmuChoice:
    """Which FMUs run, and how: ``plant``/``controller`` files (None: ``dist/``'s),
    a progress bar, Dask ``workers`` for a sweep (None: one per core; 1: in this
    process)."""

    plant: str | None = None
    controller: str | None = None
    progress: bool = True
    workers: int | None = None


def run_points(scn: Scenario, out_dir: Path, fmus: FmuChoice = FmuChoice(),
               as_reference: bool = False) -> list[PointRun]:
    """Run a scenario, or every point of its sweep (on Dask), writing each trace to
    :func:`harness.naming.trace_path` in ``out_dir`` (or, ``as_reference``, to the
    scenario's reference files)."""
    from harness.runner import run_scenario
    from harness.sweep import run_sweep

    scn = scn.on_fmus(fmus.plant, fmus.controller)
    if not scn.sweep:
        out = scn.reference_path() if as_reference else trace_path(out_dir, scn.name)
        run = run_scenario(scn, out, progress=fmus.progress)
        return [PointRun({}, out, run.traces, run.result, run.result.extra["fault"])]
    target = scn.reference_path().parent if as_reference else out_dir
    runs = run_sweep(scn, target, scheduler="sync" if fmus.workers == 1 else "processes",
                     workers=fmus.workers)
    out = []
    for r in runs:
        path = scn.reference_path(r.point) if as_reference else r.csv_path
        if as_reference and r.csv_path != path:
            r.csv_path.replace(path)
        out.append(PointRun(r.point, path, r.traces, fault=r.fault))
    log.info("sweep %s: %s", scn.name, ", ".join(point_label(r.point) for r in runs))
    return out


def run_and_check(scn: Scenario, out_dir: Path, fmus: FmuChoice, check: bool
                  ) -> list[tuple[PointRun, ComparisonResult | None, Path]]:
    """:func:`run_points`, and each point's comparison with its reference if ``check``."""
    from harness.runner import check_reference

    out = []
    for run in run_points(scn, out_dir, fmus):
        ref = scn.reference_path(run.point)
        out.append((run, check_reference(scn, run.traces, ref) if check else None, ref))
    return out


def compare(run_csv: str | Path, reference_csv: str | Path, scenario: str | None = None,
            overrides: Mapping[str, float] | None = None) -> ComparisonResult:
    """A trace file against a reference file, with a scenario's tolerances (or the
    defaults), the default tube's ``abs``/``rel``/``time`` replaced by ``overrides``."""
    tols, default = {}, DEFAULT_TOLERANCE
    if scenario:
        scn = load_scenario(scenario)
        tols, default = scn.tolerances, scn.default_tolerance
    if overrides:
        default = replace(default, **dict(overrides))
    return compare_files(run_csv, reference_csv, tols, default)


@dataclass
class ReportOutcome:
    """The reports, the Markdown file and the figures written."""

    reports: list[Any]
    markdown: Path
    figures: dict[str, Path] = field(default_factory=dict)

    @property
    def failed(self) -> list[str]:
        return [r.scenario.name for r in self.reports if not r.passed]

    @property
    def faulted(self) -> list[str]:
        """The scenarios in which the controller faulted or never reached its phase."""
        return [r.scenario.name for r in self.reports if r.fault]


def _traces_from_csv(scn: Scenario, out_dir: Path) -> list[tuple[dict, dict]]:
    from harness.recording import read_trace_info

    runs = []
    for point in scn.sweep_points():
        path = trace_path(out_dir, scn.name, point)
        if not path.is_file():
            raise HarnessError(f"{path} does not exist: run without --from-csv")
        traces, partial = read_trace_info(path)
        if partial:
            raise HarnessError(f"{path} is a {partial}: run without --from-csv")
        runs.append((point, traces))
    return runs


def report(names: Sequence[str], out_dir: Path, fmus: FmuChoice = FmuChoice(),
           from_csv: bool = False, plots: bool = True, sets: Sequence[str] = ()) -> ReportOutcome:
    """Run (or read, ``from_csv``) each scenario (default: every closed-loop one) with
    the ``--set`` items ``sets``, evaluate its metrics and targets, write ``report.md``
    and one PNG per scenario (none for a run whose controller faulted)."""
    from harness.report import evaluate, to_markdown

    scns = ([load_scenario(n) for n in names] if names
            else [s for s in list_scenarios() if s.closed_loop])
    out_dir.mkdir(parents=True, exist_ok=True)
    reports, figures = [], {}
    for scn in scns:
        scn = scn.with_overrides(parse_set(sets)).on_fmus(fmus.plant, fmus.controller)
        if from_csv:
            runs, faults = _traces_from_csv(scn, out_dir), []
        else:
            done = run_points(scn, out_dir, fmus)
            runs = [(r.point, r.traces) for r in done]
            faults = [f"{point_label(r.point)}: {r.fault}" if r.point else r.fault
                      for r in done if r.fault]
        reports.append(evaluate(scn, runs, "; ".join(faults)))
        if plots and not faults:
            from harness.plots import plot_scenario

            figures[scn.name] = plot_scenario(scn, runs, figure_path(out_dir, scn.name))
    md = report_path(out_dir)
    md.write_text(to_markdown(reports, figures), encoding="utf-8")
    return ReportOutcome(reports, md, figures)


@dataclass
class Identification:
    """What the two off-line experiments identified (``values``: the controller's final
    outputs by name), beside the plant's truth."""

    scenario: Scenario
    values: dict[str, float]
    trace: Path
    fault: str = ""
    #: the controller's notes: what each experiment needed (travel, peak current, time)
    notes: tuple[str, ...] = ()

    def lines(self) -> list[str]:
        """The identification for a person, and the ``--set`` flags of a mode-2 run."""
        from harness.kinds.base import plant_parameter

        v, true = self.values, (lambda name: plant_parameter(self.scenario, name))
        k = true("k")
        return [*self.notes,
            f"k_hat  = {v['k_hat']:.6g} +- {v['k_hat_ci']:.2g} N.m/rad   (plant: {k:.6g}, "
            f"error {100 * (v['k_hat'] - k) / k:+.3f} %)",
            f"B_hat  = {v['B_hat']:.3g} +- {v['B_hat_ci']:.2g} N.m.s/rad   (plant: "
            f"{true('B'):.3g}; barely identifiable at the experiments' frequencies)",
            f"k_t    = {v['k_t_hat']:.6g} N.m/A      (plant: {true('k_t'):.6g})",
            f"tau_c  = {v['tau_coulomb_hat']:.3g} N.m        (plant: {true('tau_coulomb'):.3g})",
            f"b_visc = {v['b_visc_hat']:.3g} N.m.s/rad  (plant: {true('b_visc'):.3g})",
            f"current loop = {v['current_bandwidth_hat']:.4g} rad/s, 0 ideal   (plant: "
            f"{true('current_bandwidth'):.4g}); sensor noise {1e3 * v['current_noise_hat']:.3g} mA "
            f"(plant: {1e3 * true('current_noise'):.3g})",
            f"paper's Eq. 15, gamma-corrected: k = {v['k_hat_paper']:.6g} N.m/rad",
            f"tau_load = {v['tau_load_hat']:.3g} N.m  (static load-side torque)",
            f"trace: {self.trace}",
            "mode 2 with these: " + " ".join("--set " + shlex.quote(f"controller.{k}={x!r}")
                                             for k, x in self.start_values().items())]

    def start_values(self) -> dict[str, float | int]:
        """The controller's mode-2 start values: the controller values this run was
        given (the data sheet: ``J_m_nom``, ``J[i]``, ``i_max`` ...), then what it
        identified (:func:`harness.start_file.mode2_start_values`)."""
        from harness.start_file import mode2_start_values

        given = {k: v for k, v in self.scenario.controller.items() if k != "mode"}
        return {**given, **mode2_start_values(self.values)}

    def write(self, ssv_path: Path) -> tuple[tuple[Path, Path], list[str]]:
        """Write :meth:`start_values` as ``ssv_path`` (SSP 1.0) and the ``.toml``
        fragment beside it; also the names the controller FMU run lacks (written
        anyway: a newer controller takes them)."""
        from harness.fmu_files import model_description
        from harness.start_file import units_of, write_start_files

        values = self.start_values()
        md = model_description(self.scenario.controller_fmu or CONTROLLER_FMU)
        have = {v.name for v in md.modelVariables if v.causality == "parameter"}
        missing = [n for n in values if n not in have]
        for name in missing:
            log.warning("%s has no parameter %s: written anyway", md.modelName, name)
        desc = (f"mode-2 start values identified by flexdrive identify (mode 1) from "
                f"{self.trace.name}; flexdrive run SCENARIO --params {ssv_path.name}")
        return write_start_files(ssv_path, values, units_of(md), desc), missing


def with_params(sets: Mapping[str, Any], params: str | Path | None,
                controller: str | Path | None = None) -> dict[str, Any]:
    """``--set`` items ``sets`` after the start values of a ``--params`` file (checked
    against the ``controller`` FMU, None: dist/'s) as ``controller.NAME``: an
    explicit ``--set`` wins."""
    if params is None:
        return dict(sets)
    from harness.start_file import load_controller_params

    values = load_controller_params(params, controller or CONTROLLER_FMU)
    return {**{f"controller.{k}": v for k, v in values.items()}, **sets}


def identify(sets: Sequence[str], out_dir: Path, fmus: FmuChoice = FmuChoice()) -> Identification:
    """Run the controller's mode 1 (``table2_identification`` without its sweep) on the
    plant ``sets`` give (``--set`` items)."""
    scn = load_scenario("table2_identification")
    scn = replace(scn, name="identify", sweep={}, record=(*scn.record, *(
        f"controller.{n}" for n in IDENTIFIED if f"controller.{n}" not in scn.record)))
    scn = scn.with_overrides(parse_set(sets)).on_fmus(fmus.plant, fmus.controller)
    (run,) = run_points(scn, out_dir, fmus)
    # a drive unlike the rig may run experiment 2 again on its own band (f_init -1), and
    # on a chain slower than the rig's experiment 1 again in its time: give it the time,
    # up to eight times the scenario's
    for _ in range(3):
        if not any(s in run.fault for s in _STILL_IDENTIFYING):
            break
        log.info("identify: the experiments run again for this drive; %g s more", scn.duration)
        scn = replace(scn, duration=2 * scn.duration)
        (run,) = run_points(scn, out_dir, fmus)
    tr = run.traces
    values = {k.removeprefix("controller."): float(tr[k][-1]) for k in tr
              if k.startswith("controller.")}
    notes = tuple(run.result.extra.get("fmu_notes", ())) if run.result is not None else ()
    return Identification(scn, values, run.path, run.fault, notes)


#: how a run that ended inside experiment 1 or 2 reads (harness.runner.controller_verdict)
_STILL_IDENTIFYING = ("its last phase was 1 ", "its last phase was 2 ")

#: The controller's outputs ``identify`` prints (mode 1 sets them in experiments 1, 2).
IDENTIFIED = ("k_hat", "k_hat_ci", "B_hat", "B_hat_ci", "k_t_hat", "tau_coulomb_hat",
              "b_visc_hat", "current_bandwidth_hat", "current_noise_hat", "k_hat_paper",
              "tau_load_hat")


@dataclass
class SweepOutcome:
    """A robustness sweep's files, its summary and how many points ran now."""

    table: Path
    summary_path: Path
    figure: Path | None
    summary: Any  # harness.sweep_report.SweepSummary
    ran: int
    skipped: int

    @property
    def faulted(self) -> list[str]:
        """The errors of the points whose controller faulted (or stopped short)."""
        return [e for _, e in self.summary.failed_runs if is_fault(e)]


@dataclass(frozen=True)
class SweepSpec:
    """What ``flexdrive sweep`` varies and how (see :mod:`harness.sweep_space`):
    ``vary`` items, ``sets`` (``--set`` items applied first), ``samples`` of the
    ranges, ``seed`` and ``sampler`` of the sequence, ``metric`` and ``axes`` of the
    summary and the map (None: the first target's metric, the first two varied names),
    ``limit``: run at most that many of the missing points."""

    vary: tuple[str, ...]
    sets: tuple[str, ...] = ()
    samples: int = 16
    seed: int = 0
    sampler: str = "halton"
    metric: str | None = None
    axes: tuple[str, ...] | None = None
    limit: int | None = None
    plot: bool = True


def _sweep_metric(scn: Scenario, spec: SweepSpec) -> str:
    from harness.kinds import get_kind

    kind = get_kind(scn.kind)
    metric = spec.metric or (next(iter(scn.targets.values()))["metric"] if scn.targets else None)
    if metric is None:
        raise HarnessError(f"{scn.name} has no targets: name the metric to rank and plot "
                           f"with --metric ({', '.join(kind.metrics)})")
    if not kind.knows(metric):
        raise HarnessError(f"--metric {metric!r} is not a metric of kind {kind.name!r} "
                           f"({', '.join(kind.metrics)})")
    return metric


def sweep(scenario: str, spec: SweepSpec, out_dir: Path, workers: int | None = None,
          scheduler: str | None = None, plant: str | None = None,
          controller: str | None = None) -> SweepOutcome:
    """Run a robustness sweep of ``scenario`` (``flexdrive sweep``): check every point,
    run the ones ``out_dir``'s table lacks on Dask (on the ``plant``/``controller``
    files, None: dist/'s), writing each row as it arrives,
    then write the summary and the map. Raises :class:`HarnessError` (or its
    :class:`ScenarioError`) before anything runs if an argument or a point is bad."""
    from harness import sweep_table as T
    from harness.sweep import run_map
    from harness.sweep_report import plot_map, summarize, worse_is_larger
    from harness.sweep_space import parse_vary, sample_points

    if workers is not None and workers < 1:
        raise HarnessError(f"--workers {workers}: must be >= 1")
    base = load_scenario(scenario)
    sets = parse_set(spec.sets)
    scn = base.with_overrides(sets).on_fmus(plant, controller)
    varies = parse_vary(spec.vary)
    names = [v.name for v in varies]
    metric = _sweep_metric(scn, spec)
    axes = tuple(spec.axes) if spec.axes else tuple(names[:2])
    bad = [a for a in axes if a not in names]
    if bad or not 1 <= len(axes) <= 2:
        raise HarnessError(f"--axes {','.join(axes)}: give one or two of the varied names "
                           f"({', '.join(names)})")
    if spec.limit is not None and spec.limit < 0:
        raise HarnessError(f"--limit {spec.limit}: must be >= 0")
    points = sample_points(scn, varies, spec.samples, spec.seed, spec.sampler)
    keyed: dict[tuple[str, ...], tuple[int, dict[str, Any]]] = {}
    for i, p in enumerate(points):  # equal points (integer ranges) run once
        keyed.setdefault(tuple(repr(p[n]) for n in names), (i, p))

    with T.exclusive(out_dir):
        T.check_manifest(out_dir, T.manifest(base.source, base.name, sets, names))
        table = out_dir / T.TABLE_NAME
        header, rows = T.read_table(table, names)
        have = {T.row_key(r, names) for r in rows}
        todo = [ip for key, ip in keyed.items() if key not in have]
        skipped = len(keyed) - len(todo)
        if spec.limit is not None:
            todo = todo[: spec.limit]
        log.info("sweep %s: %d points, %d in %s already, %d to run", scn.name, len(keyed),
                 skipped, table, len(todo))
        writer = T.TableWriter(table, names, list(scn.targets), header)
        try:
            run_map(scn, todo, writer.write, workers=workers, scheduler=scheduler)
        finally:
            writer.close()
        _, rows = T.read_table(table, names)
    current = [r for r in rows if T.row_key(r, names) in keyed]
    summary = summarize(scn.name, current, names, list(scn.targets), metric,
                        worse_is_larger(scn.targets, metric), len(keyed))
    summary_path = out_dir / T.SUMMARY_NAME
    summary_path.write_text("\n".join(summary.lines()) + "\n", encoding="utf-8")
    figure = None
    if spec.plot and current:
        title = f"{scn.name}, {len(current)} points"
        figure = plot_map(current, axes, metric, title, out_dir / T.FIGURE_NAME)
    return SweepOutcome(table, summary_path, figure, summary, len(todo), skipped)
