"""The control laws behind one protocol (paper Sec. 3.2, Eq. 21-22; Fig. 7, Fig. 10).

* law 0, :class:`~sensorless.damped_pid.DampedPid`: the product's law, a PID on the
  controlled load's estimate with active damping of every mode and feed-forward;
* law 1, :class:`PaperPid`: Eq. 22 exactly, ``u = kp e + ki int e dt + kd de/dt`` on
  ``e = theta_ref - theta_hat_i`` (A), the derivative filtered at ``g_lpf``, nothing
  added;
* :class:`ForcingTest`: Fig. 7's estimation test instead of control.

Every law takes the step's time ``t = k h`` (s), the selected observer's estimates and
the sample, returns the command (A) the plant applies one step later, and keeps its
reference (:mod:`sensorless.trajectories`) in its own state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from flexdrive_common import fixed_math
from flexdrive_common import fixed_linalg
from sensorless.config import (FF_SHARE, LAW_PAPER, TRAJ_MOVE, TRAJ_SEGMENTS, TRAJ_SINE,
                               ControllerConfig)
from sensorless.feedforward import ChainFeedForward
from sensorless.kalman import ChainEstimates
from sensorless.measurement import Sample
from sensorless.scales import DriveScales
from sensorless.model import IdentifiedModel
from sensorless.trajectories import (MultiMove, SineTrajectory, SmoothMove, Trajectory,
                                     smoothstep, smoothstep_peak_acceleration,
                                     trajectory_from_dict)


class ControlLaw(Protocol):
    """What the supervisor needs of a control law."""

    #: the controlled load's reference at the last step (rad)
    theta_ref_now: float
    #: the PID gains in use: (kp A/rad, ki A/(rad s), kd A s/rad)
    gains: tuple[float, float, float]

    def step(self, t: float, est: ChainEstimates, s: Sample) -> float: ...

    @property
    def t_rest(self) -> float:
        """When the reference comes to rest (s); ``inf`` for one that does not."""
        ...

    def known_torque(self) -> float: ...

    def get_state(self) -> dict[str, Any]: ...

    def set_state(self, state: dict[str, Any]) -> None: ...


def min_move_time(distance: float, model: IdentifiedModel, i_max: float, r: int) -> float:
    """Shortest duration (s) of a smoothstep move of ``distance`` (rad) of the last load
    whose feed-forward current (the chain's whole inverse dynamics, :class:`ChainFeedForward`,
    plus the Coulomb friction) stays within ``FF_SHARE * i_max``: a move that asks for more
    saturates the command, and a state feedback of a flexible chain is not stable under
    a saturated command (measured: with i_max = 0.1 A a 2 s move of 90 deg ran away).
    The rigid-body part alone grows like ``d/T^2`` but the flexible part like
    ``d/T^(2n+2)``: a short move of a few mrad asked for 7e5 A.  Bisection on ``T``
    from the rigid-body bound (the peak falls with ``T``)."""
    if distance == 0.0:
        return 0.0
    J_tot = model.J_m + float(sum(model.J))
    # N m; 1 % kept back for the peak between the grid's points
    budget = 0.99 * FF_SHARE * i_max * model.k_t - model.tau_coulomb
    if budget <= 0.0:
        return math.inf
    T_lo = math.sqrt(J_tot * abs(distance) * smoothstep_peak_acceleration(r) / budget)
    ff = ChainFeedForward(model)
    tau = np.linspace(0.0, 1.0, 1001)
    poly = smoothstep(r)
    P = []
    for _ in range(ff.n_derivs):
        P.append(poly(tau))
        poly = poly.deriv()
    P = np.array(P).T  # (grid, derivative order)
    q = ff.Mx[-1]  # torque per derivative of the last load's angle

    def peak(T: float) -> float:
        # a fixed-order product (P @ v is a BLAS one: T would depend on the CPU's kernel)
        # T^j by repeated products (numpy's power with an array exponent has SIMD variants
        # that round differently from one CPU to the next)
        Tj = [1.0]
        for _ in range(ff.n_derivs - 1):
            Tj.append(Tj[-1] * T)
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):  # T = 0 gives nan
            v = fixed_linalg.matmul(P, q / np.array(Tj))
        return abs(distance) * float(np.max(np.abs(v)))

    T_hi = T_lo
    while peak(T_hi) > budget:
        T_hi *= 2.0
    if T_hi == T_lo:
        return T_lo
    for _ in range(40):
        T_mid = 0.5 * (T_lo + T_hi)
        T_lo, T_hi = (T_lo, T_mid) if peak(T_mid) <= budget else (T_mid, T_hi)
    return T_hi


@dataclass(frozen=True)
class ControlStart:
    """Where control starts (the reference is built from it).

    Attributes:
        t_phase: time of the switch to control (s): the last sample of experiment 2, or 0.
        t_first: time of the first control sample (s).
        theta_hold: the motor's count angle at the switch (rad).
        theta_rigid: the rigid-body angle of the first estimate (rad): the inertia-weighted
            mean of every body's estimated angle.
    """

    t_phase: float
    t_first: float
    theta_hold: float
    theta_rigid: float


def make_reference(cfg: ControllerConfig, model: IdentifiedModel, start: ControlStart,
                   r: int) -> Trajectory:
    """The controlled load's reference: a move from the rigid-body angle at the first
    control sample to ``theta_ref`` (law 1: a step), or the Fig. 10 trajectories about
    the motor's angle at the switch."""
    c, i_max = cfg.control, cfg.drive.i_max
    a = c.theta_ref
    t0, theta_hold = start.t_phase, start.theta_hold
    if c.trajectory == TRAJ_MOVE:
        th0, t1 = start.theta_rigid, start.t_first
        if c.control_law == LAW_PAPER:
            return SmoothMove(th0, a, t1, 0.0, r)
        T = max(c.trajectory_time, min_move_time(a - th0, model, i_max, r))
        return SmoothMove(th0, a, t1, T, r)
    if c.trajectory == TRAJ_SEGMENTS:
        T = max(c.trajectory_time, 0.5, min_move_time(a, model, i_max, r))
        T2 = max(0.75 * T, min_move_time(0.5 * a, model, i_max, r))
        segments = [(t0, T, a), (t0 + T + 1.0, T2, -0.5 * a), (t0 + T + T2 + 2.0, T2, 0.5 * a)]
        return MultiMove(theta_hold, segments, r)
    assert c.trajectory == TRAJ_SINE
    return SineTrajectory(theta_hold, a, c.trajectory_freq, t0, c.trajectory_time, r)


class PaperPid:
    """Eq. 22 as printed: a PID on the estimated error of load ``controlled_mass``.

    ``e_k = theta_ref(t_k) - theta_hat_i``; ``int e dt`` by the rectangle rule (held
    while the command saturates and the error would wind it further: the actuator's
    limit is a fact, not an addition); ``de/dt`` the difference quotient through
    ``g_lpf/(s + g_lpf)`` discretised exactly (``d+ = a d + (1 - a) (e - e_prev)/h``,
    zero at the first sample).  Command ``kp e + ki int e + kd de/dt`` (A), limited
    to ``i_max``.  No feed-forward, no damping, no friction model.
    """

    def __init__(self, cfg: ControllerConfig, model: IdentifiedModel, start: ControlStart) -> None:
        c = cfg.control
        self.j = c.controlled_mass
        self.h, self.i_max = cfg.h, cfg.drive.i_max
        self.gains = (c.kp, c.ki, c.kd)
        self.a = fixed_math.exp(-cfg.measurement.g_lpf * self.h)
        self.traj = make_reference(cfg, model, start, 2 * model.n + 2)
        self.xi = 0.0
        self.d = 0.0
        self.e_prev: float | None = None
        self.theta_ref_now = float(self.traj.derivatives(start.t_first, 0)[0])

    def step(self, t: float, est: ChainEstimates, s: Sample) -> float:
        ref = float(self.traj.derivatives(t, 0)[0])
        self.theta_ref_now = ref
        e = ref - est.theta_list[self.j]
        if self.e_prev is not None:
            self.d = self.a * self.d + (1.0 - self.a) * (e - self.e_prev) / self.h
        self.e_prev = e
        kp, ki, kd = self.gains
        xi_new = self.xi + self.h * e
        u = kp * e + ki * xi_new + kd * self.d
        u_sat = min(max(u, -self.i_max), self.i_max)
        if u == u_sat or (u > self.i_max and e < 0) or (u < -self.i_max and e > 0):
            self.xi = xi_new
        return u_sat

    @property
    def t_rest(self) -> float:
        """When the reference comes to rest (s)."""
        return self.traj.t_end

    def known_torque(self) -> float:
        """Eq. 22 models no friction: the observer is told of none."""
        return 0.0

    def get_state(self) -> dict[str, Any]:
        return {"traj": self.traj.to_dict(), "xi": self.xi, "d": self.d, "e_prev": self.e_prev,
                "theta_ref_now": self.theta_ref_now}

    def set_state(self, st: dict[str, Any]) -> None:
        self.traj = trajectory_from_dict(st["traj"])
        self.xi, self.d = float(st["xi"]), float(st["d"])
        self.e_prev = None if st["e_prev"] is None else float(st["e_prev"])
        self.theta_ref_now = float(st["theta_ref_now"])


#: Lines of the Fig. 7 forcing (rad/s): through the rig's 16.8 and 30.2 rad/s modes,
#: below the band where the recursive chain's inverse blows noise up (~45 rad/s).
FORCING_LINES = tuple(4.0 + 2.0 * i for i in range(18))
#: The weak motor loop's bandwidth (rad/s) under the forcing, on the rig.
FORCING_WB = 2.0


class ForcingTest:
    """Fig. 7's forcing: a Schroeder-phased multi-sine current of peak about
    ``forcing_amplitude`` (A) on :data:`FORCING_LINES`, with a weak collocated motor
    loop (rigid-body bandwidth 2 rad/s) that keeps the drive near where it started."""

    gains = (0.0, 0.0, 0.0)
    t_rest = math.inf  # the forcing never rests

    def __init__(self, cfg: ControllerConfig, model: IdentifiedModel, start: ControlStart,
                 scales: DriveScales | None = None) -> None:
        self.amp, self.i_max = cfg.test.forcing_amplitude, cfg.drive.i_max
        self.model, self.t0, self.theta_hold = model, start.t_phase, start.theta_hold
        self.theta_ref_now = 0.0
        # the rig's lines and motor loop, carried by the control's time (its first mode)
        rate = (scales if scales is not None else DriveScales.of(cfg.drive)).factor(time=-1)
        self.wb = FORCING_WB * rate
        L = len(FORCING_LINES)  # Schroeder phases, once
        self._lines = [(w * rate, math.pi * i * (i - 1) / L)
                       for i, w in enumerate(FORCING_LINES, start=1)]

    def step(self, t: float, est: ChainEstimates, s: Sample) -> float:
        tau = t - self.t0
        x = sum(fixed_math.sin(w * tau - ph) for w, ph in self._lines)
        L = len(FORCING_LINES)
        J_tot = self.model.J_m + sum(self.model.J)
        wb = self.wb
        tau_pd = -J_tot * (wb * wb * (s.theta_m - self.theta_hold) + 1.4 * wb * s.omega_m)
        u = self.amp * x / math.sqrt(L) + tau_pd / self.model.k_t
        return min(max(u, -self.i_max), self.i_max)

    def known_torque(self) -> float:
        return 0.0

    def get_state(self) -> dict[str, Any]:
        return {}

    def set_state(self, st: dict[str, Any]) -> None:
        pass
