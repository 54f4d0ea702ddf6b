"""Experiments as data: one TOML file per scenario in ``harness/scenarios/``.

A scenario file (every key but ``name`` and ``duration`` optional)::

    name = "plant_multisine"        # must equal the file's stem
    description = "one line: what the experiment shows"
    kind = "plant"                  # what the report computes and plots (harness.kinds)
    duration = 4.0                  # s, a whole number of steps
    step = 1e-3                     # s, the communication step (default 1e-3)
    seed = 7                        # given to every FMU's Integer parameter `seed`
                                    # unless its table sets `seed` itself
    closed_loop = true              # false: the plant alone (then [inputs.i_ref])
    record = ["plant.theta[3]", "controller.theta_hat[3]"]   # default: all outputs
    record_every = 10               # write every 10th step (and the last); default 1
    reference = "plant_multisine.csv"   # in tests/reference/ (default "<name>.csv")
    tau_ext = [[0.0, 0.0], [2.0, 2e-3]] # steps [time s, value N.m] held from their time
                                        # on: shorthand for [inputs.tau_ext] steps = ...

    [plant]                         # plant start values by FMI name
    encoder_cpr = 8000
    [controller]                    # controller start values by FMI name
    kp = 2.0

    [inputs.i_ref]                  # any plant input: offset + steps + sum of sines
    offset = 0.0
    steps = [[0.0, 0.0]]
    sines = [[0.03, 1.0, 0.0]]      # [amplitude, angular frequency rad/s, phase rad]

    [tolerances]                    # tubes of harness.comparison, per recorded signal
    profile = "closed_loop"         # inherit harness/scenarios/profiles/tolerances.toml
    default = { abs = 1e-9, rel = 1e-3, time = 1e-3 }
    "plant.encoder_count" = { abs = 1 }      # unset fields come from default

    [sweep]                         # run once per column (lists of equal length, zipped)
    "controller.seed" = [1, 2, 3]   # keys as for --set

    [report]                        # numbers the kind needs (its `options`)
    sine_amplitude = 2.0

    [targets.final_load3]           # a metric of the kind, with limits
    metric = "peak_abs_rad[3]"      # other keys (e.g. `signal`) are kept as they are
    min = 0.5
    max = 2.0

Reading a file checks its shape: an unknown key, a wrong type, a kind or a target
metric the harness does not know raise :class:`ScenarioError` naming the file, the key
and the reason. Before a run, :mod:`harness.scenario_check` checks it against the FMUs'
model descriptions (names, types, ranges, recorded signals).
"""
from __future__ import annotations

import logging
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

from harness import naming
from harness.comparison import Tolerance
from harness.errors import ScenarioError
from harness.fmu_files import is_paper_plant
from harness.kinds import KINDS as _KINDS
from harness.naming import CONTROLLER_FMU, PLANT_FMU, SCENARIO_DIR  # noqa: F401 (public)
from harness.scenario_fields import (InputSignal, input_signal, integer, number, pairs,
                                     start_values, string, table, targets, tolerances, unknown)

log = logging.getLogger(__name__)

#: Kinds of experiment the report knows (one module each in harness.kinds).
KINDS = tuple(_KINDS)
DEFAULT_TOLERANCE = Tolerance(abs=1e-9, rel=1e-3, time=1e-3)
_TOP_KEYS = {"name", "description", "duration", "step", "seed", "closed_loop", "record",
             "record_every", "kind", "sweep", "reference", "tau_ext", "plant", "controller",
             "inputs", "tolerances", "targets", "report"}


@dataclass(frozen=True)
class Scenario:
    """One experiment (see the module docstring for the file format). ``tolerances``
    holds every entry in force (the profile's and the file's); ``own_tolerances`` the
    names the file itself gives."""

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
    report: dict[str, float] = field(default_factory=dict)
    own_tolerances: tuple[str, ...] = ()
    plant_fmu: Path | None = None       # the FMUs it runs on (None: dist/'s)
    controller_fmu: Path | None = None
    changed_plant: tuple[str, ...] = ()  # plant start values --set or a sweep changed

    def reference_path(self, point: Mapping[str, Any] | None = None) -> Path:
        """``tests/reference/<reference>`` (of a sweep ``point``: beside it)."""
        return naming.reference_path(
            naming.REFERENCE_DIR / (self.reference or naming.reference_name(self.name)), point)

    def where(self) -> str:
        """The file (or the name) errors cite."""
        return str(self.source) if self.source else self.name

    def with_overrides(self, sets: Mapping[str, Any]) -> "Scenario":
        """A copy with ``plant.NAME``, ``controller.NAME``, ``duration``, ``step`` or
        ``seed`` replaced (the CLI's ``--set``, a sweep's point)."""
        plant, ctrl, top = dict(self.plant), dict(self.controller), {}
        for key, value in sets.items():
            role, dot, var = key.partition(".")
            if dot and role in ("plant", "controller"):
                start_values({var: value}, f"--set {role}", self.where())
                (plant if role == "plant" else ctrl)[var] = value
            elif key in ("duration", "step"):
                top[key] = number(value, f"--set {key}", self.where())
            elif key == "seed":
                top[key] = integer(value, "--set seed", self.where())
            else:
                raise ScenarioError(f"{self.where()}: --set {key}: unknown key (use plant.NAME, "
                                    "controller.NAME, duration, step or seed)")
        changed = tuple(dict.fromkeys([*self.changed_plant, *(
            k.partition(".")[2] for k in sets if k.startswith("plant."))]))
        out = replace(self, plant=plant, controller=ctrl, changed_plant=changed, **top)
        _steps(out.duration, out.step, self.where())
        return out

    def on_fmus(self, plant: str | Path | None, controller: str | Path | None) -> "Scenario":
        """A copy that runs on the ``plant``/``controller`` files (None: dist/'s)."""
        return replace(self, plant_fmu=Path(plant) if plant else None,
                       controller_fmu=Path(controller) if controller else None)

    def on_paper_rig(self, point: Mapping[str, Any] | None = None) -> bool:
        """Whether this run is the paper's experiment on the paper's rig: a packaged
        scenario whose plant values no ``--set`` or sweep ``point`` changed, on a plant
        FMU with the parameters of dist/'s (n = 3, the paper's Table 1)."""
        if self.changed_plant or any(k.startswith("plant.") for k in (point or {})):
            return False
        if self.source is None or self.source.resolve().parent != SCENARIO_DIR.resolve():
            return False
        return is_paper_plant(self.plant_fmu)

    def sweep_points(self) -> list[dict[str, Any]]:
        """The sweep's runs as ``--set`` dicts (one empty dict without a sweep)."""
        if not self.sweep:
            return [{}]
        n = len(next(iter(self.sweep.values())))
        return [{k: v[i] for k, v in self.sweep.items()} for i in range(n)]


def _steps(duration: float, step: float, where: str) -> None:
    if duration <= 0 or step <= 0:
        raise ScenarioError(f"{where}: duration, step: must be > 0 (got {duration}, {step})")
    n = round(duration / step)
    if abs(n * step - duration) > 1e-9 * max(1.0, duration):
        raise ScenarioError(f"{where}: duration: {duration} s is not a whole number of "
                            f"steps of {step} s")


def _inputs(data: Mapping[str, Any], closed: bool, where: str) -> dict[str, InputSignal]:
    inputs = {k: input_signal(v, f"inputs.{k}", where)
              for k, v in table(data.get("inputs", {}), "inputs", where).items()}
    if "tau_ext" in data:
        if "tau_ext" in inputs:
            raise ScenarioError(f"{where}: tau_ext: given both as tau_ext and as [inputs.tau_ext]")
        inputs["tau_ext"] = InputSignal(steps=pairs(data["tau_ext"], "tau_ext", where, 2))
    if closed and "i_ref" in inputs:
        raise ScenarioError(f"{where}: inputs.i_ref: the controller's output in a closed loop "
                            "(set closed_loop = false for a plant-only experiment)")
    return inputs


def _record(value: Any, where: str) -> tuple[str, ...] | None:
    if value is None:
        return None
    if not isinstance(value, list) or not value or not all(isinstance(r, str) for r in value):
        raise ScenarioError(f"{where}: record: must be a non-empty list of signal names")
    for r in value:
        if r.partition(".")[0] not in ("plant", "controller") or "." not in r:
            raise ScenarioError(f"{where}: record: entry {r!r} must start with 'plant.' or "
                                "'controller.'")
    return tuple(value)


def _sweep(value: Any, where: str) -> dict[str, tuple[Any, ...]]:
    sweep = {}
    for key, values in table(value, "sweep", where).items():
        if key not in ("duration", "step", "seed") and key.partition(".")[0] not in (
                "plant", "controller") or key.endswith("."):
            raise ScenarioError(f"{where}: sweep.{key}: unknown key (use plant.NAME, "
                                "controller.NAME, duration, step or seed)")
        if not isinstance(values, list) or not values:
            raise ScenarioError(f"{where}: sweep.{key}: must be a non-empty list")
        sweep[key] = tuple(values)
    if len({len(v) for v in sweep.values()}) > 1:
        raise ScenarioError(f"{where}: sweep: the lists must have equal lengths")
    return sweep


def _report(value: Any, kind: str, where: str) -> dict[str, float]:
    t = table(value, "report", where)
    unknown(t, set(_KINDS[kind].options), "report.", where)
    return {k: number(v, f"report.{k}", where) for k, v in t.items()}


def parse_scenario(data: Mapping[str, Any], where: str, source: Path | None = None) -> Scenario:
    """Validate a scenario's TOML data (``where`` names it in errors)."""
    unknown(data, _TOP_KEYS, "", where)
    for key in ("name", "duration"):
        if key not in data:
            raise ScenarioError(f"{where}: {key}: missing")
    name = string(data["name"], "name", where)
    if source is not None and source.stem != name:
        raise ScenarioError(f"{where}: name: {name!r} differs from the file's stem {source.stem!r}")
    duration = number(data["duration"], "duration", where)
    step = number(data.get("step", 1e-3), "step", where)
    _steps(duration, step, where)
    closed = data.get("closed_loop", True)
    if not isinstance(closed, bool):
        raise ScenarioError(f"{where}: closed_loop: must be true or false, got {closed!r}")
    kind = data.get("kind", "plant")
    if kind not in _KINDS:
        raise ScenarioError(f"{where}: kind: {kind!r} is not one of {', '.join(_KINDS)}")
    record_every = integer(data.get("record_every", 1), "record_every", where)
    if record_every < 1:
        raise ScenarioError(f"{where}: record_every: must be >= 1, got {record_every}")
    default, tols, own = tolerances(data.get("tolerances", {}), where, DEFAULT_TOLERANCE)
    return Scenario(
        name=name, description=string(data.get("description", ""), "description", where, True),
        duration=duration, step=step,
        seed=integer(data["seed"], "seed", where) if "seed" in data else None,
        closed_loop=closed, plant=start_values(data.get("plant", {}), "plant", where),
        controller=start_values(data.get("controller", {}), "controller", where),
        inputs=_inputs(data, closed, where), record=_record(data.get("record"), where),
        record_every=record_every, kind=kind, sweep=_sweep(data.get("sweep", {}), where),
        reference=string(data.get("reference", naming.reference_name(name)), "reference", where),
        tolerances=tols, default_tolerance=default, own_tolerances=own,
        targets=targets(data.get("targets", {}), where, _KINDS[kind]),
        report=_report(data.get("report", {}), kind, where), source=source)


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
    return out


def __getattr__(name: str) -> Any:  # the runner's names, for code that imports them here
    if name in ("run_scenario", "check_reference", "start_values", "ScenarioRun"):
        from harness import runner

        return getattr(runner, name)
    if name == "REFERENCE_DIR":
        return naming.REFERENCE_DIR
    raise AttributeError(name)
