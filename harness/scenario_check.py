"""A scenario checked against the FMUs before anything runs.

:func:`check_scenario` reads the FMUs' model descriptions from their zip files (nothing
is extracted or loaded) and refuses, naming the file, the key and the reason:

- a start value (``[plant]``, ``[controller]``, ``--set``, a sweep's column) for a
  variable the FMU does not have or cannot take (outputs, constants);
- a value of the wrong type (a non-integral or boolean value for an Integer, a number
  for a Boolean, a boolean for a Real);
- a value out of the parameter's range: the model description's ``min``/``max`` where
  it gives them, else :data:`RANGES`;
- a recorded signal, or an input, the FMU does not have;
- a tolerance the file itself gives for a signal the scenario does not record (a
  profile's entries may cover signals it does not record).

:data:`RANGES` declares the ranges of the contract's parameters (``INTERFACE.md``), no
stricter than the FMUs' own checks (a test holds them to it); a parameter it does not
list (a new one) is checked for name and type only. ``J[]``
stands for every ``J[i]``; ``"n"`` as an upper bound is the number of loads (the
``J[i]`` parameters of that FMU).
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from harness.errors import ScenarioError
from harness.fmu_files import model_description, n_loads, near_names, settable_names
from harness.naming import CONTROLLER_FMU, PLANT_FMU

if TYPE_CHECKING:
    from harness.scenarios import Scenario

log = logging.getLogger(__name__)
_INDEXED = re.compile(r"(\w+)\.(\w+)\[(\d+)\]")


@dataclass(frozen=True)
class Range:
    """``lo <= value <= hi`` (``lo < value`` when ``lo_open``); None: unbounded;
    ``hi = "n"``: the number of loads."""

    lo: float | None = None
    hi: float | str | None = None
    lo_open: bool = False

    def violation(self, value: float, n_loads: int) -> str:
        """Why ``value`` is out of range ("" if it is not)."""
        hi = n_loads if self.hi == "n" else self.hi
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return f"must be {'>' if self.lo_open else '>='} {self.lo:g}" + (
                f" and <= {hi:g}" if hi is not None else "")
        if hi is not None and value > hi:
            return f"must be <= {hi:g}" + (f" and >= {self.lo:g}" if self.lo is not None else "")
        return ""


POSITIVE = Range(0.0, lo_open=True)
NON_NEGATIVE = Range(0.0)

#: Ranges of the contract's parameters per FMU role (INTERFACE.md, the FMUs' readmes).
RANGES: dict[str, dict[str, Range]] = {
    "plant": {
        "J_m": POSITIVE, "J[]": POSITIVE, "k": POSITIVE, "B": NON_NEGATIVE, "k_t": POSITIVE,
        "tau_coulomb": NON_NEGATIVE, "b_visc": NON_NEGATIVE, "current_bandwidth": NON_NEGATIVE,
        "current_noise": NON_NEGATIVE, "encoder_cpr": NON_NEGATIVE, "seed": NON_NEGATIVE,
    },
    "controller": {
        "mode": Range(0, 2), "controlled_mass": Range(1, "n"), "control_law": Range(0, 1),
        "observer": Range(0, 1), "trajectory": Range(0, 2), "excitation": Range(0, 1),
        "J_m_nom": POSITIVE, "k_t_nom": POSITIVE, "J[]": POSITIVE, "g_dist": POSITIVE,
        "g_lpf": POSITIVE, "f_init": Range(-1.0), "travel_limit": NON_NEGATIVE, "i_max": POSITIVE, "sample_time": POSITIVE,
        "k_hat_start": NON_NEGATIVE, "B_hat_start": NON_NEGATIVE,
        "tau_coulomb_start": NON_NEGATIVE, "b_visc_start": NON_NEGATIVE,
        "current_bandwidth_start": NON_NEGATIVE,
        "kp": NON_NEGATIVE, "ki": NON_NEGATIVE, "kd": NON_NEGATIVE,
        "trajectory_time": NON_NEGATIVE, "forcing_amplitude": NON_NEGATIVE,
        "encoder_cpr": NON_NEGATIVE, "seed": NON_NEGATIVE, "model_current": Range(0, 1),
        "k_source": Range(0, 2), "fail_safe": Range(0, 1),
        "dither": Range(-1.0), "dither_freq": Range(-1.0), "dither_trigger": Range(-1.0),
        "integral_hold": Range(-1.0),
    },
}


def _range(role: str, v: Any, n_loads: int) -> Range | None:
    lo, hi = getattr(v, "min", None), getattr(v, "max", None)
    if lo is not None or hi is not None:
        return Range(float(lo) if lo is not None else None, float(hi) if hi is not None else None)
    table = RANGES.get(role, {})
    return table.get(v.name) or (table.get("J[]") if v.name.startswith("J[") else None)


def _type_violation(v: Any, value: Any) -> str:
    if v.type in ("Integer", "Enumeration"):
        if isinstance(value, bool) or not float(value).is_integer():
            return f"is an Integer parameter: {value!r} is not a whole number"
    elif v.type == "Boolean":
        if not isinstance(value, bool):
            return f"is a Boolean parameter: give true or false, not {value!r}"
    elif isinstance(value, bool):
        return f"is a Real parameter: give a number, not {value!r}"
    return ""


def check_value(role: str, md: Any, name: str, value: Any, key: str, where: str) -> None:
    """One start value against the model description ``md`` of the ``role`` FMU."""
    settable = settable_names(md)
    v = next((x for x in md.modelVariables if x.name == name), None)
    if v is None or name not in settable:
        what = ("no such variable" if v is None
                else f"{name} is of causality {v.causality!r}, which takes no start value")
        raise ScenarioError(f"{where}: {key}: {role} FMU {md.modelName!r}: {what} "
                            f"({near_names(name, settable, 'settable name')})")
    reason = _type_violation(v, value)
    if not reason:
        n = n_loads(md)
        rng = _range(role, v, n)
        reason = rng.violation(float(value), n) if rng is not None else ""
        if reason:
            reason = f"{value!r} is out of range: {reason}"
    if reason:
        raise ScenarioError(f"{where}: {key}: {reason}")


def descriptions(scn: "Scenario", plant: str | Path | None = None,
                 controller: str | Path | None = None) -> dict[str, Any]:
    """The model descriptions of the scenario's FMUs (role -> description): ``plant``,
    ``controller``, else the scenario's own (:meth:`Scenario.on_fmus`), else dist/'s."""
    out = {"plant": model_description(plant or scn.plant_fmu or PLANT_FMU)}
    if scn.closed_loop:
        out["controller"] = model_description(controller or scn.controller_fmu or CONTROLLER_FMU)
    return out


def check_scenario(scn: "Scenario", mds: Mapping[str, Any]) -> None:
    """Check ``scn`` (and every point of its sweep, its record fitted to the FMUs' loads:
    :func:`fit_to_loads`) against the model descriptions ``mds`` (role -> description);
    raises :class:`ScenarioError`."""
    where = scn.where()
    for point in scn.sweep_points():
        s = scn.with_overrides(point)
        for role, values in (("plant", s.plant), ("controller", s.controller)):
            if values and role not in mds:
                raise ScenarioError(f"{where}: {role}: this scenario has no {role} FMU")
            for name, value in values.items():
                key = f"sweep {role}.{name}" if f"{role}.{name}" in point else f"{role}.{name}"
                check_value(role, mds[role], name, value, key, where)
    recorded = _check_signals(fit_to_loads(scn, mds), mds)
    for name in scn.own_tolerances:
        if name not in recorded:
            raise ScenarioError(f"{where}: tolerances.{name!r}: the scenario does not record "
                                f"this signal ({near_names(name, sorted(recorded), 'signal')})")


def _check_signals(scn: "Scenario", mds: Mapping[str, Any]) -> set[str]:
    """The recorded signals, checked to exist; the inputs checked to be plant inputs."""
    where = scn.where()
    plant_inputs = [v.name for v in mds["plant"].modelVariables if v.causality == "input"]
    for name in scn.inputs:
        if name not in plant_inputs:
            raise ScenarioError(f"{where}: inputs.{name}: the plant has no such input "
                                f"({near_names(name, plant_inputs, 'input')})")
    if scn.record is None:
        return {f"{role}.{v.name}" for role, md in mds.items() for v in md.modelVariables
                if v.causality == "output"}
    for name in scn.record:
        role, _, var = name.partition(".")
        if role not in mds:
            raise ScenarioError(f"{where}: record: {name!r}: this scenario has no {role} FMU")
        names = [v.name for v in mds[role].modelVariables]
        if var not in names:
            raise ScenarioError(f"{where}: record: {name!r}: the {role} FMU has no such "
                                f"variable ({near_names(var, names, 'variable')})")
    return set(scn.record)


def _fitted_indices(recorded: list[int], have: list[int]) -> list[int]:
    """The indices of a recorded family (``theta[1..3]``) on an FMU whose family has
    ``have``: every one if the scenario records 1..m, else those below its highest one
    that the FMU has, and the FMU's highest in place of its highest (first and last)."""
    top, n = max(recorded), have[-1]
    if sorted(recorded) == list(range(1, top + 1)):
        return list(have)
    return sorted({i for i in recorded if i < top and i in have} | {n})


def fit_to_loads(scn: "Scenario", mds: Mapping[str, Any]) -> "Scenario":
    """``scn`` with its recorded per-load signals (``plant.theta[3]``,
    ``controller.theta_hat[2]`` ...) fitted to the FMUs' number of loads (see
    :func:`_fitted_indices`): the packaged scenarios name the paper's three loads."""
    if scn.record is None:
        return scn
    families: dict[tuple[str, str], list[int]] = {}
    for name in scn.record:
        m = _INDEXED.fullmatch(name)
        if m:
            families.setdefault((m[1], m[2]), []).append(int(m[3]))
    fitted: dict[tuple[str, str], list[int]] = {}
    for (role, base), idx in families.items():
        pattern = re.compile(re.escape(base) + r"\[(\d+)\]")
        have = sorted(int(m[1]) for v in (mds[role].modelVariables if role in mds else ())
                      if (m := pattern.fullmatch(v.name)))
        if have:
            fitted[(role, base)] = _fitted_indices(idx, have)
    record: list[str] = []
    for name in scn.record:
        m = _INDEXED.fullmatch(name)
        key = (m[1], m[2]) if m else None
        if key not in fitted:
            record.append(name)
        elif not any(r.startswith(f"{key[0]}.{key[1]}[") for r in record):
            record += [f"{key[0]}.{key[1]}[{i}]" for i in fitted[key]]
    if tuple(record) == scn.record:
        return scn
    log.info("%s: recording %s for the FMUs' loads", scn.name, ", ".join(record))
    kept = tuple(t for t in scn.own_tolerances if t in record or not _INDEXED.fullmatch(t))
    return replace(scn, record=tuple(record), own_tolerances=kept)
