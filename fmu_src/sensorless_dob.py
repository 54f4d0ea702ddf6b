"""Reflected-torque estimation (paper Sec. 2.2, Eq. 7-8) without differentiating velocity.

The disturbance observer of Ohnishi et al. (1996):
``d_hat = g/(s+g) (k_t i_a + J_m g omega_m) - J_m g omega_m``, which equals
``g/(s+g) (k_t i_a - J_m s omega_m)``.  Run with the identified ``k_t`` and ``J_m`` and
with the identified friction subtracted inside the filter, it is Eq. (8): the reflected
torque decoupled from friction and from the actuator's parameter errors.

The filter is discretised exactly for an input held over the step
(``y+ = a y + (1-a) u``, ``a = exp(-g h)``).  ``tau_ref_hat`` lags the true reflected
torque by that filter: :class:`FirstOrderLag` gives the same lag to whatever is compared
with it (NOTES.md).
"""
from __future__ import annotations

import math
from typing import Any

from flexdrive_common.errors import require_positive


class FirstOrderLag:
    """``g/(s+g)`` discretised exactly with the input held over each step."""

    def __init__(self, g: float, h: float, y0: float = 0.0) -> None:
        require_positive("g", g)
        require_positive("h", h)
        self.a = math.exp(-g * h)
        self.y = float(y0)

    def step(self, u: float) -> float:
        """Advance one step with input ``u``; return the new output."""
        self.y = self.a * self.y + (1.0 - self.a) * u
        return self.y

    def get_state(self) -> dict[str, Any]:
        return {"y": self.y}

    def set_state(self, state: dict[str, Any]) -> None:
        self.y = float(state["y"])


class ReflectedTorqueObserver:
    """Estimate of the reflected torque ``tau_ref`` (N m) from ``i_a`` and ``omega_m``.

    Args:
        J_m: rotor inertia used (kg m^2): nominal, or identified.
        k_t: torque constant used (N m/A): nominal, or identified.
        g: cut-off ``g_dist`` (rad/s).
        h: sample time (s).
    """

    def __init__(self, J_m: float, k_t: float, g: float, h: float) -> None:
        require_positive("J_m", J_m)
        require_positive("k_t", k_t)
        self.J_m, self.k_t, self.g = J_m, k_t, g
        self.lag = FirstOrderLag(g, h)
        self.tau_hat = 0.0

    def step(self, i_a: float, omega_m: float, tau_friction: float = 0.0) -> float:
        """One sample: measured current (A), velocity (rad/s) and the friction torque
        to remove (N m, e.g. the identified Coulomb + viscous at this speed)."""
        u = self.k_t * i_a - tau_friction + self.J_m * self.g * omega_m
        self.tau_hat = self.lag.step(u) - self.J_m * self.g * omega_m
        return self.tau_hat

    def get_state(self) -> dict[str, Any]:
        return {"lag": self.lag.get_state(), "tau_hat": self.tau_hat}

    def set_state(self, state: dict[str, Any]) -> None:
        self.lag.set_state(state["lag"])
        self.tau_hat = float(state["tau_hat"])


class CountAngle:
    """Motor angle (rad) from the count-difference velocity: ``theta_m = sum omega_m h``.

    With an encoder, ``omega_m h`` is a whole number of counts, so the sum is the exact
    count angle (NOTES.md: summing instantaneous velocities would be off by h omega/2).
    Neumaier summation keeps the float sum exact to rounding over long runs.
    """

    def __init__(self) -> None:
        self.theta = 0.0
        self._c = 0.0

    def step(self, omega_m: float, h: float) -> float:
        """Add one step of ``omega_m`` (rad/s) over ``h`` (s); return the angle (rad)."""
        d = omega_m * h
        t = self.theta + d
        if abs(self.theta) >= abs(d):
            self._c += (self.theta - t) + d
        else:
            self._c += (d - t) + self.theta
        self.theta = t
        return self.theta + self._c

    @property
    def value(self) -> float:
        """The current angle (rad)."""
        return self.theta + self._c

    def get_state(self) -> dict[str, Any]:
        return {"theta": self.theta, "c": self._c}

    def set_state(self, state: dict[str, Any]) -> None:
        self.theta, self._c = float(state["theta"]), float(state["c"])
