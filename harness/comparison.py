"""Compare a trace with a reference trace inside per-signal tolerance tubes.

The tube is built around the *reference*, in the manner of Modelica's csv-compare:

- the reference is the piecewise-linear curve through its points ``(t_i, r_i)``;
- each point gets the vertical half-height ``dy_i = max(abs, rel * |r_i|)`` (the
  ``numpy.isclose`` rule: ``rel`` relative to the local value, ``abs`` the floor that
  carries zero crossings and small signals; *not* relative to the range, so a large
  range elsewhere does not loosen the tolerance here);
- the upper boundary at time ``t`` is the maximum of the upper band ``r + dy`` over
  the time window ``[t - time, t + time]`` (the band widened by the time tolerance on
  both sides), the lower boundary the minimum of ``r - dy`` over the same window. As
  the band is piecewise linear, that extreme is attained at a reference point inside
  the window or at one of the window's ends, which is how it is computed (exactly).

Every point ``(t_j, y_j)`` of the tested signal must lie in ``[lower(t_j), upper(t_j)]``;
its *excess* is how far it lies outside (signal units). A signal fails if any point
has a positive excess, if it has a non-finite value, if it is missing in the tested
trace, or if the tested trace does not cover the reference's time span (within the
time tolerance). Signals the reference lacks are listed (``extra``) but not judged.

Traces are bit-identical on any CPU for the same scenario, seed and package versions
(``harness.recording`` writes the versions in each file's first line); a comparison
between files made under different versions of numpy, scipy, fmpy or PythonFMU says so
in the first line of its summary (:attr:`ComparisonResult.versions_note`): their last
bits may differ, and a closed loop with an encoder amplifies them.

``fmpy.util.validate_signal`` is not used: its default band is 10 % of the range, which
lets regressions through.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from harness.errors import HarnessError


@dataclass(frozen=True)
class Tolerance:
    """Tube of one signal: ``abs`` (signal units), ``rel`` (fraction of ``|r_i|``),
    ``time`` (s, half-width of the time window)."""

    abs: float = 0.0
    rel: float = 1e-3
    time: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("abs", "rel", "time"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise HarnessError(f"tolerance {name} must be finite and >= 0, got {v!r}")


@dataclass
class SignalResult:
    """Verdict on one signal.

    Attributes:
        passed: every point inside the tube.
        reason: why it failed ("" when it passed).
        first_time: first time a point leaves the tube (None if none does).
        max_excess: largest distance outside the tube (0 when inside; inf for NaN).
        max_time, max_value, max_lower, max_upper: where that is, the tested value and
            the tube's bounds there.
        n_outside: number of points outside, of ``n_points``.
    """

    name: str
    passed: bool
    tolerance: Tolerance
    reason: str = ""
    first_time: float | None = None
    max_excess: float = 0.0
    max_time: float | None = None
    max_value: float | None = None
    max_lower: float | None = None
    max_upper: float | None = None
    n_outside: int = 0
    n_points: int = 0

    def describe(self) -> str:
        """One line for a person."""
        if self.passed:
            return f"{self.name}: inside its tube ({self.n_points} points)"
        if self.max_time is None:
            return f"{self.name}: FAIL: {self.reason}"
        return (f"{self.name}: FAIL: {self.reason}: first at t = {self.first_time:.6g} s; "
                f"{self.n_outside} of {self.n_points} points outside; max excess "
                f"{self.max_excess:.3g} at t = {self.max_time:.6g} s (value {self.max_value:.9g}, "
                f"tube [{self.max_lower:.9g}, {self.max_upper:.9g}])")


@dataclass
class ComparisonResult:
    """Verdict on every signal of the reference."""

    signals: dict[str, SignalResult]
    extra: list[str] = field(default_factory=list)
    #: why a compared file is partial ("" if both are complete): the comparison fails.
    partial: str = ""
    #: the package versions that differ between the two files ("" if none, or unknown)
    versions_note: str = ""

    @property
    def passed(self) -> bool:
        return not self.partial and all(s.passed for s in self.signals.values())

    @property
    def failures(self) -> list[SignalResult]:
        return [s for s in self.signals.values() if not s.passed]

    def summary(self) -> str:
        """Multi-line report: a headline, then one line per failing signal."""
        n, bad = len(self.signals), self.failures
        head = (f"{n - len(bad)} of {n} signals inside their tubes"
                + (f"; {len(bad)} fail" if bad else ""))
        lines = [head] + [s.describe() for s in bad]
        return "\n".join(([self.versions_note] if self.versions_note else [])
                         + ([f"FAIL: {self.partial}"] if self.partial else []) + lines)


def _sparse_table(values: np.ndarray, op: np.ufunc) -> list[np.ndarray]:
    levels = [values]
    width = 1
    while 2 * width <= len(values):
        prev = levels[-1]
        levels.append(op(prev[:-width], prev[width:]))
        width *= 2
    return levels


def _range_extreme(table: list[np.ndarray], op: np.ufunc, lo: np.ndarray, hi: np.ndarray,
                   empty: float) -> np.ndarray:
    """``op``-reduce of ``values[lo:hi]`` for every pair (``empty`` where lo >= hi)."""
    out = np.full(lo.shape, empty, dtype=float)
    length = hi - lo
    ok = length > 0
    if not ok.any():
        return out
    level = np.zeros(lo.shape, dtype=int)
    level[ok] = np.floor(np.log2(length[ok])).astype(int)
    for k in np.unique(level[ok]):
        m = ok & (level == k)
        t = table[k]
        out[m] = op(t[lo[m]], t[hi[m] - (1 << int(k))])
    return out


def tube(t_ref: np.ndarray, y_ref: np.ndarray, tol: Tolerance,
         t_at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of the reference's tube at the times ``t_at``."""
    tr = np.asarray(t_ref, dtype=float)
    yr = np.asarray(y_ref, dtype=float)
    t = np.asarray(t_at, dtype=float)
    dy = np.maximum(tol.abs, tol.rel * np.abs(yr))
    up, low = yr + dy, yr - dy
    a, b = t - tol.time, t + tol.time
    upper = np.maximum(np.interp(a, tr, up), np.interp(b, tr, up))
    lower = np.minimum(np.interp(a, tr, low), np.interp(b, tr, low))
    lo = np.searchsorted(tr, a, side="left")
    hi = np.searchsorted(tr, b, side="right")
    upper = np.maximum(upper, _range_extreme(_sparse_table(up, np.maximum), np.maximum,
                                             lo, hi, -np.inf))
    lower = np.minimum(lower, _range_extreme(_sparse_table(low, np.minimum), np.minimum,
                                             lo, hi, np.inf))
    return lower, upper


def compare_signal(name: str, t_test: np.ndarray, y_test: np.ndarray, t_ref: np.ndarray,
                   y_ref: np.ndarray, tol: Tolerance) -> SignalResult:
    """Judge one signal against its reference's tube."""
    tt, yt = np.asarray(t_test, dtype=float), np.asarray(y_test, dtype=float)
    tr, yr = np.asarray(t_ref, dtype=float), np.asarray(y_ref, dtype=float)
    res = SignalResult(name, True, tol, n_points=len(tt))
    if len(tr) == 0:
        res.passed, res.reason = False, "the reference has no points"
        return res
    if not np.all(np.isfinite(yr)):
        res.passed, res.reason = False, "the reference has non-finite values"
        return res
    if len(tt) == 0:
        res.passed, res.reason = False, "the tested trace has no points"
        return res
    slack = tol.time + 1e-9 * max(1.0, abs(tr[-1]))
    if tt[0] > tr[0] + slack or tt[-1] < tr[-1] - slack:
        res.passed = False
        res.reason = (f"the tested trace covers [{tt[0]:.6g}, {tt[-1]:.6g}] s, the reference "
                      f"[{tr[0]:.6g}, {tr[-1]:.6g}] s")
    lower, upper = tube(tr, yr, tol, tt)
    excess = np.maximum(np.maximum(yt - upper, lower - yt), 0.0)
    excess[~np.isfinite(yt)] = np.inf
    outside_span = (tt < tr[0] - slack) | (tt > tr[-1] + slack)
    excess[outside_span] = np.inf
    bad = excess > 0
    if bad.any():
        i_first = int(np.argmax(bad))
        i_max = int(np.argmax(excess))
        res.passed = False
        if not res.reason:
            res.reason = ("non-finite or outside the reference's time span"
                          if not np.isfinite(excess[i_max]) else "leaves its tube")
        res.first_time = float(tt[i_first])
        res.max_excess = float(excess[i_max])
        res.max_time = float(tt[i_max])
        res.max_value = float(yt[i_max])
        res.max_lower, res.max_upper = float(lower[i_max]), float(upper[i_max])
        res.n_outside = int(bad.sum())
    return res


def tolerance_for(name: str, tolerances: Mapping[str, Tolerance] | None,
                  default: Tolerance) -> Tolerance:
    """The signal's own tolerance, else ``default``."""
    return (tolerances or {}).get(name, default)


def compare_traces(test: Mapping[str, np.ndarray], reference: Mapping[str, np.ndarray],
                   tolerances: Mapping[str, Tolerance] | None = None,
                   default: Tolerance = Tolerance(),
                   signals: Sequence[str] | None = None) -> ComparisonResult:
    """Compare every signal of ``reference`` (or only ``signals``) with ``test``.

    Both are ``{name: array}`` with a ``time`` column (as :func:`harness.recording.read_trace`
    returns). Missing signals fail."""
    for which, tr in (("tested", test), ("reference", reference)):
        if "time" not in tr:
            raise HarnessError(f"the {which} trace has no 'time' column")
        t = np.asarray(tr["time"], dtype=float)
        if len(t) > 1 and np.any(np.diff(t) < 0):
            raise HarnessError(f"the {which} trace's time is not non-decreasing")
    names = list(signals) if signals is not None else [n for n in reference if n != "time"]
    out: dict[str, SignalResult] = {}
    for name in names:
        tol = tolerance_for(name, tolerances, default)
        if name not in reference:
            out[name] = SignalResult(name, False, tol, reason="missing in the reference")
        elif name not in test:
            out[name] = SignalResult(name, False, tol, reason="missing in the tested trace")
        else:
            out[name] = compare_signal(name, test["time"], test[name], reference["time"],
                                       reference[name], tol)
    extra = [n for n in test if n != "time" and n not in reference]
    return ComparisonResult(out, extra)


def compare_files(test: str | Path, reference: str | Path,
                  tolerances: Mapping[str, Tolerance] | None = None,
                  default: Tolerance = Tolerance(),
                  signals: Sequence[str] | None = None) -> ComparisonResult:
    """:func:`compare_traces` on two CSV files; a partial file (a run that did not
    complete, :mod:`harness.recording`) fails the comparison, which says why."""
    from harness.recording import read_trace_info, read_trace_versions

    (tt, t_partial), (rt, r_partial) = read_trace_info(test), read_trace_info(reference)
    res = compare_traces(tt, rt, tolerances, default, signals)
    res.partial = "; ".join(f"{path} is a {why}" for path, why in ((test, t_partial),
                                                                   (reference, r_partial)) if why)
    res.versions_note = versions_note(read_trace_versions(test), read_trace_versions(reference))
    return res


def versions_note(test: Mapping[str, str], reference: Mapping[str, str]) -> str:
    """One line naming the packages whose versions differ between a tested trace and
    its reference ("" if they agree, or if either file records none: older files)."""
    if not reference or not test:
        return ""
    diff = [f"{name} {reference[name]} -> {test.get(name, 'unknown')}" for name in reference
            if test.get(name) != reference[name]]
    if not diff:
        return ""
    return ("NOTE: made under other package versions than the reference (" + ", ".join(diff)
            + "): traces are bit-identical only for the same versions")
