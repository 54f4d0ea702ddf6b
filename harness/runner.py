"""Run a scenario: check it, run it on the master, record it, compare it.

:func:`run_scenario` checks the scenario against the FMUs' model descriptions before
any FMU is loaded (:mod:`harness.scenario_check`), runs it, writes its trace (complete
under its name, or partial and marked: :mod:`harness.recording`) and keeps it in
memory. While it runs (in the main thread), SIGINT and SIGTERM stop it between two
steps (:func:`harness.observers.stop_on_signals`); the trace says where.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from harness.comparison import ComparisonResult, compare_traces
from harness.errors import HarnessError
from harness.observers import stop_on_signals
from harness.naming import CONTROLLER_FMU, PLANT_FMU
from harness.metrics import CONTROL_PHASE, FORCING_PHASE, IDENTIFIED_PHASE
from harness.scenario_check import check_scenario, descriptions, fit_to_loads
from harness.scenarios import Scenario


@dataclass
class ScenarioRun:
    """A finished run: the master's result, where the CSV went, the traces in memory."""

    scenario: Scenario
    result: Any  # harness.master.RunResult
    csv_path: Path | None
    traces: dict[str, np.ndarray]


def start_values(sim: Any, scn: Scenario) -> tuple[dict[str, Any], dict[str, Any]]:
    """The plant's and controller's start values, with the scenario's seed given to
    every FMU that has an Integer ``seed`` parameter and sets none itself."""
    out = []
    for unit, table in ((sim.plant, scn.plant), (sim.controller, scn.controller)):
        values = dict(table)
        if (unit is not None and scn.seed is not None and "seed" not in values
                and unit.variables.get("seed") is not None
                and unit.variables["seed"].causality == "parameter"):
            values["seed"] = scn.seed
        out.append(values)
    return out[0], out[1]


def _fmu_paths(scn: Scenario, plant: str | Path | None,
               controller: str | Path | None) -> tuple[Path, Path | None]:
    plant_path = Path(plant) if plant else PLANT_FMU
    if not plant_path.is_file():
        raise HarnessError(f"plant FMU {plant_path} does not exist (run `flexdrive build`)")
    if not scn.closed_loop:
        if controller:
            raise HarnessError(f"scenario {scn.name} runs the plant alone (closed_loop = false); "
                               "it takes no controller")
        return plant_path, None
    ctrl_path = Path(controller) if controller else CONTROLLER_FMU
    if not ctrl_path.is_file():
        raise HarnessError(f"scenario {scn.name} needs a controller FMU: {ctrl_path} does "
                           "not exist (run `flexdrive build` or pass --controller)")
    return plant_path, ctrl_path


def run_scenario(scn: Scenario, csv_path: str | Path | None = None, *,
                 plant: str | Path | None = None, controller: str | Path | None = None,
                 sim: Any = None, progress: bool = True,
                 cache_dir: str | Path | None = None, flush_every: int = 1) -> ScenarioRun:
    """Check ``scn``, run it and record it (CSV to ``csv_path`` if given, and in memory).

    ``sim`` reuses an open :class:`harness.master.CoSimulation` (its instances are
    reset); otherwise one is made from ``plant``/``controller`` (default ``dist/``'s)
    and closed afterwards. Raises :class:`ScenarioError` before any FMU is loaded if
    the scenario does not fit the FMUs; :class:`CoSimulationError` if an FMU fails (the
    partial trace is kept, marked; a note on the error says where)."""
    from harness.master import CoSimulation
    from harness.recording import CsvTraceWriter, MemoryTrace

    if sim is None:
        plant_path, ctrl_path = _fmu_paths(scn, plant or scn.plant_fmu,
                                           controller or scn.controller_fmu)
        check_scenario(scn, descriptions(scn, plant_path, ctrl_path))
        with CoSimulation(plant_path, ctrl_path, cache_dir=cache_dir) as own:
            return run_scenario(scn, csv_path, sim=own, progress=progress,
                                flush_every=flush_every)
    if scn.closed_loop != (sim.controller is not None):
        raise HarnessError(f"scenario {scn.name} is {'closed-loop' if scn.closed_loop else 'plant-only'}"
                           " but the co-simulation " + ("has no" if scn.closed_loop else "has a")
                           + " controller")
    scn = fit_to_loads(scn, {u.role: u.md for u in sim.units})
    check_scenario(scn, {u.role: u.md for u in sim.units})
    p_start, c_start = start_values(sim, scn)
    mem = MemoryTrace()
    writer = CsvTraceWriter(csv_path, flush_every) if csv_path is not None else None
    try:
        with stop_on_signals() as stopper:
            result = sim.run(scn.duration, scn.step, plant_start=p_start, controller_start=c_start,
                             inputs=dict(scn.inputs), record=list(scn.record) if scn.record else None,
                             sinks=[mem] + ([writer] if writer else []), progress=progress,
                             record_every=scn.record_every, observers=[stopper])
    except BaseException as err:
        if writer is not None and writer.stop is not None:
            older = (f"; {writer.path} is an older complete trace" if writer.path.is_file()
                     else "")
            err.add_note(f"partial trace: {writer.partial} ({writer.rows} rows){older}")
        raise
    result.extra["fault"] = controller_verdict(sim, scn)
    return ScenarioRun(scn, result, writer.path if writer else None, mem.arrays())


def _phase_labels(unit: Any) -> dict[int, str]:
    """The controller's phases by number, from its ``phase`` output's description
    ("0 initialising; 1 experiment 1 (...); ...")."""
    text = unit.variables["phase"].description or ""
    return {int(m[1]): m[2].strip() for m in re.finditer(r"(?:^|;)\s*(\d+) ([^;]+)",
                                                          text.partition(": ")[2] or text)}


def expected_phase(scn: Scenario, unit: Any) -> int | None:
    """The phase the project's controller ends a run of ``scn`` in when all went well:
    3 in mode 1 (identification only), 5 with a forcing test, else 4 (control); None
    for a controller without ``mode`` and ``phase``."""
    if "phase" not in unit.variables or "mode" not in unit.variables:
        return None

    def value(name: str, default: float) -> float:
        v = unit.variables.get(name)
        return float(scn.controller.get(name, v.start if v is not None else default))
    if value("mode", 0) == 1:
        return IDENTIFIED_PHASE
    return FORCING_PHASE if value("forcing_amplitude", 0.0) > 0 else CONTROL_PHASE


def controller_verdict(sim: Any, scn: Scenario) -> str:
    """Why the controller did not end the run where ``scn`` expects ("" if it did): its
    fault (``fault`` true: the message it logged), or the phase it stopped in."""
    unit = sim.controller
    if unit is None or "phase" not in unit.variables:
        return ""
    names = ["phase", *(["fault"] if "fault" in unit.variables else [])]
    values = unit.reader(names)()
    phase = int(values[0])
    if len(values) > 1 and values[1]:
        said = [m.text for m in unit.messages if "fault" in m.text] or [unit.last_message()]
        return "fault: " + (" ".join(said[-1].split()) or "(the controller logged nothing)")
    want = expected_phase(scn, unit)
    if want is None or phase == want:
        return ""
    labels = _phase_labels(unit)
    return (f"the controller never entered its phase {want} ({labels.get(want, '?')}) in "
            f"{scn.duration:g} s: its last phase was {phase} ({labels.get(phase, '?')})")


def check_reference(scn: Scenario, traces: Mapping[str, np.ndarray],
                    reference: str | Path | None = None) -> ComparisonResult:
    """Compare ``traces`` (made here, now) with the scenario's reference file inside its
    tolerances; the result notes package versions other than the reference's."""
    from harness.comparison import versions_note
    from harness.recording import package_versions, read_trace_info, read_trace_versions

    path = Path(reference) if reference is not None else scn.reference_path()
    if not path.is_file():
        raise HarnessError(f"reference {path} does not exist (run `flexdrive reference {scn.name}`)")
    ref, partial = read_trace_info(path)
    if partial:
        raise HarnessError(f"reference {path} is a {partial}")
    res = compare_traces(traces, ref, scn.tolerances, scn.default_tolerance)
    res.versions_note = versions_note(package_versions(), read_trace_versions(path))
    return res
