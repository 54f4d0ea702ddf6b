"""References of the controlled load (Fig. 10): smooth moves, multi-segment moves, sines.

Each trajectory gives the LAST load's angle and its derivatives (the chain's flat
output, :mod:`sensorless.feedforward`), is plain data for the FMU state
(:meth:`to_dict`, :func:`trajectory_from_dict`) and knows when it ends (:attr:`t_end`,
``inf`` for a sine).  Polynomials: :func:`smoothstep` of degree ``2r+1`` with ``r``
vanishing derivatives at both ends, so the feed-forward (which needs derivative
``2n+2``) is continuous.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Protocol, Sequence

import numpy as np
from numpy.polynomial import Polynomial

from flexdrive_common import fixed_math, native
from flexdrive_common.errors import ParameterError, require_non_negative, require_positive


def smoothstep(r: int) -> Polynomial:
    """Polynomial s(tau) of degree 2r+1 on [0, 1]: s(0)=0, s(1)=1, derivatives 1..r zero
    at both ends."""
    coef = np.zeros(2 * r + 2)
    for j in range(r + 1):
        coef[r + 1 + j] = math.comb(r + j, j) * math.comb(2 * r + 1, r - j) * (-1) ** j
    return Polynomial(coef)


def smoothstep_peak_acceleration(r: int) -> float:
    """``max |s''(tau)|`` on [0, 1] (sets the shortest move under a current limit)."""
    s2 = smoothstep(r).deriv(2)
    return float(np.max(np.abs(s2(np.linspace(0.0, 1.0, 2001)))))


def _horner(coef: list[float], x: float) -> float:
    """``numpy.polynomial.polynomial.polyval`` for a scalar, in Python floats: the same
    operations in the same order (so the same bits), without numpy's per-call cost."""
    c0 = coef[-1]
    for c in reversed(coef[:-1]):
        c0 = c + c0 * x
    return c0


def _horner_rows(coefs: list[list[float]]) -> Callable[[float], list[float]]:
    """``f(x) -> [_horner(c, x) for c in coefs]``: in C where it runs (the same
    operations, :mod:`flexdrive_common.native`), else in Python."""
    if native.fastpath is not None:
        return native.fastpath.Horner([list(c) for c in coefs])
    rows = [list(c) for c in coefs]
    return lambda x: [_horner(c, x) for c in rows]


def _power(x: float, j: int) -> float:
    """``x ** j`` by repeated products (libm's pow, behind ``**``, differs between CPUs)."""
    p = 1.0
    for _ in range(j):
        p *= x
    return p


class Trajectory(Protocol):
    """Reference of the last load: derivatives 0..order at time t (rad, rad/s, ...)."""

    t_end: float

    def derivatives(self, t: float, order: int) -> np.ndarray: ...

    def derivatives_list(self, t: float, order: int) -> list[float]: ...

    def to_dict(self) -> dict[str, Any]: ...


class SmoothMove:
    """Rest-to-rest move from ``theta0`` to ``theta1`` (rad) over ``[t0, t0 + T]`` (s)
    along :func:`smoothstep` of smoothness ``r`` (T = 0: a step)."""

    def __init__(self, theta0: float, theta1: float, t0: float, T: float, r: int) -> None:
        require_non_negative("trajectory_time", T)
        self.theta0, self.theta1, self.t0, self.T, self.r = (
            float(theta0), float(theta1), float(t0), float(T), int(r))
        self._polys = [smoothstep(self.r)]
        self._coefs = [self._polys[0].coef.tolist()]
        self._Tpow = [1.0]  # T^j, as _power computes them
        self._eval: dict[int, Callable[[float], list[float]]] = {}  # order -> derivatives 0..order

    @property
    def t_end(self) -> float:
        return self.t0 + self.T

    def derivatives(self, t: float, order: int) -> np.ndarray:
        return np.array(self.derivatives_list(t, order))

    def derivatives_list(self, t: float, order: int) -> list[float]:
        """:meth:`derivatives` as Python floats (the per-step path)."""
        if self.T <= 0.0 or t >= self.t0 + self.T:
            return [self.theta1] + [0.0] * order
        if t <= self.t0:
            return [self.theta0] + [0.0] * order
        ev = self._eval.get(order)
        if ev is None:
            while len(self._polys) <= order:
                self._polys.append(self._polys[-1].deriv())
                self._coefs.append(self._polys[-1].coef.tolist())
                self._Tpow.append(_power(self.T, len(self._Tpow)))
            ev = self._eval[order] = _horner_rows(self._coefs[:order + 1])
        tau = (t - self.t0) / self.T
        d = self.theta1 - self.theta0
        Tpow = self._Tpow
        out = [d * v / Tpow[j] for j, v in enumerate(ev(tau))]
        out[0] += self.theta0
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"type": "move", "theta0": self.theta0, "theta1": self.theta1, "t0": self.t0,
                "T": self.T, "r": self.r}


class MultiMove:
    """Sum of :class:`SmoothMove` increments (multi-segment trajectory, Fig. 10a).

    ``segments``: (t_start, duration, increment) in s, s, rad."""

    def __init__(self, theta0: float, segments: Sequence[Sequence[float]], r: int) -> None:
        self.theta0, self.r = float(theta0), int(r)
        self.segments = [tuple(float(v) for v in s) for s in segments]
        self.moves = [SmoothMove(0.0, d, t0, T, r) for t0, T, d in self.segments]

    @property
    def t_end(self) -> float:
        return max((mv.t_end for mv in self.moves), default=-math.inf)

    def derivatives(self, t: float, order: int) -> np.ndarray:
        return np.array(self.derivatives_list(t, order))

    def derivatives_list(self, t: float, order: int) -> list[float]:
        """:meth:`derivatives` as Python floats (the per-step path)."""
        out = [0.0] * (order + 1)
        out[0] = self.theta0
        for mv in self.moves:
            out = [a + b for a, b in zip(out, mv.derivatives_list(t, order))]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"type": "segments", "theta0": self.theta0,
                "segments": [list(s) for s in self.segments], "r": self.r}


class SineTrajectory:
    """``theta0 + a sin(w (t - t0))`` faded in by a smoothstep envelope over ``ramp`` s
    (so that every derivative starts at zero)."""

    t_end = math.inf

    def __init__(self, theta0: float, a: float, w: float, t0: float, ramp: float, r: int) -> None:
        require_positive("ramp", ramp)
        self.theta0, self.a, self.w, self.t0, self.ramp, self.r = (
            float(theta0), float(a), float(w), float(t0), float(ramp), int(r))
        self.env = [smoothstep(r)]

    def derivatives(self, t: float, order: int) -> np.ndarray:
        return np.array(self.derivatives_list(t, order))

    def derivatives_list(self, t: float, order: int) -> list[float]:
        """:meth:`derivatives` as Python floats (the per-step path)."""
        out = [0.0] * (order + 1)
        out[0] = self.theta0
        if t <= self.t0:
            return out
        s = t - self.t0
        while len(self.env) <= order:
            self.env.append(self.env[-1].deriv())
        tau = min(s / self.ramp, 1.0)
        e = [_horner(self.env[j].coef.tolist(), tau) / _power(self.ramp, j) if (tau < 1.0 or j == 0)
             else 0.0 for j in range(order + 1)]
        if tau >= 1.0:
            e[0] = 1.0
        sn = [self.a * _power(self.w, j) * fixed_math.sin(self.w * s + j * math.pi / 2)
              for j in range(order + 1)]
        for j in range(order + 1):
            out[j] += sum(math.comb(j, i) * e[i] * sn[j - i] for i in range(j + 1))
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"type": "sine", "theta0": self.theta0, "a": self.a, "w": self.w, "t0": self.t0,
                "ramp": self.ramp, "r": self.r}


def trajectory_from_dict(d: dict[str, Any]) -> Trajectory:
    """Inverse of the trajectories' ``to_dict``."""
    kw = {k: v for k, v in d.items() if k != "type"}
    kinds = {"move": SmoothMove, "segments": MultiMove, "sine": SineTrajectory}
    if d.get("type") not in kinds:
        raise ParameterError("trajectory", d.get("type"), "unknown trajectory type in the state")
    return kinds[d["type"]](**kw)
