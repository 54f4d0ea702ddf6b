"""Estimation-based controller of the flexible drive (paper Sec. 3.2, Eq. 21-22; Fig. 10).

Design (NOTES.md "Control"): the loads are non-collocated and their modes have
zeta ~ 5e-4, so a PID on ``theta_hat_j`` alone rings.  Here the PID of Eq. (21)-(22) is
the controlled load's part of a discrete LQR state feedback on the Kalman estimates of
the whole chain (:mod:`sensorless_kalman`): its P, I and D act on the controlled load's
estimated angle error, its integral and its estimated velocity (the "filtered
derivative" is the observer's velocity estimate; nothing is differentiated), while the
gains on the other states damp every mode actively through the motor.  The LQR weighs
the chain's energy (kinetic + spring), so it damps all modes at once; ``cfg.kp, ki,
kd`` scale the weights of the controlled load's position, integral and velocity.

Reference (Fig. 10): a smooth move of the LAST load, which is the chain's flat output
(for B = 0; a series in B/k otherwise): every body's reference angle and velocity and
the motor torque follow from its derivatives by the identified chain's inverse
dynamics, so the move ends with every load at rest at the set-point.  The polynomial
has ``2n+2`` vanishing derivatives at both ends, so the feed-forward torque (which needs
the (2n+2)-th derivative) is continuous.

Friction: the identified Coulomb (and viscous) friction is fed forward with the sign of
the motor's reference velocity while the reference moves, and with the sign of the
observer's predicted motor velocity (tanh over ``friction_eps``) once it has arrived;
the observer is told the same torque, so its motor-disturbance state carries only the
residual.

Why this structure (NOTES.md "Control": encoder + Coulomb friction made integral action
hunt).  Two measured mechanisms, and what is done about each:

* Count noise through a high-gain compensator: a count step of the motor angle moved
  the command by 0.26 A in one sample (the LQR's fast motor-velocity gain), far above
  the 5 mA of friction.  The LQR therefore also weighs the change of its feedback
  command per step (``r_du``, input-rate penalty, the state then carries the previous
  feedback command), which rolls the compensator off: 15 mA per count.
* Friction limit cycles: Coulomb friction is a relay on the motor velocity; by the
  describing function, the loop can sustain a cycle wherever the closed loop's transfer
  from a motor torque to the motor velocity has a negative real part.  The chosen
  tuning (slow, model-trusting observer; input-rate penalty) keeps the loads still
  within 0.05 deg at 0.2 mN m friction, but is not passive: the motor itself keeps
  moving 0.3 deg p2p at the defaults, and at 1 mN m the loads do too (see the report).
  Faster observers were more passive but let more count noise into the command.

Ending: once the reference has arrived, integral action and feedback stop inside a
dead band of the measured motor count: with the chain at rest and no load torque every
angle equals the motor angle, which the count gives to ``q/2``; any count whose centre
is within ``band`` (0.6 q) of the set-point is accepted, and the loop holds its command
(the motor is then inside friction).  The band is left as soon as the count leaves it.

Time: ``step(t, ...)`` takes ``t = k h`` from the caller's step counter.  State: only
the default :class:`SmoothMove` is part of :meth:`get_state`; a custom trajectory given
with :meth:`set_trajectory` must be given again after :meth:`set_state`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, Sequence

import numpy as np
from numpy.polynomial import Polynomial
from scipy.linalg import solve_discrete_are

from flexdrive_common.chain import chain_matrices, chain_state_space, zoh
from flexdrive_common.errors import ParameterError, require_non_negative, require_positive
from fmu_src.sensorless_config import FF_SHARE, ControllerConfig
from fmu_src.sensorless_kalman import ChainEstimates
from fmu_src.sensorless_model import IdentifiedModel


# --------------------------------------------------------------------------- trajectories
def smoothstep(r: int) -> Polynomial:
    """Polynomial s(tau) of degree 2r+1 on [0, 1]: s(0)=0, s(1)=1, derivatives 1..r zero
    at both ends."""
    coef = np.zeros(2 * r + 2)
    for j in range(r + 1):
        coef[r + 1 + j] = math.comb(r + j, j) * math.comb(2 * r + 1, r - j) * (-1) ** j
    return Polynomial(coef)


class Trajectory(Protocol):
    """Reference of the last load: derivatives 0..order at time t (rad, rad/s, ...)."""

    def derivatives(self, t: float, order: int) -> np.ndarray: ...


class SmoothMove:
    """Rest-to-rest move from ``theta0`` to ``theta1`` (rad) over ``[t0, t0 + T]`` (s)
    along :func:`smoothstep` of smoothness ``r`` (T = 0: a step)."""

    def __init__(self, theta0: float, theta1: float, t0: float, T: float, r: int) -> None:
        require_non_negative("trajectory_time", T)
        self.theta0, self.theta1, self.t0, self.T, self.r = (
            float(theta0), float(theta1), float(t0), float(T), int(r))
        self._polys = [smoothstep(self.r)]

    def derivatives(self, t: float, order: int) -> np.ndarray:
        out = np.zeros(order + 1)
        d = self.theta1 - self.theta0
        if self.T <= 0.0 or t >= self.t0 + self.T:
            out[0] = self.theta1
            return out
        if t <= self.t0:
            out[0] = self.theta0
            return out
        while len(self._polys) <= order:
            self._polys.append(self._polys[-1].deriv())
        tau = (t - self.t0) / self.T
        for j in range(order + 1):
            out[j] = d * self._polys[j](tau) / self.T ** j
        out[0] += self.theta0
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"theta0": self.theta0, "theta1": self.theta1, "t0": self.t0, "T": self.T,
                "r": self.r}


class MultiMove:
    """Sum of :class:`SmoothMove` increments (multi-segment trajectory, Fig. 10)."""

    def __init__(self, theta0: float, segments: Sequence[tuple[float, float, float]], r: int) -> None:
        """``segments``: (t_start, duration, increment) in s, s, rad."""
        self.theta0 = float(theta0)
        self.moves = [SmoothMove(0.0, d, t0, T, r) for t0, T, d in segments]

    def derivatives(self, t: float, order: int) -> np.ndarray:
        out = np.zeros(order + 1)
        out[0] = self.theta0
        for mv in self.moves:
            out += mv.derivatives(t, order)
        return out


class SineTrajectory:
    """``theta0 + a sin(w (t - t0))`` faded in by a smoothstep envelope over ``ramp`` s
    (so that every derivative starts at zero)."""

    def __init__(self, theta0: float, a: float, w: float, t0: float, ramp: float, r: int) -> None:
        require_positive("ramp", ramp)
        self.theta0, self.a, self.w, self.t0, self.ramp = theta0, a, w, t0, ramp
        self.env = [smoothstep(r)]

    def derivatives(self, t: float, order: int) -> np.ndarray:
        out = np.zeros(order + 1)
        out[0] = self.theta0
        if t <= self.t0:
            return out
        s = t - self.t0
        while len(self.env) <= order:
            self.env.append(self.env[-1].deriv())
        tau = min(s / self.ramp, 1.0)
        e = [self.env[j](tau) / self.ramp ** j if (tau < 1.0 or j == 0) else 0.0
             for j in range(order + 1)]
        if tau >= 1.0:
            e[0] = 1.0
        sn = [self.a * self.w ** j * math.sin(self.w * s + j * math.pi / 2) for j in range(order + 1)]
        for j in range(order + 1):
            out[j] += sum(math.comb(j, i) * e[i] * sn[j - i] for i in range(j + 1))
        return out


# --------------------------------------------------------------------------- inverse dynamics
class ChainFeedForward:
    """Inverse dynamics of the identified chain from the last load's trajectory (Fig. 10).

    With ``c(s) = k + B s`` the flat output ``z = theta_n / c^n``; ``theta_{i-1} =
    theta_i + (J_i s^2 theta_i + c (theta_i - theta_{i+1})) / c`` (load i's equation,
    Eq. 1) keeps every angle a polynomial differential operator ``P_i(s) z = c^i T_i z``
    and the motor
    torque ``Q(s) z = (J_m s^2 + b_visc s) P_0 z + c (P_0 - P_1) z``.  ``1/c^n`` is
    expanded in ``B/k`` (``n_series`` terms; ``B/k ~ 5e-5 s``).
    """

    def __init__(self, model: IdentifiedModel, n_series: int = 3) -> None:
        n = model.n
        c = Polynomial([model.k, model.B])
        s = Polynomial([0.0, 1.0])
        # P_i = c^i T_i with T_n = 1, T_{n-1} = c + J_n s^2 and
        # T_{i-1} = (2 c + J_i s^2) T_i - c^2 T_{i+1}: no polynomial division.
        T: list[Polynomial] = [Polynomial([0.0])] * (n + 1)
        T[n] = Polynomial([1.0])
        if n >= 1:
            T[n - 1] = c + model.J[n - 1] * s * s
        for i in range(n - 1, 0, -1):
            T[i - 1] = (2.0 * c + model.J[i - 1] * s * s) * T[i] - c * c * T[i + 1]
        P = [c ** i * T[i] for i in range(n + 1)]
        Q = (model.J_m * s * s + model.b_visc * s) * P[0] + c * (P[0] - P[1])
        self.n, self.m = n, n + 1
        self.order_z = int(Q.degree())
        # z^(j) = sum_l a_l theta_n^(j+l), a_l = k^-n binom(-n, l) (B/k)^l.
        L = n_series if model.B > 0.0 else 1
        a = [model.k ** (-n) * math.comb(n + l - 1, l) * (-model.B / model.k) ** l for l in range(L)]
        self.order = self.order_z + L - 1  # theta_n derivatives needed
        Sz = np.zeros((self.order_z + 2, self.order + 2))
        for j in range(self.order_z + 2):
            for l in range(L):
                if j + l <= self.order + 1:
                    Sz[j, j + l] = a[l]
        rows = []
        for i in range(self.m):  # angles
            rows.append(np.pad(P[i].coef, (0, self.order_z + 2 - len(P[i].coef))))
        for i in range(self.m):  # velocities: s P_i
            rows.append(np.pad((s * P[i]).coef, (0, self.order_z + 2 - len((s * P[i]).coef))))
        rows.append(np.pad(Q.coef, (0, self.order_z + 2 - len(Q.coef))))
        self.Mx = np.array(rows) @ Sz  # maps theta_n derivatives 0..order+1 to [x, tau]
        self.n_derivs = self.order + 2

    def __call__(self, thd: np.ndarray) -> tuple[np.ndarray, float]:
        """``thd``: last load's derivatives 0..order+1 -> (x_ref [theta, omega], tau_m)."""
        v = self.Mx @ thd
        return v[:-1], float(v[-1])


# --------------------------------------------------------------------------- controller
@dataclass(frozen=True)
class LqrWeights:
    """Weights of the LQR (per unit of the current command squared, 1/A^2).

    Attributes:
        w_energy: chain energy (kinetic + spring) per J of every error state.
        w_pos: controlled load's angle error (1/rad^2), scaled by cfg.kp.
        w_vel: controlled load's velocity error (s^2/rad^2), scaled by cfg.kd.
        w_int: integral of the controlled load's error (1/(rad s)^2), scaled by cfg.ki.
        w_motor_vel: motor velocity (collocated damping), s^2/rad^2.
        r_du: weight of the feedback command's change per step (relative to 1 for the
            command itself): rolls the compensator off against the count noise.
    """

    w_energy: float = 2e4
    w_pos: float = 2e3
    w_vel: float = 0.0
    w_int: float = 1e4
    w_motor_vel: float = 0.0
    r_du: float = 1000.0


@dataclass(frozen=True)
class ControlOptions:
    """Options of :class:`EstimationController` (SI units).

    Attributes:
        weights: LQR weights.
        smoothness: vanishing derivatives of the move at both ends (None: 2n+2).
        friction_eps: velocity (rad/s) over which the friction feed-forward's sign is
            smoothed (tanh).
        encoder_cpr: encoder resolution (counts/rev) for the dead band (0: ideal).
        band: accepted final error of the motor count's centre (rad); None = 0.6 q
            (then the true angle is within 1.1 q of the set-point).
        settle_time: time after the reference arrives before the dead band may hold.
        dither: amplitude (A) of a current dither alternating in sign every sample
            (Nyquist, 500 Hz at 1 ms) that keeps the motor slipping through Coulomb
            friction; None = 3 tau_coulomb / k_t of the identified model.
    """

    weights: LqrWeights = LqrWeights()
    smoothness: int | None = None
    friction_eps: float = 0.1
    encoder_cpr: int = 8000
    band: float | None = None
    settle_time: float = 0.3
    dither: float | None = 0.0
    friction_from_estimate: bool = True
    feedforward: bool = True
    cancel_motor_disturbance: float = 1.0
    cancel_external: float = 1.0


class EstimationController:
    """Estimation-based PID with active damping of every load (Eq. 21-22, Fig. 10).

    Args:
        cfg: controller configuration (controlled_mass, theta_ref, gains, i_max,
            sample_time, trajectory_time).
        model: identified drive.
        options: :class:`ControlOptions`.
    """

    def __init__(self, cfg: ControllerConfig, model: IdentifiedModel,
                 options: ControlOptions | None = None) -> None:
        cfg.validate()
        if len(model.J) != cfg.n:
            raise ParameterError("J", model.J, "model and configuration differ in n")
        self.cfg, self.model = cfg, model
        self.opt = options if options is not None else ControlOptions()
        self.h = cfg.sample_time
        n = model.n
        self.m = n + 1
        self.j = cfg.controlled_mass  # index in [theta_m, theta_1..]
        self.ff = ChainFeedForward(model)
        self.r = self.opt.smoothness if self.opt.smoothness is not None else 2 * n + 2
        self.K, self.Ki = self._lqr()
        q = 2.0 * math.pi / self.opt.encoder_cpr if self.opt.encoder_cpr > 0 else 0.0
        self.band = self.opt.band if self.opt.band is not None else max(0.6 * q, 1e-6)
        self.q = q
        self.traj: Any = None
        self.xi = 0.0
        self.started = False
        self.holding = False
        self.u_hold = 0.0
        self.u_last = 0.0
        self.u_fb_last = 0.0
        self.k = 0
        d = self.opt.dither
        self.dither = 3.0 * model.tau_coulomb / model.k_t if d is None else float(d)

    # ------------------------------------------------------------------ design
    def _lqr(self) -> tuple[np.ndarray, float]:
        mod, cfg, w = self.model, self.cfg, self.opt.weights
        A, G = chain_state_space(mod.J_m, mod.J, mod.k, mod.B, mod.b_visc)
        Phi, Gam = zoh(A, G[:, :1] * mod.k_t, self.h)
        m, nc = self.m, 2 * self.m
        # z = [x, xi, u_fb_prev]: xi+ = xi + h (theta_j - ref); u_fb_prev+ = u_fb.
        nz = nc + 2
        Pa = np.eye(nz)
        Pa[:nc, :nc] = Phi
        Pa[nc, self.j] = self.h
        Pa[nc + 1, nc + 1] = 0.0
        Ga = np.zeros((nz, 1))
        Ga[:nc] = Gam
        Ga[nc + 1, 0] = 1.0
        M, _, Kmat = chain_matrices(mod.J_m, mod.J, mod.k, mod.B)
        Q = np.zeros((nz, nz))
        Q[:m, :m] = w.w_energy * Kmat
        Q[m:nc, m:nc] = w.w_energy * M
        Q[self.j, self.j] += w.w_pos * cfg.kp
        Q[m + self.j, m + self.j] += w.w_vel * cfg.kd
        Q[m, m] += w.w_motor_vel
        Q[nc, nc] = w.w_int * cfg.ki
        # r_du (u - u_prev)^2 = r_du u^2 - 2 r_du u_prev u + r_du u_prev^2
        Q[nc + 1, nc + 1] += w.r_du
        R = np.array([[1.0 + w.r_du]])
        N = np.zeros((nz, 1))
        N[nc + 1, 0] = -w.r_du
        P = solve_discrete_are(Pa, Ga, Q, R, s=N)
        K = np.linalg.solve(R + Ga.T @ P @ Ga, Ga.T @ P @ Pa + N.T).ravel()
        self.closed_loop_eigs = np.linalg.eigvals(Pa - Ga @ K[None, :])
        self.Ku = float(K[nc + 1])
        return K[:nc].copy(), float(K[nc])

    # ------------------------------------------------------------------ reference
    def set_trajectory(self, traj: Any) -> None:
        """Use a custom reference of the last load (:class:`Trajectory`) from now on."""
        self.traj = traj
        self.started = True
        self.holding = False

    def _start(self, t: float, est: ChainEstimates) -> None:
        masses = np.array([self.model.J_m, *self.model.J])
        theta0 = float(masses @ est.theta / masses.sum())  # rigid-body coordinate
        T = max(self.cfg.trajectory_time, self.min_move_time(self.cfg.theta_ref - theta0))
        self.traj = SmoothMove(theta0, self.cfg.theta_ref, t, T, self.r)
        self.started = True

    def min_move_time(self, distance: float) -> float:
        """Shortest duration (s) of a :func:`smoothstep` move of ``distance`` (rad) whose
        rigid-body feed-forward current stays within ``FF_SHARE * i_max``: a move that
        asks for more saturates the command, and the LQR of a flexible chain is not
        stable under a saturated command (measured: with i_max = 0.1 A a 2 s move of
        90 deg ran away).  ``trajectory_time`` is therefore a lower bound."""
        if distance == 0.0:
            return 0.0
        s2 = smoothstep(self.r).deriv(2)
        peak = float(np.max(np.abs(s2(np.linspace(0.0, 1.0, 2001)))))
        J_tot = self.model.J_m + float(sum(self.model.J))
        return math.sqrt(J_tot * abs(distance) * peak /
                         (FF_SHARE * self.cfg.i_max * self.model.k_t))

    def reference(self, t: float) -> tuple[np.ndarray, float]:
        """Reference state [theta, omega] (rad, rad/s) and feed-forward torque (N m)."""
        return self.ff(self.traj.derivatives(t, self.ff.n_derivs - 1))

    # ------------------------------------------------------------------ per step
    def friction_torque(self, omega_ref_m: float) -> float:
        """Identified motor friction at the reference velocity (N m), smoothed sign."""
        mod = self.model
        return (mod.tau_coulomb * math.tanh(omega_ref_m / self.opt.friction_eps)
                + mod.b_visc * omega_ref_m)

    def step(self, t: float, est: ChainEstimates) -> float:
        """Command current i_ref (A) for [t + h, t + 2h] from the estimates at ``t``."""
        if not self.started:
            self._start(t, est)
        h, mod = self.h, self.model
        t1 = t + h
        x_ref0, _ = self.reference(t)
        x_ref1, _ = self.reference(t1)
        _, tau_ff = self.reference(t1 + 0.5 * h)  # torque held over [t1, t1 + h]
        if not self.opt.feedforward:
            tau_ff = 0.0
        omega_ref_m = float(self.reference(t1 + 0.5 * h)[0][self.m])
        if self.opt.friction_from_estimate and not self._moving(t):
            omega_ref_m = float(est.x_next[self.m])
        self.tau_fric = self.friction_torque(omega_ref_m)
        e = float(est.theta[self.j] - x_ref0[self.j])
        moving = self._moving(t)
        # Dead band once arrived: the count's centre within band of the set-point.
        if not moving and t >= self._t_end() + self.opt.settle_time:
            # the count's centre: at rest without a load torque every angle equals the
            # motor's (a static tau_ext deflects the chain: see the report's weaknesses)
            e_count = est.theta_count + 0.5 * self.q - x_ref0[self.j]
            if abs(e_count) <= self.band:
                if not self.holding:
                    self.holding = True
                    self.u_hold = self.u_last
                self.k = 0  # the dither restarts centred after a hold
                return self.u_hold
            self.holding = False
        d_m, tau_ext = est.d_motor, est.tau_ext
        dx = est.x_next - x_ref1
        xi_new = self.xi + h * e
        u_fb = -float(self.K @ dx) - self.Ki * xi_new - self.Ku * self.u_fb_last
        o = self.opt
        u = (tau_ff + self.tau_fric - o.cancel_motor_disturbance * d_m
             - o.cancel_external * tau_ext) / mod.k_t + u_fb
        i_max = self.cfg.i_max
        u_sat = min(max(u, -i_max), i_max)
        # Anti-windup: integrate only when not saturated (or when it unwinds).
        if u == u_sat or (u > i_max and e < 0) or (u < -i_max and e > 0):
            self.xi = xi_new
        self.u_fb_last = u_fb + (u_sat - u)
        self.u_last = u_sat
        # Dither (not fed back, but part of the command the observer is given).
        sgn = 1.0 if self.k % 2 == 0 else -1.0
        dith = self.dither * sgn * (0.5 if self.k == 0 else 1.0)
        self.k += 1
        return min(max(u_sat + dith, -i_max), i_max)

    def _t_end(self) -> float:
        tr = self.traj
        if isinstance(tr, SmoothMove):
            return tr.t0 + tr.T
        if isinstance(tr, MultiMove):
            return max((mv.t0 + mv.T for mv in tr.moves), default=0.0)
        return math.inf

    def _moving(self, t: float) -> bool:
        return t < self._t_end()

    def observer_known_torque(self) -> float:
        """Motor-side torque the observer should model over the coming step (N m): the
        plant's friction as identified, opposing the fed-forward compensation."""
        return -getattr(self, "tau_fric", 0.0)

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, Any]:
        st: dict[str, Any] = {"xi": self.xi, "started": self.started, "holding": self.holding,
                              "u_hold": self.u_hold, "u_last": self.u_last, "u_fb_last": self.u_fb_last, "k": self.k,
                              "tau_fric": getattr(self, "tau_fric", 0.0)}
        if isinstance(self.traj, SmoothMove):
            st["traj"] = self.traj.to_dict()
        return st

    def set_state(self, state: dict[str, Any]) -> None:
        self.xi = float(state["xi"])
        self.started = bool(state["started"])
        self.holding = bool(state["holding"])
        self.u_hold = float(state["u_hold"])
        self.u_last = float(state["u_last"])
        self.u_fb_last = float(state["u_fb_last"])
        self.k = int(state["k"])
        self.tau_fric = float(state["tau_fric"])
        if "traj" in state:
            self.traj = SmoothMove(**state["traj"])
