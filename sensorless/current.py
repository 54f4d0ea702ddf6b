"""The current loop as the controller sees it: identified from experiment 1, then run
beside the Kalman observer so that the measured current drives the chain model without
its sensor noise.

Why.  The measured current ``i_a`` (A) carries the current loop's lag, which the command
does not (an observer driven by the command lets a slow loop run away), but also the
current sensor's noise, which the observer takes for torque and the law feeds back.
:class:`CurrentLoopModel` gives the observer the current a first-order loop of the
identified bandwidth makes of the commands, plus the measured current's slow deviation
from it (what the model misses: a loop that is not first order), tracked over
``t_bias``: the lag is modelled, the noise averaged out (docs/design.md, section 3.4).

The plant's loop (``plant_models``) is first order, ``di/dt = w_c (i_ref - i)``, with the
command held over each step, so over one step ``i_end = a i_start + (1 - a) u`` with
``a = exp(-w_c h)``.  The observer takes the model's current at the sample for the step
just ended and the command for the coming step, not the exact mean over the step
(``u + (i_start - u)(1 - a)/(w_c h)``): the law is designed without the loop's lag, and
a model a little ahead of the plant's current suits it better (docs/design.md, section
3.4).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

from scipy.optimize import minimize_scalar

from flexdrive_common import fixed_math
from flexdrive_common.errors import ParameterError, require_non_negative

#: A fitted pole per step below this is an ideal loop (bandwidth above 4.6 / h: 4600 rad/s
#: at 1 kHz): between what sensor noise makes an ideal loop fit and a 3000 rad/s loop's
#: pole (docs/design.md, section 3.2).
POLE_IDEAL = 0.01
#: The slowest loop the fit looks for: a pole of 0.995 per step (5 rad/s at 1 kHz).
POLE_MAX = 0.995


@dataclass(frozen=True)
class CurrentLoopEstimate:
    """What the current-loop fit found (SI units).

    Attributes:
        bandwidth: the loop's bandwidth (rad/s); 0 for an ideal loop (within a step).
        noise: standard deviation of the measured current about the fitted loop's
            response (A): the current sensor's noise.
    """

    bandwidth: float
    noise: float


def pole(bandwidth: float, h: float) -> float:
    """The loop's pole per step of ``h`` s (0 for an ideal loop, ``bandwidth`` 0)."""
    return fixed_math.exp(-bandwidth * h) if bandwidth > 0.0 else 0.0


def _residuals(a: float, u: Sequence[float], i_a: Sequence[float]) -> float:
    """Sum of squares (A^2) of ``i_a[k+2]`` about the loop of pole ``a`` driven by ``u[k]``
    (the command computed at ``t_k`` acts over ``[t_{k+1}, t_{k+2}]``: the coupling's
    one-step delay), from the second measured current; a plain loop and a correctly
    rounded sum, so the fit has the same bits on every CPU."""
    i_end, r = float(i_a[1]), []
    b = 1.0 - a
    for k in range(len(i_a) - 2):
        i_end = a * i_end + b * u[k]
        d = i_a[k + 2] - i_end
        r.append(d * d)
    return math.fsum(r)


def fit_current_loop(i_ref: Sequence[float], i_a: Sequence[float], h: float) -> CurrentLoopEstimate:
    """The first-order loop that best explains the measured currents ``i_a[k]`` (A, at
    ``t_k``) from the commands ``i_ref[k]`` (A, computed at ``t_k``): the output
    error minimised over the pole (bounded Brent, scipy).  Experiment 1's velocity loop
    moves the command every step (it answers the count), which is what shows the lag."""
    n = min(len(i_ref), len(i_a))
    if n < 100:
        raise ParameterError("i_ref", n, "the current-loop fit needs at least 100 samples")
    u, y = [float(v) for v in i_ref[:n]], [float(v) for v in i_a[:n]]
    res = minimize_scalar(lambda a: _residuals(a, u, y), bounds=(0.0, POLE_MAX),
                          method="bounded", options={"xatol": 1e-5})
    a = float(res.x)
    noise = math.sqrt(_residuals(a, u, y) / (n - 2))
    # fixed_math.log: libm's log may round differently on another CPU (docs/design.md,
    # section 4)
    bandwidth = 0.0 if a < POLE_IDEAL else -fixed_math.log(a) / h
    return CurrentLoopEstimate(bandwidth=bandwidth, noise=noise)


class CurrentLoopModel:
    """The current at each sample from the commands, through the identified loop, plus
    the measured current's slow deviation from it (module docstring).

    Args:
        bandwidth: the loop's bandwidth (rad/s), 0 for an ideal loop.
        h: step (s).
        t_bias: time constant (s) over which the deviation is tracked; 0 tracks none.
            Long against the sensor's noise, so it keeps only what the model misses (a
            loop that is not first order).
    """

    def __init__(self, bandwidth: float, h: float, t_bias: float = 0.2) -> None:
        require_non_negative("current_bandwidth", bandwidth)
        require_non_negative("t_bias", t_bias)
        self.a = pole(bandwidth, h)
        self.g = min(1.0, h / t_bias) if t_bias > 0.0 else 0.0
        self.i_end = 0.0  # the model's current at the last sample (A), without the deviation
        self.bias = 0.0  # the measured current's deviation from it (A)
        self.u_prev = 0.0  # the command over the step just ended (A)

    def current(self, i_a: float) -> float:
        """Sample ``t_k`` with the current ``i_a`` measured there (A): the current at
        ``t_k`` (A), the model's plus the tracked deviation."""
        self.i_end = self.a * self.i_end + (1.0 - self.a) * self.u_prev
        self.bias += self.g * (i_a - self.i_end - self.bias)
        return self.i_end + self.bias

    def command(self, u: float) -> None:
        """The command (A) the plant applies over ``[t_k, t_{k+1}]``."""
        self.u_prev = u

    def get_state(self) -> dict[str, Any]:
        return {"i_end": self.i_end, "bias": self.bias, "u_prev": self.u_prev}

    def set_state(self, st: dict[str, Any]) -> None:
        self.i_end, self.bias, self.u_prev = float(st["i_end"]), float(st["bias"]), float(st["u_prev"])
