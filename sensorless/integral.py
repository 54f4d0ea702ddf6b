"""Integral hold at rest: the law's integrator keeps its value once the drive has
arrived, and integrates again when the torque it holds changes (issue "real rigs",
item 3: a drive that holds still when it has arrived).

Why.  At rest, the integral of the controlled load's estimated error and the motor's
Coulomb friction make a stick-slip limit cycle: the estimate's slow error builds the
integral until the motor breaks away, it overshoots and sticks again.  The motor's
slow motion carries the whole chain with it (on the random rigs' misses at 2000 counts
the loads wandered 0.1 deg p-p at 0.5 Hz, all together).  The integral is not needed to
hold a constant torque: the observer's disturbance states carry it and the law cancels
them.  Of 600 random rigs (``benchmarks/random_rigs.py``, seeds 3, 11, 7) 552 ended still
with the integrator always on, 582 with it held from 2 s after arriving (a prototype on
seed 3: 194 of 200 held from 1 s, 196 from 2 s; 190-193 from 3 or 4 s).

What the integral does do at rest is correct the chain's deflection when the load
torque changes: the law's reference deflection is the identified static torque's (not
the observer's noisy live estimate, see :mod:`sensorless.damped_pid`), so after a
2.5 mN m load step a held integrator leaves load 3 3.2 deg off (the whole new
deflection).  So the hold lets go when the total disturbance torque the observer holds
(motor side plus load side, low-passed over ``tau``) moves by more than ``torque`` from
its value when the hold began, integrates for ``t_again`` and holds again.  The law
then also restarts its hunting detector from when the hold begins again
(:meth:`sensorless.dither.HuntDetector.restart`): the step's answer spans counts without
the motor hunting, and a dither started by it (it runs on once started) left the loads
0.014-0.02 deg p-p after a 2.5 mN m step instead of 0.004-0.005 deg.
"""
from __future__ import annotations

from typing import Any


class IntegralHold:
    """Whether the law's integrator integrates this step.

    Args:
        t_from: when the hold first begins (s): some time after the reference came to
            rest, once the arrival's transient is over.
        torque: change of the held disturbance torque (N m) that lets the hold go.
        tau: time constant (s) of the low-pass over that torque (the dither's 50 Hz
            ripple on it, +-0.38 mN m, is attenuated 60x at 0.2 s).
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
