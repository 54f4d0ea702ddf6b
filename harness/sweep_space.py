"""The points of a robustness sweep (``flexdrive sweep``): what ``--vary`` asks for.

``--vary NAME=LO:HI`` is a range sampled quasi-randomly (scipy's ``qmc``: a scrambled
Halton or Sobol sequence, seeded, so the same arguments give the same points and more
``--samples`` extend the same sequence); ``--vary NAME=a,b,c`` is a grid. The points are
the product of every grid's values (outer, in the order given) with the ``N`` samples of
the ranges (inner): index ``i = g * N + j`` for grid combination ``g`` and sample ``j``.
A range over an Integer parameter gives whole numbers, each of ``LO..HI`` equally likely.

Every point is checked against the FMUs' model descriptions
(:mod:`harness.scenario_check`: names, types, ranges) before anything runs; so are a
range's ends: a range reaching out of a parameter's range is refused even where no
sample falls outside.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Sequence

from harness.errors import ScenarioError
from harness.scenario_check import check_scenario, check_value, descriptions

if TYPE_CHECKING:
    from harness.scenarios import Scenario

SAMPLERS = ("halton", "sobol")


@dataclass(frozen=True)
class Vary:
    """One ``--vary``: a range ``lo..hi`` or a grid of ``values``."""

    name: str
    lo: float | None = None
    hi: float | None = None
    values: tuple[Any, ...] = ()

    @property
    def is_range(self) -> bool:
        return self.lo is not None

    def text(self) -> str:
        """As given on the command line (for the summary and errors)."""
        if self.is_range:
            return f"{self.name}={self.lo!r}:{self.hi!r}"
        return f"{self.name}={','.join(repr(v) for v in self.values)}"


def _number(text: str, item: str) -> float | int | bool:
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    try:
        return int(t)
    except ValueError:
        try:
            x = float(t)
        except ValueError:
            raise ScenarioError(f"--vary {item!r}: {t!r} is not a number") from None
    if not math.isfinite(x):
        raise ScenarioError(f"--vary {item!r}: {t!r} is not a finite number")
    return x


def parse_vary(items: Sequence[str]) -> list[Vary]:
    """``["plant.k=0.12:0.2", "controller.kp=1,2"]`` -> :class:`Vary` list; raises
    :class:`ScenarioError` for a malformed item, a name that is not ``plant.NAME``,
    ``controller.NAME`` or ``seed``, ``LO > HI``, or a name given twice."""
    out: list[Vary] = []
    for item in items:
        name, eq, spec = item.partition("=")
        name, spec = name.strip(), spec.strip()
        if not eq or not name or not spec:
            raise ScenarioError(f"--vary {item!r}: expected NAME=LO:HI or NAME=a,b,c")
        role, dot, var = name.partition(".")
        if not (name == "seed" or (dot and var and role in ("plant", "controller"))):
            raise ScenarioError(f"--vary {item!r}: unknown name {name!r} (use plant.NAME, "
                                "controller.NAME or seed)")
        if any(v.name == name for v in out):
            raise ScenarioError(f"--vary {item!r}: {name} is varied twice")
        if ":" in spec:
            lo_t, _, hi_t = spec.partition(":")
            lo, hi = _number(lo_t, item), _number(hi_t, item)
            if isinstance(lo, bool) or isinstance(hi, bool):
                raise ScenarioError(f"--vary {item!r}: a range takes numbers (booleans: "
                                    f"{name}=false,true)")
            if lo > hi:
                raise ScenarioError(f"--vary {item!r}: LO {lo!r} > HI {hi!r}")
            out.append(Vary(name, float(lo), float(hi)))
        else:
            out.append(Vary(name, values=tuple(_number(v, item) for v in spec.split(","))))
    if not out:
        raise ScenarioError("flexdrive sweep needs at least one --vary NAME=LO:HI or NAME=a,b,c")
    return out


def _is_integer(scn: "Scenario", mds: dict[str, Any], name: str) -> bool:
    if name == "seed":
        return True
    role, _, var = name.partition(".")
    v = next((x for x in mds[role].modelVariables if x.name == var), None) if role in mds else None
    return v is not None and v.type in ("Integer", "Enumeration")


def _check_vary(scn: "Scenario", mds: dict[str, Any], v: Vary) -> None:
    """The name exists and takes start values; a range's ends and a grid's values fit."""
    where = scn.where()
    if v.name == "seed":
        for x in ((v.lo, v.hi) if v.is_range else v.values):
            if isinstance(x, bool) or not float(x).is_integer() or x < 0:
                raise ScenarioError(f"{where}: --vary {v.text()}: a seed must be a whole "
                                    f"number >= 0, got {x!r}")
        return
    role, _, var = v.name.partition(".")
    if role not in mds:
        raise ScenarioError(f"{where}: --vary {v.text()}: this scenario has no {role} FMU")
    ends = (v.lo, v.hi) if v.is_range else v.values
    for x in ends:
        check_value(role, mds[role], var, x, f"--vary {v.text()}", where)


def sample_points(scn: "Scenario", varies: Sequence[Vary], samples: int, seed: int,
                  sampler: str = "halton") -> list[dict[str, Any]]:
    """Every point of the sweep in index order (see the module docstring), each as a
    ``--set`` dict; checks the scenario, the ``--vary`` items and every point first
    (:class:`ScenarioError`)."""
    from scipy.stats import qmc

    if scn.sweep:
        raise ScenarioError(f"{scn.where()}: the scenario has its own [sweep] "
                            f"({', '.join(scn.sweep)}); flexdrive sweep varies a scenario "
                            "without one (give its values with --vary NAME=a,b,c)")
    if sampler not in SAMPLERS:
        raise ScenarioError(f"--sampler {sampler!r}: use one of {', '.join(SAMPLERS)}")
    ranges = [v for v in varies if v.is_range]
    if ranges and samples < 1:
        raise ScenarioError(f"--samples {samples}: must be >= 1")
    mds = descriptions(scn)
    for v in varies:
        _check_vary(scn, mds, v)
    sample_rows: list[dict[str, Any]] = [{}]
    if ranges:
        cls = qmc.Halton if sampler == "halton" else qmc.Sobol
        engine = cls(d=len(ranges), scramble=True, seed=seed)
        # Sobol's balance warning (n not a power of 2) is about estimating integrals;
        # a map needs no balance.
        u = engine.random(samples) if sampler == "halton" else _sobol(engine, samples)
        sample_rows = []
        for row in u:
            point = {}
            for v, x in zip(ranges, row):
                if _is_integer(scn, mds, v.name):
                    lo, hi = int(math.ceil(v.lo)), int(math.floor(v.hi))
                    point[v.name] = min(hi, lo + int(x * (hi - lo + 1)))
                else:
                    point[v.name] = v.lo + float(x) * (v.hi - v.lo)
            sample_rows.append(point)
    grids = [v for v in varies if not v.is_range]
    points = [{**dict(zip((g.name for g in grids), combo)), **s}
              for combo in itertools.product(*(g.values for g in grids)) for s in sample_rows]
    # Every point through the scenario checks (names, types, ranges, as a [sweep] would).
    names = [v.name for v in varies]
    check_scenario(replace(scn, sweep={n: tuple(p[n] for p in points) for n in names}), mds)
    return points


def _sobol(engine: Any, n: int) -> Any:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return engine.random(n)


def point_key(index: int, point: dict[str, Any], names: Sequence[str]) -> tuple[str, ...]:
    """What identifies a point in the results file: its index and its values as written
    (``repr``, exact for floats)."""
    return (str(index), *(repr(point[n]) for n in names))
