"""Measurement: the motor's count angle and the reflected torque, once per step
(paper Sec. 2.2, Eq. 7-8).

:class:`Measurement` turns the two inputs of a step (``i_a`` in A, ``omega_m`` in rad/s)
into a :class:`Sample` that every later block reads: the exact count angle
``theta_m = sum omega_m h`` and the disturbance observer's ``tau_ref_hat``.

The disturbance observer of Ohnishi et al. (1996),
``d_hat = g/(s+g) (k_t i_a + J_m g omega_m) - J_m g omega_m = g/(s+g) (k_t i_a - J_m s omega_m)``,
never differentiates velocity.  Run with the identified ``k_t`` and ``J_m`` and with the
identified friction removed inside the filter, it is Eq. (8): the reflected torque.
The filter is discretised exactly for an input held over the step
(``y+ = a y + (1-a) u``, ``a = exp(-g h)``).  ``tau_ref_hat`` lags the true reflected
torque by that filter: :class:`FirstOrderLag` gives the same lag to whatever is
compared with it (docs/design.md, section 3.1).
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

from flexdrive_common import fixed_math
from flexdrive_common.errors import InputError, require_positive


def coulomb_viscous(tau_coulomb: float, b_visc: float, omega: float) -> float:
    """Friction torque (N m) ``tau_coulomb sign(omega) + b_visc omega`` at ``omega``
    (rad/s); 0 at rest (the one friction model the observer and the controller use)."""
    s = 1.0 if omega > 0.0 else (-1.0 if omega < 0.0 else 0.0)
    return tau_coulomb * s + b_visc * omega


class FirstOrderLag:
    """``g/(s+g)`` discretised exactly with the input held over each step."""

    def __init__(self, g: float, h: float, y0: float = 0.0) -> None:
        require_positive("g", g)
        require_positive("h", h)
        self.a = fixed_math.exp(-g * h)  # libm's exp differs between CPUs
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
        J_m: rotor inertia used (kg m^2).
        k_t: torque constant used (N m/A).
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
        to remove (N m)."""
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
    count angle (summing instantaneous velocities would be off by h omega/2:
    docs/design.md, section 2.4).
    Neumaier summation keeps the float sum exact to rounding over long runs.
    """

    def __init__(self, theta0: float = 0.0) -> None:
        self.theta = float(theta0)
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


class CountSpan:
    """The range of the count angle (rad) over a window of samples: :meth:`add` each
    sample, :meth:`close` at the window's end (the fail-safe's "not still" check and the
    dither's hunting detector both judge a motor by it)."""

    __slots__ = ("lo", "hi")

    def __init__(self) -> None:
        self.lo = self.hi = math.nan

    def add(self, theta: float) -> None:
        if not self.lo == self.lo:  # the window's first sample
            self.lo = self.hi = theta
        elif theta < self.lo:
            self.lo = theta
        elif theta > self.hi:
            self.hi = theta

    def close(self) -> float:
        """The window's span (rad); the next :meth:`add` starts a new window."""
        span = self.hi - self.lo
        self.lo = self.hi = math.nan
        return span

    def get_state(self) -> dict[str, Any]:
        return {"lo": self.lo, "hi": self.hi}

    def set_state(self, st: dict[str, Any]) -> None:
        self.lo, self.hi = float(st["lo"]), float(st["hi"])


class Sample(NamedTuple):
    """One step's measurements as every block reads them (SI units); a named tuple,
    immutable and cheap to make once per step.

    Attributes:
        k: step counter; the sample is taken at ``t = k h``.
        t: time of the sample (s).
        i_a: measured current (A), held over the step just ended.
        omega_m: count-difference velocity over the step just ended (rad/s).
        theta_m: exact count angle (rad).
        tau_ref_hat: reflected torque (N m) of the disturbance observer; 0 while no
            actuator model is set.
    """

    k: int
    t: float
    i_a: float
    omega_m: float
    theta_m: float
    tau_ref_hat: float


class Measurement:
    """Count angle and disturbance observer, run once per step for every block.

    The observer's actuator model (``J_m``, ``k_t``, Coulomb and viscous friction)
    changes with what is known: nothing during experiment 1, experiment 1's result
    during experiment 2, the identified model in control; :meth:`set_actuator` starts a
    fresh filter (the motor is at rest at each of these switches).  The model is part
    of the state, so a restore needs nothing else.
    """

    def __init__(self, g_dist: float, h: float) -> None:
        require_positive("g_dist", g_dist)
        require_positive("h", h)
        self.g_dist, self.h = float(g_dist), float(h)
        self.angle = CountAngle()
        self.dob: ReflectedTorqueObserver | None = None
        self.actuator: tuple[float, float, float, float] | None = None
        self.k = 0

    def set_actuator(self, J_m: float, k_t: float, tau_coulomb: float, b_visc: float) -> None:
        """Use ``J_m`` (kg m^2), ``k_t`` (N m/A) and the friction ``tau_coulomb`` (N m),
        ``b_visc`` (N m s/rad), removed inside the filter, from now on."""
        self.dob = ReflectedTorqueObserver(J_m, k_t, self.g_dist, self.h)
        self.actuator = (float(J_m), float(k_t), float(tau_coulomb), float(b_visc))

    def friction(self, omega: float) -> float:
        """The friction torque (N m) the observer removes at ``omega`` (rad/s); 0 at rest."""
        if self.actuator is None:
            return 0.0
        _, _, tau_c, b = self.actuator
        return coulomb_viscous(tau_c, b, omega)

    def step(self, i_a: float, omega_m: float) -> Sample:
        """The sample at ``t = k h`` from the step's inputs; refuses non-finite ones."""
        if not (math.isfinite(i_a) and math.isfinite(omega_m)):
            raise InputError(*(("i_a", i_a) if not math.isfinite(i_a) else ("omega_m", omega_m)))
        i_a, omega_m = float(i_a), float(omega_m)
        theta = self.angle.step(omega_m, self.h)
        tau = self.dob.step(i_a, omega_m, self.friction(omega_m)) if self.dob is not None else 0.0
        s = Sample(self.k, self.k * self.h, i_a, omega_m, theta, tau)
        self.k += 1
        return s

    def get_state(self) -> dict[str, Any]:
        return {"k": self.k, "angle": self.angle.get_state(), "actuator": self.actuator,
                "dob": self.dob.get_state() if self.dob else None}

    def set_state(self, state: dict[str, Any]) -> None:
        self.k = int(state["k"])
        self.angle.set_state(state["angle"])
        if state["actuator"] is None:
            self.dob, self.actuator = None, None
        else:
            self.set_actuator(*state["actuator"])
            self.dob.set_state(state["dob"])
