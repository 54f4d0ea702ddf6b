"""The fields of a scenario file, each read and checked (:mod:`harness.scenarios`).

Every function takes the value, its key and ``where`` (the file) and raises
:class:`ScenarioError` as ``<file>: <key>: <reason>``.
"""
from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Iterable

from harness import naming
from harness.comparison import Tolerance
from harness.errors import HarnessError, ScenarioError

if TYPE_CHECKING:
    from harness.kinds.base import Kind

_INPUT_KEYS = {"offset", "steps", "sines"}
_TOL_KEYS = {"abs", "rel", "time"}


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


def fail(where: str, key: str, reason: str) -> ScenarioError:
    return ScenarioError(f"{where}: {key}: {reason}")


def number(v: Any, key: str, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise fail(where, key, f"must be a finite number, got {v!r}")
    return float(v)


def integer(v: Any, key: str, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise fail(where, key, f"must be an integer, got {v!r}")
    return v


def string(v: Any, key: str, where: str, empty: bool = False) -> str:
    if not isinstance(v, str) or (not v and not empty):
        raise fail(where, key, f"must be a {'' if empty else 'non-empty '}string, got {v!r}")
    return v


def table(v: Any, key: str, where: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise fail(where, key, f"must be a table, got {v!r}")
    return v


def unknown(keys: Iterable[str], allowed: set[str], prefix: str, where: str) -> None:
    bad = [k for k in keys if k not in allowed]
    if bad:
        raise fail(where, f"{prefix}{bad[0]}", "unknown key (allowed: "
                   f"{', '.join(sorted(allowed)) or 'none'})")


def pairs(v: Any, key: str, where: str, width: int) -> tuple[tuple[float, ...], ...]:
    if not isinstance(v, list) or not all(isinstance(r, list) and len(r) == width for r in v):
        raise fail(where, key, f"must be a list of [{', '.join(['x'] * width)}] rows, got {v!r}")
    return tuple(tuple(number(x, key, where) for x in r) for r in v)


def input_signal(v: Any, key: str, where: str) -> InputSignal:
    t = table(v, key, where)
    unknown(t, _INPUT_KEYS, f"{key}.", where)
    steps = pairs(t.get("steps", []), f"{key}.steps", where, 2)
    if any(b[0] < a[0] for a, b in zip(steps, steps[1:])):
        raise fail(where, f"{key}.steps", "times must be non-decreasing")
    return InputSignal(number(t.get("offset", 0.0), f"{key}.offset", where), steps,
                       pairs(t.get("sines", []), f"{key}.sines", where, 3))


def start_values(v: Any, key: str, where: str) -> dict[str, Any]:
    """Start values by name: finite numbers or booleans (types and ranges against the
    FMU come later, :mod:`harness.scenario_check`)."""
    t = table(v, key, where)
    for name, val in t.items():
        if isinstance(val, bool):
            continue
        if not isinstance(val, (int, float)) or not math.isfinite(val):
            raise fail(where, f"{key}.{name}", f"must be a finite number or a boolean, got {val!r}")
    return dict(t)


def _tolerance(v: Any, key: str, where: str, base: Tolerance) -> Tolerance:
    t = table(v, key, where)
    unknown(t, _TOL_KEYS, f"{key}.", where)
    vals = {k: number(t[k], f"{key}.{k}", where) for k in t}
    try:
        return replace(base, **vals)
    except HarnessError as err:
        raise fail(where, key, str(err)) from err


@functools.lru_cache(maxsize=4)
def _profiles(path: str) -> dict[str, dict[str, Any]]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read the tolerance profiles: {err}") from err


def profile(name: Any, where: str) -> dict[str, Any]:
    """The tolerance profile ``name`` of :data:`harness.naming.PROFILES`."""
    profiles = _profiles(str(naming.PROFILES))
    if not isinstance(name, str) or name not in profiles:
        raise fail(where, "tolerances.profile", f"{name!r} is not a profile of "
                   f"{naming.PROFILES} ({', '.join(profiles)})")
    return table(profiles[name], f"profile {name}", str(naming.PROFILES))


def tolerances(v: Any, where: str, base: Tolerance
               ) -> tuple[Tolerance, dict[str, Tolerance], tuple[str, ...]]:
    """``(default, per-signal tolerances, names the file gives itself)`` of a
    ``[tolerances]`` table, its profile's entries under its own."""
    own = dict(table(v, "tolerances", where))
    merged: dict[str, Any] = {}
    if "profile" in own:
        merged = {k: dict(e) for k, e in profile(own.pop("profile"), where).items()}
    for k, e in own.items():
        merged[k] = {**merged.get(k, {}), **table(e, f"tolerances.{k}", where)} if k == "default" else e
    default = (_tolerance(merged.pop("default"), "tolerances.default", where, base)
               if "default" in merged else base)
    tols = {k: _tolerance(e, f"tolerances.{k!r}", where, default) for k, e in merged.items()}
    return default, tols, tuple(k for k in own if k != "default")


def targets(v: Any, where: str, kind: "Kind") -> dict[str, dict[str, Any]]:
    """Targets: a ``metric`` the kind computes, a numeric ``min`` and/or ``max``."""
    out = {}
    for name, t in table(v, "targets", where).items():
        key = f"targets.{name}"
        t = table(t, key, where)
        metric = string(t.get("metric"), f"{key}.metric", where)
        if not kind.knows(metric):
            raise fail(where, f"{key}.metric", f"{metric!r} is not a metric of kind {kind.name!r} "
                       f"(its metrics: {', '.join(kind.metrics)})")
        limits = [k for k in ("min", "max") if k in t]
        if not limits:
            raise fail(where, key, "needs a min and/or a max")
        for k in limits:
            number(t[k], f"{key}.{k}", where)
        out[name] = dict(t)
    return out
