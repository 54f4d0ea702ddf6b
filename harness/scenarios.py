"""Experiments as data: one TOML file per scenario in ``harness/scenarios/``.

A scenario file (every key but ``name`` and ``duration`` optional)::

    name = "plant_multisine"        # must equal the file's stem
    description = "one line: what the experiment shows"
    duration = 4.0                  # s, a whole number of steps
    step = 1e-3                     # s, the communication step (default 1e-3)
    seed = 7                        # given to every FMU's Integer parameter `seed`
                                    # unless its table sets `seed` itself
    closed_loop = true              # false: the plant alone (then [inputs.i_ref])
    record = ["plant.theta[3]", "controller.theta_hat[3]"]   # default: all outputs
    record_every = 10               # write every 10th step (and the last); default 1
    reference = "plant_multisine.csv"   # in tests/reference/ (default "<name>.csv")
    tau_ext = [[0.0, 0.0], [2.0, 2e-3]] # steps [time s, value N.m], value held from
                                        # its time on (0 before the first); shorthand
                                        # for [inputs.tau_ext] steps = ...

    [plant]                         # plant start values by FMI name
    encoder_cpr = 8000
    "J[3]" = 7e-4

    [controller]                    # controller start values by FMI name
    kp = 2.0

    [inputs.i_ref]                  # any plant input: offset + steps + sum of sines
    offset = 0.0
    steps = [[0.0, 0.0]]
    sines = [[0.03, 1.0, 0.0]]      # [amplitude, angular frequency rad/s, phase rad]

    [tolerances]                    # tube of harness.comparison, per recorded signal
    default = { abs = 1e-9, rel = 1e-3, time = 1e-3 }
    "plant.encoder_count" = { abs = 1 }      # unset fields come from default

    kind = "setpoint"               # what the report computes and plots: one of KINDS
    [sweep]                         # run once per column (lists of equal length, zipped),
    "controller.seed" = [1, 2, 3]   # e.g. five identifications (Table 2); a sweep runs
    "plant.seed" = [1, 2, 3]        # on Dask (harness.sweep); keys as for --set

    [targets.final_load3]           # named metrics with limits, for the report module:
    metric = "final_value"          # loaded and checked for shape only (a string
    signal = "plant.theta[3]"       # `metric`, numeric `min` and/or `max`; other keys
    min = 0.5                       # are free and kept as they are)
    max = 2.0

Unknown keys raise :class:`ScenarioError` naming the file and the key.
"""
from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from harness.comparison import ComparisonResult, Tolerance, compare_traces
from harness.errors import HarnessError, ScenarioError

log = logging.getLogger(__name__)

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
ROOT = Path(__file__).resolve().parent.parent
REFERENCE_DIR = ROOT / "tests" / "reference"
DIST = ROOT / "dist"
PLANT_FMU = DIST / "FlexibleDrive.fmu"
CONTROLLER_FMU = DIST / "SensorlessPID.fmu"

#: Kinds of experiment the report knows (harness.report): metrics and plots per kind.
KINDS = ("plant", "rigid_motion", "identification", "flexible_estimation", "setpoint",
         "tracking", "external_torque")

_TOP_KEYS = {"name", "description", "duration", "step", "seed", "closed_loop", "record", "record_every",
             "kind", "sweep",
             "reference", "tau_ext", "plant", "controller", "inputs", "tolerances", "targets"}
_INPUT_KEYS = {"offset", "steps", "sines"}
_TOL_KEYS = {"abs", "rel", "time"}
DEFAULT_TOLERANCE = Tolerance(abs=1e-9, rel=1e-3, time=1e-3)


@dataclass(frozen=True)
class InputSignal:
    """``offset + steps(t) + sum(a sin(w t + phi))``, evaluated at ``t_k`` and held over
    the step. ``steps``: ``(time, value)`` pairs; the last pair whose time is at most
    ``t`` (within 1e-9 s, so a switch at ``0.5`` acts at the step ``t_k = 0.5``) gives
    the value, 0 before the first."""

    offset: float = 0.0
    steps: tuple[tuple[float, float], ...] = ()
    sines: tuple[tuple[float, float, float], ...] = ()

    def __call__(self, t: float) -> float:
        v = self.offset
        for ts, val in reversed(self.steps):
            if t >= ts - 1e-9:
                v += val
                break
        for a, w, phi in self.sines:
            v += a * math.sin(w * t + phi)
        return v


@dataclass(frozen=True)
class Scenario:
    """One experiment (see the module docstring for the file format)."""

    name: str
    description: str
    duration: float
    step: float = 1e-3
    seed: int | None = None
    closed_loop: bool = True
    plant: dict[str, Any] = field(default_factory=dict)
    controller: dict[str, Any] = field(default_factory=dict)
    inputs: dict[str, InputSignal] = field(default_factory=dict)
    record: tuple[str, ...] | None = None
    record_every: int = 1
    kind: str = "plant"
    sweep: dict[str, tuple[Any, ...]] = field(default_factory=dict)
    reference: str = ""
    tolerances: dict[str, Tolerance] = field(default_factory=dict)
    default_tolerance: Tolerance = DEFAULT_TOLERANCE
    targets: dict[str, dict[str, Any]] = field(default_factory=dict)
    source: Path | None = None

    def reference_path(self) -> Path:
        """``tests/reference/<reference>``."""
        return REFERENCE_DIR / (self.reference or f"{self.name}.csv")

    def with_overrides(self, sets: Mapping[str, Any]) -> "Scenario":
        """A copy with ``plant.NAME``, ``controller.NAME``, ``duration``, ``step`` or
        ``seed`` replaced (the CLI's ``--set``)."""
        plant, ctrl, top = dict(self.plant), dict(self.controller), {}
        for key, value in sets.items():
            role, dot, var = key.partition(".")
            if dot and role == "plant":
                plant[var] = value
            elif dot and role == "controller":
                ctrl[var] = value
            elif key in ("duration", "step"):
                top[key] = _number(value, key, self._where())
            elif key == "seed":
                top[key] = _integer(value, key, self._where())
            else:
                raise ScenarioError(f"--set {key}=...: use plant.NAME, controller.NAME, "
                                    "duration, step or seed")
        return replace(self, plant=plant, controller=ctrl, **top)

    def sweep_points(self) -> list[dict[str, Any]]:
        """The sweep's runs as ``--set`` dicts (one empty dict without a sweep)."""
        if not self.sweep:
            return [{}]
        n = len(next(iter(self.sweep.values())))
        return [{k: v[i] for k, v in self.sweep.items()} for i in range(n)]

    def _where(self) -> str:
        return str(self.source) if self.source else self.name


def _number(v: Any, key: str, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(f"{where}: {key} must be a finite number, got {v!r}")
    return float(v)


def _integer(v: Any, key: str, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ScenarioError(f"{where}: {key} must be an integer, got {v!r}")
    return v


def _table(v: Any, key: str, where: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ScenarioError(f"{where}: {key} must be a table, got {v!r}")
    return v


def _unknown(keys: Iterable[str], allowed: set[str], prefix: str, where: str) -> None:
    bad = [k for k in keys if k not in allowed]
    if bad:
        raise ScenarioError(f"{where}: unknown key {prefix}{bad[0]!r} "
                            f"(allowed: {', '.join(sorted(allowed))})")


def _pairs(v: Any, key: str, where: str, width: int) -> tuple[tuple[float, ...], ...]:
    if not isinstance(v, list) or not all(isinstance(r, list) and len(r) == width for r in v):
        raise ScenarioError(f"{where}: {key} must be a list of [{', '.join(['x'] * width)}] "
                            f"rows, got {v!r}")
    return tuple(tuple(_number(x, key, where) for x in r) for r in v)


def _input(v: Any, key: str, where: str) -> InputSignal:
    t = _table(v, key, where)
    _unknown(t, _INPUT_KEYS, f"{key}.", where)
    steps = _pairs(t.get("steps", []), f"{key}.steps", where, 2)
    if any(b[0] < a[0] for a, b in zip(steps, steps[1:])):
        raise ScenarioError(f"{where}: {key}.steps times must be non-decreasing")
    return InputSignal(_number(t.get("offset", 0.0), f"{key}.offset", where), steps,
                       _pairs(t.get("sines", []), f"{key}.sines", where, 3))


def _start_values(v: Any, key: str, where: str) -> dict[str, Any]:
    t = _table(v, key, where)
    for name, val in t.items():
        if isinstance(val, bool):
            continue
        if not isinstance(val, (int, float)) or not math.isfinite(val):
            raise ScenarioError(f"{where}: {key}.{name} must be a finite number or a boolean, "
                                f"got {val!r}")
    return dict(t)


def _tolerance(v: Any, key: str, where: str, base: Tolerance) -> Tolerance:
    t = _table(v, key, where)
    _unknown(t, _TOL_KEYS, f"{key}.", where)
    vals = {k: _number(t[k], f"{key}.{k}", where) for k in t}
    try:
        return replace(base, **vals)
    except HarnessError as err:
        raise ScenarioError(f"{where}: {key}: {err}") from err


def _targets(v: Any, where: str) -> dict[str, dict[str, Any]]:
    out = {}
    for name, t in _table(v, "targets", where).items():
        t = _table(t, f"targets.{name}", where)
        if not isinstance(t.get("metric"), str):
            raise ScenarioError(f"{where}: targets.{name}.metric must be a string")
        limits = [k for k in ("min", "max") if k in t]
        if not limits:
            raise ScenarioError(f"{where}: targets.{name} needs a min and/or a max")
        for k in limits:
            _number(t[k], f"targets.{name}.{k}", where)
        out[name] = dict(t)
    return out


def parse_scenario(data: Mapping[str, Any], where: str, source: Path | None = None) -> Scenario:
    """Validate a scenario's TOML data (``where`` names it in errors)."""
    _unknown(data, _TOP_KEYS, "", where)
    for key in ("name", "duration"):
        if key not in data:
            raise ScenarioError(f"{where}: missing key {key!r}")
    name = data["name"]
    if not isinstance(name, str) or not name:
        raise ScenarioError(f"{where}: name must be a non-empty string")
    if source is not None and source.stem != name:
        raise ScenarioError(f"{where}: name {name!r} differs from the file's stem {source.stem!r}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise ScenarioError(f"{where}: description must be a string")
    duration = _number(data["duration"], "duration", where)
    step = _number(data.get("step", 1e-3), "step", where)
    if duration <= 0 or step <= 0:
        raise ScenarioError(f"{where}: duration and step must be > 0")
    n = round(duration / step)
    if abs(n * step - duration) > 1e-9 * max(1.0, duration):
        raise ScenarioError(f"{where}: duration {duration} is not a whole number of steps {step}")
    seed = _integer(data["seed"], "seed", where) if "seed" in data else None
    closed = data.get("closed_loop", True)
    if not isinstance(closed, bool):
        raise ScenarioError(f"{where}: closed_loop must be true or false")
    inputs = {k: _input(v, f"inputs.{k}", where)
              for k, v in _table(data.get("inputs", {}), "inputs", where).items()}
    if "tau_ext" in data:
        if "tau_ext" in inputs:
            raise ScenarioError(f"{where}: give tau_ext either as tau_ext or as [inputs.tau_ext]")
        inputs["tau_ext"] = InputSignal(steps=_pairs(data["tau_ext"], "tau_ext", where, 2))
    if closed and "i_ref" in inputs:
        raise ScenarioError(f"{where}: inputs.i_ref is the controller's output in a closed loop "
                            "(set closed_loop = false for a plant-only experiment)")
    record = data.get("record")
    if record is not None:
        if not isinstance(record, list) or not all(isinstance(r, str) for r in record) or not record:
            raise ScenarioError(f"{where}: record must be a non-empty list of signal names")
        bad = [r for r in record if r.partition(".")[0] not in ("plant", "controller")
               or "." not in r]
        if bad:
            raise ScenarioError(f"{where}: record entry {bad[0]!r} must start with "
                                "'plant.' or 'controller.'")
        record = tuple(record)
    kind = data.get("kind", "plant")
    if kind not in KINDS:
        raise ScenarioError(f"{where}: kind {kind!r} is not one of {', '.join(KINDS)}")
    sweep = {}
    for key, values in _table(data.get("sweep", {}), "sweep", where).items():
        if not isinstance(values, list) or not values:
            raise ScenarioError(f"{where}: sweep.{key} must be a non-empty list")
        sweep[key] = tuple(values)
    if len({len(v) for v in sweep.values()}) > 1:
        raise ScenarioError(f"{where}: the sweep's lists must have equal lengths")
    record_every = _integer(data.get("record_every", 1), "record_every", where)
    if record_every < 1:
        raise ScenarioError(f"{where}: record_every must be >= 1, got {record_every}")
    ref = data.get("reference", f"{name}.csv")
    if not isinstance(ref, str) or not ref:
        raise ScenarioError(f"{where}: reference must be a file name")
    tols_in = dict(_table(data.get("tolerances", {}), "tolerances", where))
    default = (_tolerance(tols_in.pop("default"), "tolerances.default", where, DEFAULT_TOLERANCE)
               if "default" in tols_in else DEFAULT_TOLERANCE)
    tols = {k: _tolerance(v, f"tolerances.{k!r}", where, default) for k, v in tols_in.items()}
    return Scenario(name=name, description=desc, duration=duration, step=step, seed=seed,
                    closed_loop=closed,
                    plant=_start_values(data.get("plant", {}), "plant", where),
                    controller=_start_values(data.get("controller", {}), "controller", where),
                    inputs=inputs, record=record, record_every=record_every, kind=kind,
                    sweep=sweep,
                    reference=ref, tolerances=tols,
                    default_tolerance=default, targets=_targets(data.get("targets", {}), where),
                    source=source)


def scenario_files() -> list[Path]:
    """The packaged scenario files, sorted by name."""
    return sorted(SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a packaged scenario by name (``plant_multisine``) or any ``.toml`` file."""
    p = Path(name_or_path)
    if p.suffix != ".toml":
        p = SCENARIO_DIR / f"{name_or_path}.toml"
        if not p.is_file():
            names = [f.stem for f in scenario_files()]
            raise ScenarioError(f"no scenario {str(name_or_path)!r} (scenarios: {', '.join(names)})")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise ScenarioError(f"cannot read {p}: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{p}: not valid TOML: {err}") from err
    return parse_scenario(data, str(p), p)


def list_scenarios() -> list[Scenario]:
    """Every packaged scenario, loaded (an invalid file raises)."""
    return [load_scenario(p) for p in scenario_files()]


@dataclass
class ScenarioRun:
    """A finished run: the master's result, where the CSV went, the traces in memory."""

    scenario: Scenario
    result: Any  # harness.coupling.RunResult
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


def run_scenario(scn: Scenario, csv_path: str | Path | None = None, *,
                 plant: str | Path | None = None, controller: str | Path | None = None,
                 sim: Any = None, progress: bool = True,
                 cache_dir: str | Path | None = None, flush_every: int = 1) -> ScenarioRun:
    """Run ``scn`` and record it (CSV to ``csv_path`` if given, and in memory).

    ``sim`` reuses an open :class:`harness.coupling.CoSimulation` (its instances are
    reset); otherwise one is made from ``plant``/``controller`` (default ``dist/``'s)
    and closed afterwards. Raises :class:`CoSimulationError` if an FMU fails (the CSV
    then holds every row before the failing step)."""
    from harness.coupling import CoSimulation
    from harness.recording import CsvTraceWriter, MemoryTrace

    own = sim is None
    if own:
        plant_path = Path(plant) if plant else PLANT_FMU
        ctrl_path = None
        if scn.closed_loop:
            ctrl_path = Path(controller) if controller else CONTROLLER_FMU
            if not ctrl_path.is_file():
                raise HarnessError(f"scenario {scn.name} needs a controller FMU: {ctrl_path} does "
                                   "not exist (run `flexdrive build` or pass --controller)")
        elif controller:
            raise HarnessError(f"scenario {scn.name} runs the plant alone (closed_loop = false); "
                               "it takes no controller")
        if not plant_path.is_file():
            raise HarnessError(f"plant FMU {plant_path} does not exist (run `flexdrive build`)")
        sim = CoSimulation(plant_path, ctrl_path, cache_dir=cache_dir)
    try:
        if scn.closed_loop != (sim.controller is not None):
            raise HarnessError(f"scenario {scn.name} is {'closed-loop' if scn.closed_loop else 'plant-only'}"
                               " but the co-simulation " + ("has no" if scn.closed_loop else "has a")
                               + " controller")
        p_start, c_start = start_values(sim, scn)
        mem = MemoryTrace()
        sinks: list[Any] = [mem]
        out = Path(csv_path) if csv_path is not None else None
        if out is not None:
            sinks.append(CsvTraceWriter(out, flush_every))
        result = sim.run(scn.duration, scn.step, plant_start=p_start,
                         controller_start=c_start,
                         inputs=dict(scn.inputs), record=list(scn.record) if scn.record else None,
                         sinks=sinks, progress=progress, record_every=scn.record_every)
        return ScenarioRun(scn, result, out, mem.arrays())
    finally:
        if own:
            sim.close()


def check_reference(scn: Scenario, traces: Mapping[str, np.ndarray],
                    reference: str | Path | None = None) -> ComparisonResult:
    """Compare ``traces`` with the scenario's reference file inside its tolerances."""
    from harness.recording import read_trace

    path = Path(reference) if reference is not None else scn.reference_path()
    if not path.is_file():
        raise HarnessError(f"reference {path} does not exist (run `flexdrive reference {scn.name}`)")
    return compare_traces(traces, read_trace(path), scn.tolerances, scn.default_tolerance)


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """``["plant.k=0.12", "controller.mode=2", "seed=3"]`` -> dict (numbers parsed:
    an integer literal stays an int, ``true``/``false`` are booleans)."""
    out: dict[str, Any] = {}
    for item in items:
        key, eq, text = item.partition("=")
        key, text = key.strip(), text.strip()
        if not eq or not key or not text:
            raise ScenarioError(f"--set {item!r}: expected NAME=VALUE")
        if text.lower() in ("true", "false"):
            out[key] = text.lower() == "true"
            continue
        try:
            out[key] = int(text)
        except ValueError:
            try:
                out[key] = float(text)
            except ValueError:
                raise ScenarioError(f"--set {item!r}: {text!r} is not a number") from None
            if not math.isfinite(out[key]):
                raise ScenarioError(f"--set {item!r}: the value must be finite")
    return out
