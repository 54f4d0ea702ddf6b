"""Steady-state Kalman observer of the whole chain from the motor angle: a state
observer on the identified model instead of the paper's explicit differentiation
(Sec. 3.1; docs/design.md, section 3.4).

Model: :class:`~sensorless.model.DiscreteModel`, the identified chain (Eq. 1) with two
slowly leaking disturbance torques, ``d_m`` on the motor (friction left after the
identified model, torque-constant and inertia errors times the motion) and ``tau_ext``
on the last load (the ``tau_ext_hat`` output, docs/interface.md).  Input: the current
the plant applies over the coming step times ``k_t``, plus a known motor-side torque
(the modelled friction).  That current is the controller's own previous command (the
coupling's one-step delay), or, with ``use_measured_current``, what the identified
current loop makes of the commands with the measured current's slow deviation from it
(:class:`~sensorless.current.CurrentLoopModel`: the loop's lag and the limit, without
the current sensor's noise).  Measurement: the count angle, ``floor(theta_m / q) q``:
the observer adds ``q/2`` and models the rest as white noise of variance ``q^2/12``
(uniform quantisation).  Gains from the filter Riccati equation solved by
:func:`flexdrive_common.fixed_linalg.dare`, and every product per step a fixed-order
sum (:func:`~flexdrive_common.fixed_linalg.matvec`): the same bits on every CPU.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np

from flexdrive_common import fixed_linalg
from flexdrive_common.errors import ParameterError, require_non_negative, require_positive
from sensorless.current import CurrentLoopModel
from sensorless.measurement import Sample
from sensorless.model import DiscreteModel, IdentifiedModel
from sensorless.scales import DriveScales


#: the external torque's random walk (N m/s / sqrt(Hz)) with an encoder of
#: :data:`W_EXT_FULL_CPR` counts/rev or finer (and with an ideal one)
W_EXT = 2e-2
#: below this resolution (counts/rev) :func:`auto_w_ext` lowers it in proportion
W_EXT_FULL_CPR = 4000


def auto_w_ext(encoder_cpr: int) -> float:
    """The external torque's random-walk intensity for an encoder of ``encoder_cpr``
    counts/rev (N m/s / sqrt(Hz)): :data:`W_EXT`, in proportion to the resolution below
    :data:`W_EXT_FULL_CPR` (1e-2 at 2000 counts).

    Why: at rest a motor that toggles one count edge moves the estimate of ``tau_ext``
    and with it the loads' estimated deflection; the law answers that phantom
    deflection and shakes the real loads at their modes.  A slower ``tau_ext`` quiets
    that on a coarse encoder but splits a static torque worse, so from 4000 counts on
    the faster one is kept (docs/design.md, section 3.4).
    """
    if encoder_cpr <= 0 or encoder_cpr >= W_EXT_FULL_CPR:
        return W_EXT
    return W_EXT * encoder_cpr / W_EXT_FULL_CPR


@dataclass(frozen=True)
class KalmanTuning:
    """Noise model of the observer (continuous-time intensities, SI units).

    Attributes:
        encoder_cpr: encoder resolution (counts/rev) the measurement noise is derived
            from (variance q^2/12); 0 = ideal encoder, then ``sigma_angle`` is used.
        sigma_angle: measurement standard deviation with an ideal encoder (rad).
        w_motor: white torque noise on the motor (N m / sqrt(Hz)).
        w_load: white torque noise on every load (N m / sqrt(Hz)): model errors.
        w_dm: random-walk intensity of the motor disturbance (N m/s / sqrt(Hz)).
        w_ext: random-walk intensity of the external torque (N m/s / sqrt(Hz)); None:
            :func:`auto_w_ext` of ``encoder_cpr``.
        t_leak: correlation time (s) of both disturbances.  A static torque held by the
            motor cannot be split between the motor side and the last load from the
            motor angle (a constant d_m = -tau_ext only squeezes the chain): only
            transients separate them; a long but finite correlation time keeps the
            Riccati equation well posed.
        t_bias: time constant (s) over which the measured current's deviation from the
            identified current loop is tracked (:class:`~sensorless.current.CurrentLoopModel`).

    The defaults are the rig's (:data:`sensorless.scales.RIG`); :meth:`scaled` carries
    them to a drive (torque noise in its peak torque and time scale).
    """

    encoder_cpr: int = 8000
    sigma_angle: float = 1e-6
    w_motor: float = 1e-3
    w_load: float = 1e-3
    w_dm: float = 2e-3
    w_ext: float | None = None
    t_leak: float = 100.0
    t_bias: float = 0.2

    def __post_init__(self) -> None:
        if int(self.encoder_cpr) != self.encoder_cpr or self.encoder_cpr < 0:
            raise ParameterError("encoder_cpr", self.encoder_cpr, "must be an integer >= 0")
        if self.w_ext is None:  # a frozen dataclass: set once, here
            object.__setattr__(self, "w_ext", auto_w_ext(int(self.encoder_cpr)))
        require_positive("sigma_angle", self.sigma_angle)
        require_positive("t_leak", self.t_leak)
        require_non_negative("t_bias", self.t_bias)
        for name in ("w_motor", "w_load", "w_dm", "w_ext"):
            require_non_negative(name, getattr(self, name))

    def scaled(self, scales: DriveScales) -> "KalmanTuning":
        """This tuning (the rig's values) carried to a drive of ``scales``: white torque
        noise (N m sqrt(s)) by torque x time^1/2, random walks (N m/sqrt(s)) by torque x
        time^-1/2, times by time; the angle noise is the encoder's."""
        white, walk = scales.factor(torque=1, time=0.5), scales.factor(torque=1, time=-0.5)
        ft = scales.factor(time=1)
        return replace(self, w_motor=self.w_motor * white, w_load=self.w_load * white,
                       w_dm=self.w_dm * walk, w_ext=self.w_ext * walk,
                       t_leak=self.t_leak * ft, t_bias=self.t_bias * ft)

    @classmethod
    def for_estimation(cls, encoder_cpr: int = 8000) -> "KalmanTuning":
        """The best open-loop estimate under strong excitation (identification,
        monitoring): the model's motor side trusted less, the loads more.  The
        defaults are the closed loop's tuning (less noise into the command; without a
        loop, ``w_ext`` stays :data:`W_EXT` whatever the encoder)."""
        return cls(encoder_cpr=encoder_cpr, w_motor=2e-2, w_load=1e-4, w_dm=2e-2, w_ext=W_EXT)


class ChainEstimates:
    """What an observer reports at sample ``t_k`` (SI units).

    Attributes:
        theta: filtered angles at t_k, motor first (rad), length n+1.
        omega: filtered velocities at t_k, motor first (rad/s).
        tau_ext: external torque on the last load (N m).
        d_motor: motor-side disturbance torque (N m).
        x_next: predicted chain state ``[theta, omega]`` at t_{k+1}, where the command
            computed now starts to act (one-step delay compensation).
        theta_count: the count angle of the motor (rad), raw measurement.

    The vectors are kept as lists of floats (``theta_list``, ``omega_list``,
    ``x_next_list``: what the per-step path reads); ``theta``, ``omega``, ``x_next`` are
    numpy arrays made from them when asked for.
    """

    __slots__ = ("theta_list", "omega_list", "tau_ext", "d_motor", "x_next_list", "theta_count")

    def __init__(self, theta: Sequence[float], omega: Sequence[float], tau_ext: float,
                 d_motor: float, x_next: Sequence[float], theta_count: float) -> None:
        self.theta_list = theta if isinstance(theta, list) else [float(v) for v in theta]
        self.omega_list = omega if isinstance(omega, list) else [float(v) for v in omega]
        self.x_next_list = x_next if isinstance(x_next, list) else [float(v) for v in x_next]
        self.tau_ext, self.d_motor, self.theta_count = tau_ext, d_motor, theta_count

    @classmethod
    def of_lists(cls, theta: list[float], omega: list[float], tau_ext: float, d_motor: float,
                 x_next: list[float], theta_count: float) -> "ChainEstimates":
        """The per-step constructor: the lists are taken as they are (no checks, no copies)."""
        est = cls.__new__(cls)
        est.theta_list, est.omega_list, est.x_next_list = theta, omega, x_next
        est.tau_ext, est.d_motor, est.theta_count = tau_ext, d_motor, theta_count
        return est

    @property
    def theta(self) -> np.ndarray:
        return np.array(self.theta_list)

    @property
    def omega(self) -> np.ndarray:
        return np.array(self.omega_list)

    @property
    def x_next(self) -> np.ndarray:
        return np.array(self.x_next_list)

    def __repr__(self) -> str:
        return (f"ChainEstimates(theta={self.theta_list}, omega={self.omega_list}, "
                f"tau_ext={self.tau_ext}, d_motor={self.d_motor}, x_next={self.x_next_list}, "
                f"theta_count={self.theta_count})")


def _prior_covariance(Phi: np.ndarray, C: np.ndarray, Qd: np.ndarray, R: float) -> np.ndarray:
    """A-priori steady-state covariance from the filter DARE.  With ``B_hat = 0``
    the modes sit on the unit circle and the doubling iteration may not converge; the
    covariance of a model contracted by 1 - 1e-9 per step is then used (same gains to
    1e-6)."""
    Rm = np.array([[R]])
    for rho in (1.0, 1.0 - 1e-9, 1.0 - 1e-7, 1.0 - 1e-5):
        try:
            return fixed_linalg.dare(rho * Phi.T, C.T, Qd, Rm)
        except (np.linalg.LinAlgError, ValueError):
            continue
    raise ParameterError("model", "chain", "the Kalman Riccati equation has no solution")


def kalman_gain(dm: DiscreteModel, tuning: KalmanTuning) -> np.ndarray:
    """The steady-state filter gain ``L`` (nx,) of the count angle on the model ``dm``
    with the noise model ``tuning``: ``x_post = x_pred + L (y - x_pred[0])``.  The count's
    quantisation is white noise of variance ``q^2/12``.  Solved once per model and tuning
    (``dm.memo``): the observer, the loop's margin (:mod:`sensorless.robustness`) and the
    innovation's scale read the same gain (a read-only array)."""
    key = ("kalman_gain", tuning)
    if key not in dm.memo:
        L = _kalman_gain(dm, tuning)
        L.setflags(write=False)
        dm.memo[key] = L
    return dm.memo[key]


def _kalman_gain(dm: DiscreteModel, tuning: KalmanTuning) -> np.ndarray:
    h, nx = dm.h, dm.nx
    Gw = dm.Gam[:, 2:] / h  # noise held over the step -> discrete covariance below
    t = tuning
    w2 = np.array([t.w_motor] + [t.w_load] * dm.model.n + [t.w_dm, t.w_ext]) ** 2
    Qd = fixed_linalg.matmul(Gw * w2[None, :], Gw.T) * h  # white noise of intensity w^2
    C = np.zeros((1, nx))
    C[0, 0] = 1.0
    R = _count_variance(t)
    P = _prior_covariance(dm.Phi, C, Qd, R)
    return P[:, 0] / (float(P[0, 0]) + R)  # P C' / (C P C' + R), C = e_0'


def innovation_sigma(dm: DiscreteModel, tuning: KalmanTuning) -> float:
    """The innovation's standard deviation (rad) the noise model ``tuning`` expects on
    ``dm``: ``sqrt(C P C' + R) = sqrt(R / (1 - L_0))``, ``P`` the a-priori covariance."""
    return math.sqrt(_count_variance(tuning) / (1.0 - float(kalman_gain(dm, tuning)[0])))


def _count_variance(tuning: KalmanTuning) -> float:
    """The measurement's variance (rad^2): the count's ``q^2/12``, or ``sigma_angle^2``
    with an ideal encoder."""
    if tuning.encoder_cpr > 0:
        q = 2.0 * math.pi / tuning.encoder_cpr
        return q * q / 12.0
    return tuning.sigma_angle * tuning.sigma_angle


class KalmanChainObserver:
    """Steady-state Kalman filter of the identified chain, corrected by the count angle.

    Args:
        dm: the discretised identified model (its ``t_leak`` must be the tuning's).
        tuning: noise model.
        initial_angle: the angle (rad) of every body when the observer starts (at rest).
        use_measured_current: drive the model, over the step just ended, with the current
            the identified loop (``model.current_bandwidth``) makes of the commands,
            corrected by the measured ``i_a`` (it includes the current loop and the
            limit), instead of the command.
    """

    def __init__(self, dm: DiscreteModel, tuning: KalmanTuning, initial_angle: float = 0.0,
                 use_measured_current: bool = False) -> None:
        if dm.t_leak != tuning.t_leak:
            raise ParameterError("t_leak", tuning.t_leak, f"the model was discretised with {dm.t_leak}")
        self.tuning, self.dm = tuning, dm
        self.model = dm.model
        self.use_measured_current = bool(use_measured_current)
        self.current = CurrentLoopModel(self.model.current_bandwidth, dm.h, tuning.t_bias)
        m, nc, nx = dm.m, dm.nc, dm.nx
        self.m, self.nc, self.nx = m, nc, nx
        self.Phi = dm.Phi
        self.Gam_u = dm.Gam[:, :2].copy()
        #: the model drives the chain with the current's rise within each step
        #: (:attr:`~sensorless.model.DiscreteModel.gam_lag`): measured-current mode behind
        #: a current loop that is not ideal
        self.lag = self.use_measured_current and self.model.current_bandwidth > 0.0
        self.q = 2.0 * math.pi / tuning.encoder_cpr if tuning.encoder_cpr > 0 else 0.0
        self.L = kalman_gain(dm, tuning)
        # per step: x_next = Phi x + Gam_u [i, tau], one fixed-order sum per row.  Phi x
        # is computed once per step: with the command for the prediction handed to the
        # law, and (measured-current mode) with the measured current at the next step.
        self._phi = fixed_linalg.matvec(self.Phi, "kalman_phi")
        self._add_u = fixed_linalg.add_matvec(self.Gam_u, "kalman_add_u")
        # [u, tau, i0 - u]: the held command, the known torque, the current's decaying part
        self._add_u_lag = (fixed_linalg.add_matvec(np.column_stack([self.Gam_u, dm.gam_lag]),
                                                   "kalman_add_u_lag") if self.lag else None)
        self._phi_x_post: list[float] | None = None  # Phi x_post, cached
        # x = x_pred + L nu, row by row xp_r + L_r nu (the same two operations)
        self._update = fixed_linalg.add_matvec(self.L[:, None], "kalman_update")
        # a priori estimate at the current sample: at rest, the chain deflected by the
        # identified load torque, which is the external torque's start value
        x0 = np.zeros(nx)
        x0[:m] = float(initial_angle) + self.model.deflection(self.model.tau_load)
        x0[nc + 1] = self.model.tau_load
        self.x_pred: list[float] = x0.tolist()
        self.innovation = 0.0
        self.x_post: list[float] | None = None  # filtered state (measured-current mode)
        self.tau_known_prev = 0.0

    @classmethod
    def for_model(cls, model: IdentifiedModel, h: float, tuning: KalmanTuning | None = None,
                  **kw: Any) -> "KalmanChainObserver":
        """The observer of ``model`` at sample time ``h`` (s), discretised here."""
        tuning = tuning if tuning is not None else KalmanTuning()
        return cls(DiscreteModel(model, h, tuning.t_leak), tuning, **kw)

    def step(self, s: Sample, i_applied: float, tau_known: float = 0.0) -> ChainEstimates:
        """One sample: measurements ``s``, the command (A) the plant applies over
        ``[t_k, t_{k+1}]`` and the known motor torque (N m) over that step.

        With ``use_measured_current`` the time update to ``t_k`` is made now, with the
        current model's current at ``t_k``, corrected by the current measured there
        (``s.i_a``: it includes the current loop's lag and the limit), instead of the
        command given for the step; the prediction for ``t_{k+1}`` handed to the law
        still uses the command (nothing else is known of the coming step)."""
        if self.use_measured_current and self.x_post is not None:
            px = self._phi_x_post if self._phi_x_post is not None else self._phi(self.x_post)
            if self._add_u_lag is not None:
                # over the step just ended: from the model's current at its start to the
                # command, plus the measured current's slow deviation
                i0, u0 = self.current.i_end, self.current.u_prev
                self.current.current(s.i_a)
                self.x_pred = self._add_u_lag(px, (u0 + self.current.bias, self.tau_known_prev, i0 - u0))
            else:
                self.x_pred = self._add_u(px, self.current.current(s.i_a), self.tau_known_prev)
        y = s.theta_m + 0.5 * self.q  # count angle is floor(theta/q) q: centre it
        nu = y - self.x_pred[0]
        self.innovation = nu
        x = self._update(self.x_pred, nu)
        px = self._phi(x)
        if self._add_u_lag is not None:  # from the current now to the command
            x_next = self._add_u_lag(px, (i_applied, tau_known, self.current.i_end - i_applied))
        else:
            x_next = self._add_u(px, i_applied, tau_known)
        if self.use_measured_current:
            self.current.command(i_applied)
            self.x_post, self.tau_known_prev = x, float(tau_known)
            self._phi_x_post = px
        else:
            self.x_pred = x_next
        m, nc = self.m, self.nc
        return ChainEstimates.of_lists(x[:m], x[m:nc], x[nc + 1], x[nc], x_next[:nc], s.theta_m)

    def get_state(self) -> dict[str, Any]:
        """JSON-able state (floats round-trip exactly)."""
        return {"x_pred": [float(v) for v in self.x_pred], "innovation": self.innovation,
                "x_post": None if self.x_post is None else [float(v) for v in self.x_post],
                "tau_known_prev": self.tau_known_prev, "current": self.current.get_state()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a state taken by :meth:`get_state`."""
        x = [float(v) for v in state["x_pred"]]
        if len(x) != self.nx:
            raise ParameterError("x_pred", len(x), f"must have {self.nx} entries")
        self.x_pred = x
        self.innovation = float(state["innovation"])
        self.x_post = None if state["x_post"] is None else [float(v) for v in state["x_post"]]
        self._phi_x_post = None
        self.tau_known_prev = float(state["tau_known_prev"])
        self.current.set_state(state["current"])
