"""Steady-state Kalman observer of the whole chain from the motor angle (NOTES.md
"Flexible motion": a state observer on the identified model instead of the paper's
explicit differentiation, Sec. 3.1).

Model: the identified chain (``flexdrive_common.chain``, Eq. 1) discretised exactly
(ZOH) at the sample time, augmented with two random-walk disturbance torques:

* ``d_m``: a torque on the motor (N m): friction left after the identified model, the
  torque-constant and rotor-inertia errors times the motion;
* ``tau_ext``: the external torque on the last load (N m), an INTERFACE output.

Input: the current command that the plant applies over the coming step (the
controller's own previous output: the one-step delay of the coupling, INTERFACE.md)
times the identified ``k_t``, plus an optional known motor-side torque (e.g. the
modelled Coulomb friction). Measurement: the motor's count angle
``sum(omega_m h)`` (:class:`CountAngle`). The count angle is ``floor(theta_m / q) q``,
so ``theta_m`` lies in ``[count, count + q)``: the observer adds ``q/2`` and models
the rest as white noise of variance ``q^2/12`` (uniform quantisation).

Gains: ``scipy.linalg.solve_discrete_are`` (steady-state filter; cost per step is a
few small matrix-vector products).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import solve_discrete_are

from flexdrive_common.chain import chain_state_space, zoh
from flexdrive_common.errors import ParameterError, require_non_negative, require_positive
from fmu_src.sensorless_dob import CountAngle
from fmu_src.sensorless_model import IdentifiedModel


@dataclass(frozen=True)
class KalmanTuning:
    """Noise model of the observer (continuous-time intensities, SI units).

    Attributes:
        encoder_cpr: encoder resolution (counts/rev) the measurement noise is derived
            from (variance q^2/12); 0 = ideal encoder, then ``sigma_angle`` is used.
        sigma_angle: measurement standard deviation with an ideal encoder (rad).
        w_motor: white torque noise on the motor (N m / sqrt(Hz)): unmodelled
            friction transitions, current-loop lag, current errors.
        w_load: white torque noise on every load (N m / sqrt(Hz)): model errors.
        w_dm: random-walk intensity of the motor disturbance (N m/s / sqrt(Hz)).
        w_ext: random-walk intensity of the external torque (N m/s / sqrt(Hz)).
        t_leak: correlation time (s) of both disturbances (first-order Gauss-Markov).
            A static torque held by the motor cannot be split between the motor side
            and the last load from the motor angle (a constant d_m = -tau_ext only
            squeezes the chain): only transients separate them. A long but finite
            correlation time keeps the Riccati equation well posed and the split set
            by the transients for the duration of a run.
    """

    encoder_cpr: int = 8000
    sigma_angle: float = 1e-6
    w_motor: float = 1e-3
    w_load: float = 1e-3
    w_dm: float = 2e-3
    w_ext: float = 2e-2
    t_leak: float = 100.0

    @classmethod
    def for_estimation(cls, encoder_cpr: int = 8000) -> "KalmanTuning":
        """Tuning for the best open-loop estimate of the loads under strong excitation
        (identification, monitoring): the model's motor side is trusted less, the
        loads more.  The defaults are the closed loop's tuning (less noise into the
        command)."""
        return cls(encoder_cpr=encoder_cpr, w_motor=2e-2, w_load=1e-4, w_dm=2e-2)

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first invalid value."""
        if int(self.encoder_cpr) != self.encoder_cpr or self.encoder_cpr < 0:
            raise ParameterError("encoder_cpr", self.encoder_cpr, "must be an integer >= 0")
        require_positive("sigma_angle", self.sigma_angle)
        require_positive("t_leak", self.t_leak)
        for name in ("w_motor", "w_load", "w_dm", "w_ext"):
            require_non_negative(name, getattr(self, name))


@dataclass
class ChainEstimates:
    """What the observer reports at sample ``t_k`` (SI units).

    Attributes:
        theta: filtered angles at t_k, motor first (rad), length n+1.
        omega: filtered velocities at t_k, motor first (rad/s).
        tau_ext: external torque on the last load (N m).
        d_motor: motor-side disturbance torque (N m).
        tau_ref: reflected torque ``k(theta_m - theta_1) + B(omega_m - omega_1)`` (N m).
        x_next: predicted chain state ``[theta, omega]`` at t_{k+1}, where the
            command computed now starts to act (one-step delay compensation).
        theta_count: the count angle of the motor (rad), raw measurement.
    """

    theta: np.ndarray
    omega: np.ndarray
    tau_ext: float
    d_motor: float
    tau_ref: float
    x_next: np.ndarray
    theta_count: float


def _prior_covariance(Phi: np.ndarray, C: np.ndarray, Qd: np.ndarray, R: float) -> np.ndarray:
    """A-priori steady-state covariance from the filter DARE (scipy).

    With ``B_hat = 0`` the modes sit on the unit circle and the Hamiltonian pencil can be
    judged too close to it; the covariance of a model contracted by a factor 1 - 1e-9
    per step (a time constant of 1e6 s) is then used: the same gains to 1e-6.
    """
    Rm = np.array([[R]])
    try:
        return solve_discrete_are(Phi.T, C.T, Qd, Rm)
    except (np.linalg.LinAlgError, ValueError):
        for rho in (1.0 - 1e-9, 1.0 - 1e-7, 1.0 - 1e-5):
            try:
                return solve_discrete_are(rho * Phi.T, C.T, Qd, Rm)
            except (np.linalg.LinAlgError, ValueError):
                continue
        raise ParameterError("model", "chain", "the Kalman Riccati equation has no solution")


class KalmanChainObserver:
    """Steady-state Kalman filter of the identified chain, corrected by the count angle.

    Args:
        model: the identified drive (J_m, J, k, B, k_t, friction).
        h: sample time (s).
        tuning: noise model (:class:`KalmanTuning`).
        initial_angle: the angle (rad) of every body when the observer starts (at
            rest); lets control start after the identification experiments.
        use_measured_current: drive the model with the measured current ``i_a``
            (noisy, but it includes the current loop) instead of the command.
    """

    def __init__(self, model: IdentifiedModel, h: float, tuning: KalmanTuning | None = None,
                 initial_angle: float = 0.0, use_measured_current: bool = False) -> None:
        require_positive("h", h)
        require_positive("k", model.k)
        require_positive("k_t", model.k_t)
        require_positive("J_m", model.J_m)
        require_non_negative("B", model.B)
        self.tuning = tuning if tuning is not None else KalmanTuning()
        self.tuning.validate()
        self.model, self.h = model, float(h)
        self.use_measured_current = bool(use_measured_current)
        n = model.n
        self.m = n + 1
        nc = 2 * self.m  # chain states
        self.nc = nc
        A, G = chain_state_space(model.J_m, model.J, model.k, model.B, model.b_visc)
        # Augmented continuous model: x = [theta(m), omega(m), d_m, tau_ext];
        # inputs [tau_motor, tau_ext] act through G; d_m like tau_motor.
        nx = nc + 2
        Aa = np.zeros((nx, nx))
        Aa[:nc, :nc] = A
        Aa[:nc, nc] = G[:, 0]
        Aa[:nc, nc + 1] = G[:, 1]
        Aa[nc, nc] = Aa[nc + 1, nc + 1] = -1.0 / self.tuning.t_leak
        # Inputs: u = [current (A), known motor torque (N m)]; process noise: torque on
        # each body, then the two disturbance derivatives.
        Ga = np.zeros((nx, 2 + self.m + 2))
        Ga[:nc, 0] = G[:, 0] * model.k_t
        Ga[:nc, 1] = G[:, 0]
        masses = np.array([model.J_m, *model.J])
        for i in range(self.m):
            Ga[self.m + i, 2 + i] = 1.0 / masses[i]
        Ga[nc, 2 + self.m] = 1.0
        Ga[nc + 1, 2 + self.m + 1] = 1.0
        Phi, Gam = zoh(Aa, Ga, self.h)
        self.Phi = Phi
        self.Gam_u = Gam[:, :2].copy()
        Gw = Gam[:, 2:] / self.h  # noise held over the step -> discrete covariance below
        t = self.tuning
        w2 = np.array([t.w_motor] + [t.w_load] * n + [t.w_dm, t.w_ext]) ** 2
        Qd = Gw @ np.diag(w2) @ Gw.T * self.h  # white noise of intensity w^2

        self.C = np.zeros((1, nx))
        self.C[0, 0] = 1.0
        if t.encoder_cpr > 0:
            self.q = 2.0 * math.pi / t.encoder_cpr
            R = self.q ** 2 / 12.0
        else:
            self.q = 0.0
            R = t.sigma_angle ** 2
        # Prediction covariance P (a priori); filter gain L = P C^T / (C P C^T + R).
        P = _prior_covariance(Phi, self.C, Qd, R)
        S = float(P[0, 0]) + R
        self.L = (P @ self.C.T / S).ravel()
        self.P_prior = P
        self.nx = nx
        self.count = CountAngle()
        self.x_pred = np.zeros(nx)  # a priori estimate at the current sample
        self.theta0 = float(initial_angle)
        self.x_pred[: self.m] = self.theta0
        self.k = 0

    # ----------------------------------------------------------------- per step
    def step(self, i_applied: float, i_a: float, omega_m: float,
             tau_known: float = 0.0) -> ChainEstimates:
        """One sample t_k.

        Args:
            i_applied: current command (A) the plant applies over [t_k, t_{k+1}]
                (the controller's previous output; 0 at the first step).
            i_a: measured current at t_k (A); used only with ``use_measured_current``.
            omega_m: count-difference motor velocity at t_k (rad/s).
            tau_known: known motor-side torque over [t_k, t_{k+1}] (N m), e.g. the
                modelled friction ``-tau_c sign(omega)``.
        Returns:
            :class:`ChainEstimates` at t_k, with the prediction for t_{k+1}.
        """
        theta_count = self.theta0 + self.count.step(omega_m, self.h)
        y = theta_count + 0.5 * self.q  # count angle is floor(theta/q) q: centre it
        x = self.x_pred + self.L * (y - self.x_pred[0])
        u = float(i_a) if self.use_measured_current else float(i_applied)
        self.x_pred = self.Phi @ x + self.Gam_u @ np.array([u, float(tau_known)])
        self.k += 1
        m, nc = self.m, self.nc
        mod = self.model
        tau_ref = mod.k * (x[0] - x[1]) + mod.B * (x[m] - x[m + 1])
        return ChainEstimates(theta=x[:m].copy(), omega=x[m:nc].copy(),
                              tau_ext=float(x[nc + 1]), d_motor=float(x[nc]),
                              tau_ref=float(tau_ref), x_next=self.x_pred[:nc].copy(),
                              theta_count=float(theta_count))

    @property
    def disturbance_next(self) -> tuple[float, float]:
        """Predicted ``(d_m, tau_ext)`` for the next step (N m)."""
        return float(self.x_pred[self.nc]), float(self.x_pred[self.nc + 1])

    # ----------------------------------------------------------------- state
    def get_state(self) -> dict[str, Any]:
        """JSON-able state (floats round-trip exactly)."""
        return {"x_pred": [float(v) for v in self.x_pred], "count": self.count.get_state(),
                "theta0": self.theta0, "k": self.k}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a state taken by :meth:`get_state`."""
        x = np.array(state["x_pred"], dtype=float)
        if x.shape != (self.nx,):
            raise ParameterError("x_pred", len(x), f"must have {self.nx} entries")
        self.x_pred = x
        self.count.set_state(state["count"])
        self.theta0 = float(state["theta0"])
        self.k = int(state["k"])
