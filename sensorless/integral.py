"""Integral hold at rest: the law's integrator keeps its value once the drive has
arrived, and integrates again when the torque it holds changes.

Why.  At rest, the integral of the controlled load's estimated error and the motor's
Coulomb friction make a stick-slip limit cycle: the estimate's slow error builds the
integral until the motor breaks away, it overshoots and sticks again, and the whole
chain moves with it.  A constant torque does not need the integral: the observer's
disturbance states carry it and the law cancels them.

What the integral does do at rest is correct the chain's deflection when the load
torque changes (the law's reference deflection is the identified static torque's, not
the observer's noisy live estimate, :mod:`sensorless.damped_pid`).  So the hold lets go
when the total disturbance torque the observer holds (motor side plus load side,
low-passed over ``tau``) moves by more than ``torque`` from its value when the hold
began, integrates for ``t_again`` and holds again.  The law then restarts its hunting
detector from when the hold begins again (:meth:`sensorless.dither.HuntDetector.restart`):
the step's answer spans counts without the motor hunting.  Evidence: docs/design.md,
section 3.8.
"""
from __future__ import annotations

from typing import Any


class IntegralHold:
    """Whether the law's integrator integrates this step.

    Args:
        t_from: when the hold first begins (s): some time after the reference came to
            rest, once the arrival's transient is over.
        torque: change of the held disturbance torque (N m) that lets the hold go.
        tau: time constant (s) of the low-pass over that torque: long against the
            dither's period, whose ripple it carries (0.2 s attenuates 50 Hz 60x).
        t_again: how long (s) the integrator runs after a change before it holds again.
        h: sample time (s).
    """

    def __init__(self, t_from: float, torque: float, tau: float, t_again: float, h: float) -> None:
        self.t_hold = float(t_from)
        self.torque, self.t_again = float(torque), float(t_again)
        self.alpha = h / tau
        self.d_lp: float | None = None  # the low-passed torque (N m)
        self.d_ref: float | None = None  # its value when the hold began (N m)
        self.released = False  # let go at the last sample

    def integrate(self, t: float, d_total: float) -> bool:
        """One sample at rest (time ``t``, the observer's total disturbance torque in
        N m); False while the integrator holds."""
        d = self.d_lp = d_total if self.d_lp is None else self.d_lp + self.alpha * (d_total - self.d_lp)
        self.released = False
        if t < self.t_hold:
            return True
        if self.d_ref is None:
            self.d_ref = d
        elif abs(d - self.d_ref) > self.torque:
            self.t_hold, self.d_ref, self.released = t + self.t_again, None, True
            return True
        return False

    @property
    def holding(self) -> bool:
        """True while the integrator holds."""
        return self.d_ref is not None

    def get_state(self) -> dict[str, Any]:
        return {"t_hold": self.t_hold, "d_lp": self.d_lp, "d_ref": self.d_ref}

    def set_state(self, st: dict[str, Any]) -> None:
        self.t_hold = float(st["t_hold"])
        self.d_lp = None if st["d_lp"] is None else float(st["d_lp"])
        self.d_ref = None if st["d_ref"] is None else float(st["d_ref"])
