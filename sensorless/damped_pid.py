"""The product's control law (law 0): an estimation-based PID with active damping of every
mode, model-based feed-forward and friction compensation (Sec. 3.2, Eq. 21-22, Fig. 10).

Why (docs/design.md, sections 2.6 and 3.5): the loads are non-collocated and their
modes have zeta ~ 5e-4, so a PID on ``theta_hat_i`` alone rings.  The command is a
discrete state feedback on the observer's predicted state ``z = [x_{k+1}, xi, v_prev]``
(``xi`` the integral of the controlled load's error), designed by
:meth:`DampedPid._design`:

* **gains given** (any of ``kp``, ``ki``, ``kd`` non-zero): the PID part is exactly
  ``kp e + ki int e + kd de/dt`` on the controlled load's estimated error (A/rad,
  A/(rad s), A s/rad; ``de/dt`` is the observer's velocity error, nothing is
  differentiated), and the damping feedback is the LQR for the loop with that PID
  already closed, weighing only the energy of the flexible motion (spring energy and
  the kinetic energy relative to the centre of inertia): it damps the modes and leaves
  the rigid-body response to the PID.
* **all three 0**: the product's tuning, one LQR that weighs the chain's energy, the
  controlled load's angle error and its integral; the gains in use
  (:attr:`DampedPid.gains`) are then its gains on the controlled load's angle, its
  integral and its velocity.

Both weigh the change of the feedback command per step (``r_du``), which rolls the
compensator off against the count noise.

Reference: :func:`sensorless.laws.make_reference`; the identified chain's inverse
dynamics (:class:`~sensorless.feedforward.ChainFeedForward`) give every body's
reference state and the feed-forward torque.  Friction: the identified Coulomb and
viscous friction is fed forward with the sign of the motor's reference velocity while
the reference moves (tanh over ``friction_eps``), and once arrived in the direction the
feedback asks for (``demand_eps``: a stuck motor has no velocity sign, and a quantised
observer's velocity sign makes the loop hunt), and with the dither running in the
direction of the dither's own motor velocity (``dither_friction``); the observer is
told the same torque.  With that, the loop needs no hold of the command at the end
(one would leave the loads' vibration ringing with the motor stuck in its friction).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from flexdrive_common import fixed_math
from flexdrive_common import fixed_linalg
from flexdrive_common.chain import chain_matrices
from flexdrive_common.errors import ParameterError
from sensorless.config import INTEGRAL_HOLD_AUTO, ControllerConfig
from sensorless.dither import (HuntDetector, RestDither, current_pole, dither_counts,
                               dither_frequency, dither_trigger)
from sensorless.feedforward import ChainFeedForward
from sensorless.integral import IntegralHold
from sensorless.kalman import ChainEstimates
from sensorless.laws import ControlStart, make_reference
from sensorless.measurement import Sample
from sensorless.model import DiscreteModel
from sensorless.scales import DriveScales
from sensorless.trajectories import trajectory_from_dict


@dataclass(frozen=True)
class LqrWeights:
    """Weights of the LQR (per unit of the current command squared, 1/A^2).

    Attributes:
        w_energy: chain energy (kinetic + spring) per J of every error state: more
            damps the motion the counts drive faster, too much feeds the count noise
            through (docs/design.md, section 3.5).
        w_pos: controlled load's angle error (1/rad^2), product tuning only.
        w_int: integral of the controlled load's error (1/(rad s)^2), product tuning only.
        r_du: weight of the feedback command's change per step (relative to 1 for the
            command itself).
    """

    w_energy: float = 7e4
    w_pos: float = 2e3
    w_int: float = 1e4
    r_du: float = 1000.0

    def scaled(self, scales: DriveScales) -> "LqrWeights":
        """These weights (the rig's) carried to a drive of ``scales``: the cost is
        ``w E + u^2`` with the command in units of ``i_max`` and the energy in units of
        the peak torque times a radian, the integral in units of the time scale."""
        return replace(self, w_energy=self.w_energy * scales.factor(torque=-1, current=2),
                       w_pos=self.w_pos * scales.factor(current=2),
                       w_int=self.w_int * scales.factor(current=2, time=-2))


@dataclass(frozen=True)
class ControlOptions:
    """Design options of :class:`DampedPid` (SI units; the values are the rig's,
    :data:`sensorless.scales.RIG`, and :class:`DampedPid` uses them :meth:`scaled` to its
    drive).  The evidence for each: docs/design.md, sections 3.6-3.8.

    Attributes:
        weights: LQR weights.
        smoothness: vanishing derivatives of a move at both ends (None: 2n+2).
        friction_eps: velocity (rad/s) over which the friction feed-forward's sign is
            smoothed (tanh).
        feedforward: False drops the model-based feed-forward torque (for comparison).
        demand_eps: once arrived, the Coulomb friction is compensated in the direction
            the feedback asks for, ``tau_c tanh(k_t u_fb / (demand_eps tau_c))``
            (dimensionless: the feedback's torque, per Coulomb torque, over which the
            sign is smoothed); 0: by the sign of the observer's predicted motor
            velocity.  With the dither running, always by a velocity's sign (the motor
            slides): ``dither_friction``.
        hunt_after: how long after the reference came to rest (s) the hunting detector
            (:class:`~sensorless.dither.HuntDetector`) starts to look: after the
            arrival's transient.
        hunt_window: its window (s).
        hunt_windows, hunt_recent: how many windows of the last ``hunt_recent`` must
            span more than ``dither_trigger`` counts: three of six catch a motor that
            slips now and then, not one that settles its last count after arriving.
        hold_torque, hold_tau, hold_again: the integral hold at rest
            (:class:`~sensorless.integral.IntegralHold`, from ``integral_hold`` after
            arriving) lets go when the observer's total disturbance torque, low-passed
            over ``hold_tau`` (s), moves by ``hold_torque`` (N m; 0.3 mN m on the rig,
            above what the estimate's noise moves it by), and holds again
            ``hold_again`` (s) later.
        dither_friction: with the dither running, the friction (the Coulomb term's sign
            and the viscous term) takes the dither's own motor velocity over the step the
            command is held (:meth:`~sensorless.dither.RestDither.motor_velocity`), which
            carries no count noise; False: the observer's predicted velocity, which does.
        dither_ramp: the dither's ramp-in time (s).
        integral_hold: the default ``integral_hold`` (s; -1 there): when the integrator
            first holds after the reference came to rest, once the arrival's transient
            is over: the rig's 2 s, longer in the time of a slower law (a softer chain
            settles its integral more slowly), never shorter (on a stiffer one the
            arrival's swing outlasts the law's time; docs/design.md, section 3.8).
    """

    weights: LqrWeights = field(default_factory=LqrWeights)
    smoothness: int | None = None
    friction_eps: float = 0.1
    feedforward: bool = True
    demand_eps: float = 0.2
    hunt_after: float = 1.0
    hunt_window: float = 0.25
    hunt_windows: int = 3
    hunt_recent: int = 6
    hold_torque: float = 3e-4
    hold_tau: float = 0.2
    hold_again: float = 3.0
    dither_friction: bool = True
    dither_ramp: float = 0.3
    integral_hold: float = 2.0

    def scaled(self, scales: DriveScales) -> "ControlOptions":
        """These options (the rig's values, :data:`sensorless.scales.RIG`) carried to a
        drive of ``scales``: velocities by 1/time, times by time, torques by torque."""
        ft = scales.factor(time=1)
        return replace(self, weights=self.weights.scaled(scales),
                       friction_eps=self.friction_eps * scales.factor(time=-1),
                       hunt_after=self.hunt_after * ft, hunt_window=self.hunt_window * ft,
                       hold_torque=self.hold_torque * scales.factor(torque=1),
                       hold_tau=self.hold_tau * ft, hold_again=self.hold_again * ft,
                       dither_ramp=self.dither_ramp * ft,
                       integral_hold=self.integral_hold * max(1.0, ft))


def _augmented(dm: DiscreteModel, j: int) -> tuple[np.ndarray, np.ndarray]:
    """``z+ = Pa z + Ga u`` for ``z = [x, xi, v_prev]``: the chain, the integral of load
    ``j``'s error (``xi+ = xi + h e``) and the previous damping command (``v_prev+ = v``;
    ``Ga``'s last entry is 1, as ``u = v`` in the LQR's own design)."""
    nc = dm.nc
    Pa = np.eye(nc + 2)
    Pa[:nc, :nc] = dm.chain_phi
    Pa[nc, j] = dm.h
    Pa[nc + 1, nc + 1] = 0.0
    Ga = np.zeros((nc + 2, 1))
    Ga[:nc, 0] = dm.chain_gam
    Ga[nc + 1, 0] = 1.0
    return Pa, Ga


def lqr_rate(A: np.ndarray, G: np.ndarray, Q: np.ndarray, r_u: float, r_du: float) -> np.ndarray:
    """Discrete LQR gain (``u = -K z``) minimising ``sum z'Qz + r_u u^2 + r_du (u - z[-1])^2``,
    the last state being the previous command: the input-rate penalty rolls the
    compensator off against the count noise."""
    n = A.shape[0]
    Qz = Q.copy()
    Qz[n - 1, n - 1] += r_du
    R = np.array([[r_u + r_du]])
    N = np.zeros((n, 1))
    N[n - 1, 0] = -r_du
    # the Riccati equation and the gain in fixed order (fixed_linalg: the same bits on
    # every CPU; scipy's solve_discrete_are goes through LAPACK)
    mm = fixed_linalg.matmul
    P = fixed_linalg.dare(A, G, Qz, R, S=N)
    GtP = mm(G.T, P)
    return fixed_linalg.solve(R + mm(GtP, G), mm(GtP, A) + N.T).ravel()


def modal_damping(dm: DiscreteModel, w_energy: float, r_v: float, r_dv: float) -> np.ndarray:
    """Damping feedback (``v = -K_v z``, ``z = [x, xi, v_prev]``) that sees only the
    flexible modes: an LQR on the chain's flexible modal coordinates (``eta = Phi' M q``,
    ``Phi`` M-orthonormal, the rigid mode dropped) weighing their energy.  With uniform
    joint damping the modes decouple (``D`` is proportional to ``K``), so the rigid mode
    and ``xi`` are the PID's alone: ``K_v`` has no gain on them."""
    mod = dm.model
    M, _, K = chain_matrices(mod.J_m, mod.J, mod.k, mod.B)
    r = 1.0 / np.sqrt(np.diag(M))  # K v = w^2 M v  <=>  (M^-1/2 K M^-1/2) u = w^2 u, v = M^-1/2 u
    w2, U = fixed_linalg.symmetric_eig(r[:, None] * K * r[None, :])
    Phi = r[:, None] * U  # M-orthonormal mode shapes
    Pf = Phi[:, 1:]  # flexible mode shapes (the rigid mode, w = 0, first)
    m, nf, nc = dm.m, Pf.shape[1], dm.nc
    T = np.zeros((2 * nf, nc))
    mm = fixed_linalg.matmul
    T[:nf, :m] = T[nf:, m:] = Pf.T * np.diag(M)[None, :]  # Pf' M, M diagonal
    Tinv = np.zeros((nc, 2 * nf))
    Tinv[:m, :nf] = Tinv[m:, nf:] = Pf
    A = np.zeros((2 * nf + 1, 2 * nf + 1))
    A[:2 * nf, :2 * nf] = mm(mm(T, dm.chain_phi), Tinv)
    G = np.zeros((2 * nf + 1, 1))
    G[:2 * nf, 0] = mm(T, dm.chain_gam)
    G[2 * nf, 0] = 1.0
    Q = np.zeros_like(A)  # modal energy: spring w^2 eta^2, kinetic eta'^2
    Q[:nf, :nf] = w_energy * np.diag(w2[1:])
    Q[nf:2 * nf, nf:2 * nf] = w_energy * np.eye(nf)
    Kf = lqr_rate(A, G, Q, r_v, r_dv)
    K_v = np.zeros(nc + 2)
    K_v[:nc] = mm(Kf[None, :2 * nf], T)[0]
    K_v[nc + 1] = Kf[2 * nf]
    return K_v


def design_gains(cfg: ControllerConfig, dm: DiscreteModel,
                 weights: LqrWeights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K_pid, K, closed-loop eigenvalues)`` of :class:`DampedPid` on the model ``dm``
    with the LQR ``weights`` (already scaled to the drive), ``u = -K z`` for
    ``z = [x, xi, v_prev]`` (module docstring); refuses given gains whose closed loop is
    unstable even with the damping.  Solved once per model and weights (``dm.memo``): the
    observer's tuning (:mod:`sensorless.robustness`) and the law read the same gains
    (read-only arrays)."""
    c = cfg.control
    key = ("damped_pid_design", weights, c.controlled_mass, c.gains_given, c.kp, c.kd, c.ki)
    if key not in dm.memo:
        out = _design(cfg, dm, weights)
        for a in out:
            a.setflags(write=False)
        dm.memo[key] = out
    return dm.memo[key]


def law_gains(cfg: ControllerConfig, dm: DiscreteModel, scales: DriveScales,
              options: ControlOptions | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`design_gains` with the weights :class:`DampedPid` uses on a drive of
    ``scales`` (``options``' or the defaults', scaled)."""
    return design_gains(cfg, dm, (options if options is not None else ControlOptions()).scaled(scales).weights)


def _design(cfg: ControllerConfig, dm: DiscreteModel,
            weights: LqrWeights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    mod, w, c = dm.model, weights, cfg.control
    m = mod.n + 1
    nc, j = 2 * m, c.controlled_mass
    Pa, Ga = _augmented(dm, j)
    K_pid = np.zeros(nc + 2)
    if c.gains_given:
        K_pid[j], K_pid[m + j], K_pid[nc] = c.kp, c.kd, c.ki
        K = K_pid + modal_damping(dm, w.w_energy, 1.0, w.r_du)
    else:
        M, _, Kmat = chain_matrices(mod.J_m, mod.J, mod.k, mod.B)
        Q = np.zeros((nc + 2, nc + 2))
        Q[:m, :m] = w.w_energy * Kmat
        Q[m:nc, m:nc] = w.w_energy * M
        Q[j, j] += w.w_pos
        Q[nc, nc] = w.w_int
        K = lqr_rate(Pa, Ga, Q, 1.0, w.r_du)
    # the closed loop: v_prev+ = v, the chain driven by u = -K z
    Gc = Ga.copy()
    Gc[nc + 1, 0] = 0.0
    A_cl = Pa - Gc * K[None, :]  # outer product: elementwise
    A_cl[nc + 1, :] = -(K - K_pid)
    if K[nc] == 0.0:  # ki = 0: xi feeds nothing, its eigenvalue 1 is not the loop's
        keep = [i for i in range(nc + 2) if i != nc]
        A_cl = A_cl[np.ix_(keep, keep)]
    eigs = np.linalg.eigvals(A_cl)
    rho = float(np.max(np.abs(eigs)))
    if c.gains_given and rho >= 1.0:
        raise ParameterError("kp", c.kp, f"with kp = {c.kp:g}, ki = {c.ki:g}, kd = {c.kd:g} "
                             f"the closed loop is unstable even with the modes damped "
                             f"(largest |eigenvalue| {rho:.6f} per step)")
    return K_pid, K, eigs


class DampedPid:
    """Law 0 (module docstring).

    Args:
        cfg: controller configuration (control section, drive's ``i_max``, ``h``).
        dm: the identified model discretised (shared with the observers).
        start: where control starts (:class:`~sensorless.laws.ControlStart`).
        options: design options.
    """

    def __init__(self, cfg: ControllerConfig, dm: DiscreteModel, start: ControlStart,
                 options: ControlOptions | None = None, scales: DriveScales | None = None) -> None:
        # the options are the rig's values, carried to this drive (sensorless.scales)
        self.opt = (options if options is not None else ControlOptions()).scaled(
            scales if scales is not None else DriveScales.of(cfg.drive))
        mod = dm.model
        if mod.n != cfg.n:
            raise ParameterError("J", mod.J, "model and configuration differ in n")
        self.cfg, self.model, self.h = cfg, mod, cfg.h
        self.m = mod.n + 1
        self.j = cfg.control.controlled_mass  # index in [theta_m, theta_1..]
        self.ff = ChainFeedForward(mod)
        self.r = self.opt.smoothness if self.opt.smoothness is not None else 2 * mod.n + 2
        self.K_pid, K, self.closed_loop_eigs = self._design(dm)
        nc = 2 * self.m
        self.K, self.Ki, self.Ku = K[:nc].copy(), float(K[nc]), float(K[nc + 1])
        c = cfg.control
        self.gains = ((c.kp, c.ki, c.kd) if c.gains_given
                      else (float(K[self.j]), self.Ki, float(K[self.m + self.j])))
        self.traj = make_reference(cfg, mod, start, self.r)
        self.xi = 0.0
        self.u_last = self.v_last = 0.0
        self.pid_given = c.gains_given
        self.tau_fric = 0.0
        self.theta_ref_now = float(self.traj.derivatives(start.t_first, 0)[0])
        # per step, as Python floats (no BLAS, no small arrays): the gains, and the
        # deflection at rest under the identified load torque relative to the
        # controlled load's (see step)
        self._Ki_pid = float(self.K_pid[nc])
        defl = mod.deflection(mod.tau_load)
        self._defl = (defl - defl[self.j]).tolist()
        # once at rest, the dither (sensorless.dither) and its response x_d on the
        # identified chain, which the gains do not see
        q = cfg.drive.count
        counts = dither_counts(cfg, dm)
        self.dither = (RestDither(dm, counts, dither_frequency(cfg, dm), q, self.traj.t_end,
                                  t_ramp=self.opt.dither_ramp, current_pole=current_pole(cfg, dm))
                       if counts > 0.0 and q > 0.0 and math.isfinite(self.traj.t_end) else None)
        # ... started when the motor hunts at rest (a trigger > 0): a motor that sits in
        # its count is best left alone (the dither's count toggling costs it), one that
        # hunts is not; from rest at 1415-5656 counts/rev (trigger 0)
        trigger = dither_trigger(cfg)
        self.hunt = (HuntDetector(q, trigger, self.traj.t_end + self.opt.hunt_after,
                                  max(1, int(round(self.opt.hunt_window / cfg.h))),
                                  self.opt.hunt_windows, self.opt.hunt_recent)
                     if self.dither is not None and trigger > 0.0 else None)
        self.dithering = self.dither is not None and self.hunt is None
        #: when a dither the limit kept clipping was stopped (s; None: it was not)
        self.dither_stopped: float | None = None
        #: what the law has to say for the log (the supervisor takes them as notes)
        self.events: list[str] = []
        # ... and the integrator held once arrived (sensorless.integral)
        t_int = self.opt.integral_hold if c.integral_hold == INTEGRAL_HOLD_AUTO else c.integral_hold
        self.hold = (IntegralHold(self.traj.t_end + t_int, self.opt.hold_torque,
                                  self.opt.hold_tau, self.opt.hold_again, cfg.h)
                     if t_int > 0.0 and math.isfinite(self.traj.t_end) else None)
        # [K dx, K_pid dx] with dx = x_next - (x_ref + defl) (module docstring), one
        # fixed-order sum per row over (x_next, x_ref, defl), and with the dither
        # running over (x_next, x_ref, defl, x_d)
        rows = [self.K] + ([self.K_pid[:nc]] if c.gains_given else [])
        self._gain_rows = fixed_linalg.matvec(
            np.array([np.concatenate([g, -g, -g[:self.m]]) for g in rows]), "damped_pid_gains")
        self._gain_rows_d = (fixed_linalg.matvec(
            np.array([np.concatenate([g, -g, -g[:self.m], -g]) for g in rows]),
            "damped_pid_gains_dither") if self.dither is not None else None)
        self._ref_cache: dict[float, tuple[list[float], float]] = {}
        self._ref_rest: tuple[list[float], float] | None = None

    def _design(self, dm: DiscreteModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return design_gains(self.cfg, dm, self.opt.weights)

    # ------------------------------------------------------------------ per step
    def reference(self, t: float) -> tuple[np.ndarray, float]:
        """Reference state [theta, omega] (rad, rad/s) and feed-forward torque (N m)."""
        x, tau = self._reference(t)
        return np.array(x), tau

    def _reference(self, t: float) -> tuple[list[float], float]:
        """:meth:`reference` as a list.  The last three evaluations are kept (the next
        step asks for this step's ``t_{k+1}`` again) and, once the move has ended, the
        first evaluation at or after its end stands for every later time (the reference
        is then constant)."""
        if t >= self.traj.t_end:
            if self._ref_rest is None:
                self._ref_rest = self.ff.evaluate(self.traj.derivatives_list(t, self.ff.n_derivs - 1))
            return self._ref_rest
        hit = self._ref_cache.get(t)
        if hit is None:
            hit = self._ref_cache[t] = self.ff.evaluate(
                self.traj.derivatives_list(t, self.ff.n_derivs - 1))
            if len(self._ref_cache) > 3:
                del self._ref_cache[next(iter(self._ref_cache))]  # the oldest
        return hit

    def friction_torque(self, omega_ref_m: float) -> float:
        """Identified motor friction at the reference velocity (N m), smoothed sign."""
        mod = self.model
        if mod.tau_coulomb == 0.0:
            return mod.b_visc * omega_ref_m
        return (mod.tau_coulomb * fixed_math.tanh(omega_ref_m / self.opt.friction_eps)
                + mod.b_visc * omega_ref_m)

    def step(self, t: float, est: ChainEstimates, s: Sample) -> float:
        """Command (A) for ``[t + h, t + 2h]`` from the estimates at ``t`` (s)."""
        h, mod, m = self.h, self.model, self.m
        # the reference at t_{k+1} and at the middle of [t_{k+1}, t_{k+2}] (the torque held
        # over that step), evaluated once each; the one at t_k is the last step's t_{k+1}
        # (times from the sample index, so they are the same floats)
        k = s.k
        j = self.j
        moving = t < self.traj.t_end
        if moving:
            x_ref0 = self._reference(t)[0]
            x_ref1 = self._reference((k + 1) * h)[0]
            x_mid, tau_ff = self._reference((k + 1.5) * h)
        else:  # at rest: one reference for t_k and every later time
            x_mid, tau_ff = self._ref_rest if self._ref_rest is not None else self._reference(t)
            x_ref0 = x_ref1 = x_mid
        # the controlled load's reference now (the deflection below is 0 for it)
        self.theta_ref_now = theta_ref = x_ref0[j]
        if not self.opt.feedforward:
            tau_ff = 0.0
        x_next = est.x_next_list
        # under a load torque the chain is deflected at rest: the reference state is the
        # controlled load on its reference with every other body where the identified
        # static torque on the last load puts it (the law cancels the torque at the
        # motor).  The identified value, not the observer's live estimate: that one is
        # noisy, and its noise would reach the loads through the energy weights
        # (docs/design.md, section 3.5).
        if not moving and not self.dithering and self.hunt is not None and self.dither is not None:
            if self.hunt.step(t, k, s.theta_m):
                self.dithering = True
                self.dither.start(t)
        if moving or not self.dithering:
            dither = 0.0
            Kdx = self._gain_rows(x_next, x_ref1, self._defl)
        else:
            dither = self.dither.step(t, k)
            Kdx = self._gain_rows_d(x_next, x_ref1, self._defl, self.dither.x_d)
        e = est.theta_list[j] - theta_ref
        integrate = (moving or self.hold is None
                     or self.hold.integrate(t, est.d_motor + est.tau_ext))
        if not moving and self.hold is not None and self.hold.released and self.hunt is not None:
            # a load-torque step: its answer is not hunting; look again once it holds
            self.hunt.restart(self.hold.t_hold)
        xi_new = self.xi + h * e if integrate else self.xi
        u_fb = -Kdx[0] - self.Ki * xi_new - self.Ku * self.v_last
        if moving:
            self.tau_fric = self.friction_torque(x_mid[m])
        elif self.dithering:
            # the motor slides with the dither: the sign of the dither's own velocity
            # over the step (RestDither.motor_velocity), or the observer's prediction
            self.tau_fric = self.friction_torque(self.dither.motor_velocity(t, k)
                                                 if self.opt.dither_friction else x_next[m])
        elif not (self.opt.demand_eps > 0.0 and mod.tau_coulomb > 0.0):
            self.tau_fric = self.friction_torque(x_next[m])
        else:
            # A stuck motor has no velocity to take friction's sign from, and a quantised
            # observer's velocity flips at random: compensating by it makes the loop hunt
            # (docs/design.md, section 3.6).  The sign of what the feedback asks for
            # removes the dead zone the loop sees, not the holding torque (static
            # friction may hold a load torque: it is left out).
            self.tau_fric = mod.tau_coulomb * fixed_math.tanh(
                mod.k_t * u_fb / (self.opt.demand_eps * mod.tau_coulomb))
        u = (tau_ff + self.tau_fric - est.d_motor - est.tau_ext) / mod.k_t + u_fb + dither
        i_max = self.cfg.drive.i_max
        u_sat = min(max(u, -i_max), i_max)
        # Anti-windup: integrate only when not saturated (or when it unwinds).
        if u == u_sat or (u > i_max and e < 0) or (u < -i_max and e > 0):
            self.xi = xi_new
        # the LQR's part v (without the fixed PID) as the command's limit left it
        pid = -Kdx[1] - self._Ki_pid * xi_new if self.pid_given else 0.0
        self.v_last = u_fb - pid + (u_sat - u)
        self.u_last = u_sat
        if self.dithering and not moving:
            self._watch_dither(t, k, u != u_sat and -i_max <= u - dither <= i_max)
        return u_sat

    def _watch_dither(self, t: float, k: int, clipped: bool) -> None:
        """A clip the dither makes (the command without it is within the limit) counts
        against it (:meth:`~sensorless.dither.RestDither.watch`); one the feedback makes
        anyway is not the dither's.  Each halving is noted (:attr:`events`); below half a
        count there is no dither from then on."""
        d = self.dither
        scale = d.scale
        d.watch(clipped, k)
        if d.scale == scale:
            return
        if d.running:
            self.events.append(f"the dither at rest made the command clip at the current limit "
                               f"in two periods in a row: halved to {d.counts * d.scale:.3g} counts")
            return
        self.dithering, self.dither, self.dither_stopped = False, None, t
        self.events.append(f"the dither at rest made the command clip at the current limit "
                           f"down to {d.counts * d.scale:.3g} counts: stopped")

    @property
    def t_rest(self) -> float:
        """When the reference comes to rest (s)."""
        return self.traj.t_end

    def known_torque(self) -> float:
        """Motor-side torque the observer should model over the coming step (N m): the
        plant's friction as identified, opposing the fed-forward compensation."""
        return -self.tau_fric

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, Any]:
        return {"traj": self.traj.to_dict(), "xi": self.xi,
                "u_last": self.u_last, "v_last": self.v_last,
                "tau_fric": self.tau_fric, "theta_ref_now": self.theta_ref_now,
                "dithering": self.dithering,
                "dither": self.dither.get_state() if self.dither is not None else None,
                "dither_stopped": self.dither_stopped,
                "hunt": self.hunt.get_state() if self.hunt is not None else None,
                "hold": self.hold.get_state() if self.hold is not None else None}

    def set_state(self, st: dict[str, Any]) -> None:
        self.traj = trajectory_from_dict(st["traj"])
        self._ref_cache, self._ref_rest = {}, None
        for name in ("xi", "u_last", "v_last", "tau_fric", "theta_ref_now"):
            setattr(self, name, float(st[name]))
        self.dithering = bool(st["dithering"])
        self.dither_stopped = st["dither_stopped"]
        if self.dither_stopped is not None:
            self.dither = None
        if self.dither is not None:
            self.dither.set_state(st["dither"])
        if self.hunt is not None:
            self.hunt.set_state(st["hunt"])
        if self.hold is not None:
            self.hold.set_state(st["hold"])
