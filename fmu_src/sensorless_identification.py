"""The two off-line identification experiments (paper Sec. 2.2-2.4, 4.1-4.2).

Both experiments are step-wise: the supervisor calls ``step(i_a, omega_m)`` once per
sample with the measurements of the step just ended and applies the returned current
command (A) one step later (the drive's one-step delay).  They record the raw
measurements and evaluate them in ``result()``; ``get_state``/``set_state`` carry every
recorded sample, so a restore is bit-exact.

Experiment 1, :class:`ActuatorExperiment` (actuator and friction).
    A collocated PID position loop on the motor's count angle (with rigid-body
    feed-forward) drives a velocity profile of raised-cosine ramps and plateaus at
    ``+v1, -v1, +v2, -v2`` that integrates to zero, so the run ends at rest at angle 0.
    On each plateau the loads move with the motor, and the mean current is the friction
    current ``i_c sign(v) + i_b v`` (A; the spring torque averages to the loads' momentum
    change over the window, which is small).  Between plateaus the total momentum
    changes by ``(J_m_nom + sum J) dv``, which equals ``k_t`` times the time integral of
    the current minus the friction current: this gives ``k_t`` without any compliance
    bias (the windows are steady-state plateaus, not a sine).

Experiment 2, :class:`ChainExperiment` (stiffness and damping, Eq. 10-15).
    The same motor loop tracks a drift velocity (forward, then backward, so the run ends
    at angle 0) plus a Fourier-synthesised multi-sine with lines ``l f0``,
    ``l = 1..5`` where ``f0`` is ``f_init`` rounded so that one period is a whole number
    of samples.  With the paper's ``f_init = 1`` rad/s the lines are 1..5 rad/s: below
    the paper's 4-6 rad/s limit of the rigid assumption (Fig. 5) and well below the
    rig's first mode (16.8 rad/s).  The controller does not know ``k``; the user must
    keep ``5 f_init`` below about 0.6x the first mode.  The drift keeps the motor from
    reversing, so Coulomb friction is a constant torque, off the lines.  Over one whole
    period per direction the current's and angle's spectra at the lines satisfy
    ``k_t I = Z(jw) Theta`` with ``Z`` the exact driving-point impedance of motor plus
    load chain; a least-squares fit gives ``k``, ``B`` and a torque scale (-> ``k_t``).
    The paper's rigid-motion regression (Eq. 10-15, with ``c1, c2`` in the same linear
    least squares and the ``gamma`` correction of NOTES.md) runs on the same data for
    comparison.  ``excitation="sine"`` runs the paper's single sine at ``f0`` instead
    (then the torque scale cannot be separated from ``k`` and is held at experiment 1's).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter
from scipy.stats import t as student_t

from flexdrive_common.chain import chain_matrices
from flexdrive_common.errors import ParameterError, require_non_negative, require_positive
from fmu_src.sensorless_config import MULTISINE_LINES, ControllerConfig
from fmu_src.sensorless_dob import CountAngle, FirstOrderLag, ReflectedTorqueObserver
from fmu_src.sensorless_model import IdentifiedModel

# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class ActuatorEstimate:
    """Result of experiment 1 (SI units).

    Attributes:
        k_t: torque constant (N m/A) from the momentum change between plateaus with the
            known total inertia ``J_m_nom + sum J`` (bias ~ the relative error of J_m_nom
            times J_m/J_total).
        i_coulomb: Coulomb friction as the current that balances it (A).
        i_visc: viscous friction as current per speed (A s/rad).
        tau_coulomb: Coulomb friction torque ``k_t i_coulomb`` (N m).
        b_visc: viscous friction ``k_t i_visc`` (N m s/rad).
        plateau_speeds, plateau_currents: mean motor speed (rad/s) and mean current (A)
            over each plateau window (the data of the friction fit).
    """

    k_t: float
    i_coulomb: float
    i_visc: float
    tau_coulomb: float
    b_visc: float
    plateau_speeds: tuple[float, ...] = ()
    plateau_currents: tuple[float, ...] = ()

    def friction_current(self, omega: float) -> float:
        """Friction at speed ``omega`` (rad/s) as current (A); 0 at rest."""
        if omega == 0.0:
            return 0.0
        return math.copysign(self.i_coulomb, omega) + self.i_visc * omega

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["plateau_speeds"] = list(self.plateau_speeds)
        d["plateau_currents"] = list(self.plateau_currents)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ActuatorEstimate":
        return cls(**{**d, "plateau_speeds": tuple(d["plateau_speeds"]),
                      "plateau_currents": tuple(d["plateau_currents"])})


@dataclass(frozen=True)
class ChainEstimate:
    """Result of experiment 2 (SI units; ``*_ci`` are 95 % half-widths).

    Attributes:
        k_hat, k_ci: stiffness (N m/rad) from the driving-point impedance fit.
        B_hat, B_ci: damping (N m s/rad) from the same fit (poorly determined: see NOTES).
        torque_scale: true torque per torque computed with experiment 1's ``k_t``
            (1 = experiment 1 was right); ``k_t_hat = k_t_exp1 * torque_scale``.
        torque_scale_ci: its 95 % half-width.
        k_t_hat: the torque constant the controller should use (N m/A).
        k_hat_paper, k_ci_paper, B_hat_paper, B_ci_paper: the paper's Eq. (15) with the
            ``gamma`` correction (NOTES.md).
        k_hat_paper_raw: the paper's Eq. (15) as printed (no correction; ~k/gamma).
        gamma: ``sum_j S_j^2 / S_1^2`` of the known inertias.
        lines: excitation lines (rad/s).
        rms_residual: RMS torque residual of the impedance fit (N m).
    """

    k_hat: float
    k_ci: float
    B_hat: float
    B_ci: float
    torque_scale: float
    torque_scale_ci: float
    k_t_hat: float
    k_hat_paper: float
    k_ci_paper: float
    B_hat_paper: float
    B_ci_paper: float
    k_hat_paper_raw: float
    gamma: float
    lines: tuple[float, ...]
    rms_residual: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["lines"] = list(self.lines)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ChainEstimate":
        return cls(**{**d, "lines": tuple(d["lines"])})


# ----------------------------------------------------------------------------- physics helpers


def stiffness_gamma(J: Sequence[float]) -> float:
    """``gamma = sum_j S_j^2 / S_1^2``, ``S_j = sum_{i>=j} J_i`` (NOTES.md: the paper's
    Eq. (15) returns ``k / gamma`` for ``n > 1`` loads)."""
    S = np.cumsum(np.asarray(J, dtype=float)[::-1])[::-1]
    return float(np.sum(S ** 2) / S[0] ** 2)


def driving_point_impedance(w: np.ndarray, J_m: float, J: Sequence[float], k: float,
                            B: float, b_visc: float = 0.0) -> np.ndarray:
    """Motor torque per motor angle (N m/rad) at frequencies ``w`` (rad/s): the Schur
    complement of the chain's dynamic stiffness ``-w^2 M + j w D + K`` (Eq. 1) onto the
    motor coordinate.  With ``J_m = b_visc = 0`` it is the load chain's
    ``tau_ref / theta_m``."""
    M, D, K = chain_matrices(J_m, J, k, B, b_visc)
    w = np.asarray(w, dtype=float)[:, None, None]
    Z = -w * w * M + 1j * w * D + K  # (nw, n+1, n+1)
    x = np.linalg.solve(Z[:, 1:, 1:], Z[:, 1:, :1])[..., 0]
    return Z[:, 0, 0] - np.einsum("fi,fi->f", Z[:, 0, 1:], x)


def _ramp(tau: float, T: float) -> tuple[float, float, float]:
    """Raised-cosine blend 0 -> 1 over ``T`` s: value, first and second derivative."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= T:
        return 1.0, 0.0, 0.0
    a = math.pi / T
    return 0.5 * (1.0 - math.cos(a * tau)), 0.5 * a * math.sin(a * tau), 0.5 * a * a * math.cos(a * tau)


class _VelocityProfile:
    """Piecewise motor velocity: smooth ramps between levels, plateaus between.

    ``segments`` = [(duration s, v_start, v_end)]; the position is the exact integral.
    ``cycloidal``: ramps whose acceleration is a ``sin^2`` pulse (continuous jerk; its
    spectrum falls as ``w^-3``, so the chain's modes ring about 3x less at 30 rad/s than
    after a raised-cosine ramp, whose acceleration is a half-sine).
    """

    def __init__(self, segments: Sequence[tuple[float, float, float]],
                 cycloidal: bool = False) -> None:
        self.segments = [(float(T), float(u), float(w)) for T, u, w in segments]
        self.cycloidal = bool(cycloidal)
        self.starts: list[float] = []
        self.pos0: list[float] = []
        t = p = 0.0
        for T, u, w in self.segments:
            self.starts.append(t)
            self.pos0.append(p)
            t += T
            p += 0.5 * (u + w) * T  # both blends are odd about their middle
        self.duration = t

    def at(self, t: float) -> tuple[float, float, float]:
        """Position (rad), velocity (rad/s), acceleration (rad/s^2) at ``t``."""
        if t >= self.duration:
            T, u, w = self.segments[-1]
            return self.pos0[-1] + 0.5 * (u + w) * T + w * (t - self.duration), w, 0.0
        i = max(0, int(np.searchsorted(self.starts, t, side="right")) - 1)
        T, u, w = self.segments[i]
        tau = t - self.starts[i]
        if u == w:
            return self.pos0[i] + u * tau, u, 0.0
        if self.cycloidal:
            # r = tau/T - sin(2 pi tau/T)/(2 pi)
            c = 2.0 * math.pi / T
            r = tau / T - math.sin(c * tau) / (2.0 * math.pi)
            dr = (1.0 - math.cos(c * tau)) / T
            R = tau * tau / (2.0 * T) + (math.cos(c * tau) - 1.0) / (c * 2.0 * math.pi)
        else:
            # r = (1 - cos(pi tau/T))/2
            a = math.pi / T
            r, dr, _ = _ramp(tau, T)
            R = 0.5 * (tau - math.sin(a * tau) / a)
        return self.pos0[i] + u * tau + (w - u) * R, u + (w - u) * r, (w - u) * dr


class _MotorLoop:
    """Collocated PID on the motor's count angle with rigid-body feed-forward.

    Torque command ``J_ff a_ref + kp e + kd (w_ref - w_f) + ki int e + friction ff``,
    divided by ``k_t`` (A).  ``w_f`` is ``omega_m`` through a first-order lag at
    ``g_vel`` (the count-difference velocity is quantised).  Collocated PD is passive, so
    the loop is stable for any chain; ``kd`` near ``sqrt(k J_1)`` damps the modes.
    The tracking accuracy does not matter for identification: only the measurements do.
    """

    def __init__(self, J_ff: float, k_t: float, h: float, wn: float = 2.0,
                 kd: float = 5e-3, g_vel: float = 300.0, i_max: float = 2.0) -> None:
        self.J_ff, self.k_t, self.h, self.i_max = J_ff, k_t, h, i_max
        self.kp = J_ff * wn * wn
        self.kd = kd
        self.ki = self.kp * 0.5
        self.angle = CountAngle()
        self.vel = FirstOrderLag(g_vel, h)
        self.integ = 0.0

    def step(self, omega_m: float, ref: tuple[float, float, float], tau_ff: float = 0.0) -> float:
        """One sample: measured velocity (rad/s), reference (rad, rad/s, rad/s^2) and an
        extra feed-forward torque (N m); returns the current command (A)."""
        th = self.angle.step(omega_m, self.h)
        wf = self.vel.step(omega_m)
        e = ref[0] - th
        self.integ += self.h * e
        tau = (self.J_ff * ref[2] + self.kp * e + self.kd * (ref[1] - wf)
               + self.ki * self.integ + tau_ff)
        i = tau / self.k_t
        return max(-self.i_max, min(self.i_max, i))

    def get_state(self) -> dict[str, Any]:
        return {"angle": self.angle.get_state(), "vel": self.vel.get_state(), "integ": self.integ}

    def set_state(self, s: dict[str, Any]) -> None:
        self.angle.set_state(s["angle"])
        self.vel.set_state(s["vel"])
        self.integ = float(s["integ"])


def _ols(A: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear least squares with 95 % half-widths from the covariance ``s^2 (A'A)^-1``."""
    x, *_ = np.linalg.lstsq(A, y, rcond=None)
    dof = max(1, A.shape[0] - A.shape[1])
    s2 = float(np.sum((y - A @ x) ** 2)) / dof
    cov = s2 * np.linalg.pinv(A.T @ A)
    return x, student_t.ppf(0.975, dof) * np.sqrt(np.maximum(np.diag(cov), 0.0))


# ----------------------------------------------------------------------------- experiment 1


class _Experiment:
    """What both experiments share: ``n_steps`` samples of ``h`` s, counted by ``k``."""

    n_steps: int
    h: float
    k: int

    @property
    def duration(self) -> float:
        """Simulated duration (s)."""
        return self.n_steps * self.h

    @property
    def done(self) -> bool:
        """All samples taken."""
        return self.k >= self.n_steps


class ActuatorExperiment(_Experiment):
    """Experiment 1: friction and torque constant from the motor's own measurements.

    Args:
        cfg: the controller configuration (nominal ``J_m_nom``, ``k_t_nom``, known ``J``).
        speeds: the two plateau speeds (rad/s), each run in both directions.
        t_ramp, t_plateau, t_window: ramp and plateau durations and the averaging window
            at the end of each plateau (s).
        t_rest, t_final: rest before the first ramp and after the last (s).
        cycloidal: cycloidal ramps (less ringing) instead of raised-cosine ones.
    """

    def __init__(self, cfg: ControllerConfig, speeds: tuple[float, float] = (2.0, 6.0),
                 t_ramp: float = 0.8, t_plateau: float = 1.1, t_window: float = 0.75,
                 t_rest: float = 0.3, t_final: float = 1.2, cycloidal: bool = True) -> None:
        cfg.validate()
        for name, val in (("t_ramp", t_ramp), ("t_plateau", t_plateau), ("t_window", t_window)):
            require_positive(name, val)
        if not (len(speeds) == 2 and 0.0 < speeds[0] < speeds[1]):
            raise ParameterError("speeds", speeds, "two speeds, 0 < v1 < v2")
        if not t_window <= t_plateau:
            raise ParameterError("t_window", t_window, "must not exceed t_plateau")
        self.cfg = cfg
        self.h = cfg.sample_time
        v1, v2 = float(speeds[0]), float(speeds[1])
        seg = [(t_rest, 0.0, 0.0), (t_ramp, 0.0, v1)]
        self._plateaus: list[tuple[int, int, float]] = []  # (first, last+1 sample, speed)
        levels = [v1, -v1, v2, -v2]
        t = t_rest + t_ramp
        for i, v in enumerate(levels):
            seg.append((t_plateau, v, v))
            k1 = int(round((t + t_plateau) / self.h))
            self._plateaus.append((k1 - int(round(t_window / self.h)), k1, v))
            t += t_plateau
            nxt = levels[i + 1] if i + 1 < len(levels) else 0.0
            seg.append((t_ramp, v, nxt))
            t += t_ramp
        seg.append((t_final, 0.0, 0.0))
        self.profile = _VelocityProfile(seg, cycloidal=cycloidal)
        self.n_steps = int(round(self.profile.duration / self.h))
        self.J_total = cfg.J_m_nom + float(sum(cfg.J))
        self.loop = _MotorLoop(self.J_total, cfg.k_t_nom, self.h, i_max=cfg.i_max)
        self.k = 0
        self.i_a: list[float] = []
        self.omega_m: list[float] = []


    def step(self, i_a: float, omega_m: float) -> float:
        """Record the sample (A, rad/s) and return the current command (A)."""
        if self.k < self.n_steps:
            self.i_a.append(float(i_a))
            self.omega_m.append(float(omega_m))
        self.k += 1
        ref = self.profile.at(self.k * self.h)
        return self.loop.step(omega_m, ref)

    def reference(self, k: int) -> tuple[float, float, float]:
        """The motor reference at step ``k`` (rad, rad/s, rad/s^2)."""
        return self.profile.at(k * self.h)

    @property
    def theta_m(self) -> float:
        """The motor's count angle now (rad): pass it to the next experiment."""
        return self.loop.angle.value

    def result(self) -> ActuatorEstimate:
        """Momentum balance between averaging windows (see the module docstring).

        ``k_t i - tau_c sign(w) - b w = dP/dt`` with ``P = J_total w_m + sum J_i (w_i -
        w_m)``; averaged over a window the last term is the change of the joints'
        deflection over the window, small on the plateaus.  Between windows A and B:
        ``k_t dmean(int i) - tau_c dmean(int sign w) - b dmean(theta_m) = J_total
        dmean(w_m)``, linear in ``(k_t, tau_c, b)``.  Each plateau window is split in two
        halves, so 8 windows give 7 equations for 3 unknowns.
        """
        if not self.done:
            raise ParameterError("ActuatorExperiment", self.k, "result() before done")
        h = self.h
        i = np.asarray(self.i_a)
        w = np.asarray(self.omega_m)
        Ci = np.cumsum(i) * h
        Cs = np.cumsum(np.sign(w)) * h
        Cw = np.cumsum(w) * h  # the count angle
        wins: list[tuple[int, int]] = []
        speeds, currents = [], []
        for a, b, _ in self._plateaus:
            m = (a + b) // 2
            wins += [(a, m), (m, b)]
            speeds.append(float(np.mean(w[a:b])))
            currents.append(float(np.mean(i[a:b])))
        feats = np.array([[np.mean(Ci[a:b]), -np.mean(Cs[a:b]), -np.mean(Cw[a:b]),
                           self.J_total * np.mean(w[a:b])] for a, b in wins])
        d = feats[1:] - feats[:1]
        x, *_ = np.linalg.lstsq(d[:, :3], d[:, 3], rcond=None)
        k_t, tau_c, b_v = (float(v) for v in x)
        return ActuatorEstimate(k_t=k_t, i_coulomb=tau_c / k_t, i_visc=b_v / k_t,
                                tau_coulomb=tau_c, b_visc=b_v,
                                plateau_speeds=tuple(speeds), plateau_currents=tuple(currents))

    def get_state(self) -> dict[str, Any]:
        return {"k": self.k, "loop": self.loop.get_state(), "i_a": list(self.i_a),
                "omega_m": list(self.omega_m)}

    def set_state(self, s: dict[str, Any]) -> None:
        self.k = int(s["k"])
        self.loop.set_state(s["loop"])
        self.i_a = [float(v) for v in s["i_a"]]
        self.omega_m = [float(v) for v in s["omega_m"]]


# ----------------------------------------------------------------------------- experiment 2


class ChainExperiment(_Experiment):
    """Experiment 2: joint stiffness and damping (Eq. 10-15 and the impedance fit).

    Args:
        cfg: controller configuration (``f_init`` sets the lines, ``J`` the chain).
        actuator: experiment 1's result (friction feed-forward, DOB's ``k_t``).
        excitation: ``"multisine"`` (default, lines ``l f0``, l = 1..n_lines) or
            ``"sine"`` (the paper's single sine at ``f0``).
        n_lines: number of lines of the multi-sine.
        amplitude: motor-angle amplitude per line of the multi-sine (rad).
        sine_amplitude: motor-angle amplitude of the single sine (rad).
        drift: drift speed as a multiple of the excitation's peak speed (> 1: no reversal).
        t_ramp, t_settle: ramp and settling times (s) before each analysis period (the
            closed loop's transients leak into the lines: 1.5 s gave 0.3 % bias on k;
            2 s kept k within 0.1 % on the test plants but widened the interval to
            0.6 % on the heavier J3 = 1.2e-3 chain; 3 s keeps it below 0.5 %).
        t_final: rest at the end (s).
        cycloidal: cycloidal drift ramps (the envelope stays a raised cosine).
        theta_m0: the motor's count angle at the start (rad), e.g. where experiment 1
            ended; the reference is absolute, so the run ends at angle 0.
    """

    def __init__(self, cfg: ControllerConfig, actuator: ActuatorEstimate,
                 excitation: str = "multisine", n_lines: int = MULTISINE_LINES, amplitude: float = 0.3,
                 sine_amplitude: float = 2.0,
                 drift: float = 1.25, t_ramp: float = 1.5, t_settle: float = 3.0,
                 t_final: float = 1.0, theta_m0: float = 0.0, cycloidal: bool = False) -> None:
        cfg.validate()
        if excitation not in ("multisine", "sine"):
            raise ParameterError("excitation", excitation, "must be 'multisine' or 'sine'")
        if int(n_lines) != n_lines or n_lines < 1:
            raise ParameterError("n_lines", n_lines, "must be an integer >= 1")
        for name, val in (("amplitude", amplitude), ("sine_amplitude", sine_amplitude),
                          ("t_ramp", t_ramp)):
            require_positive(name, val)
        for name, val in (("t_settle", t_settle), ("t_final", t_final)):
            require_non_negative(name, val)
        if not drift > 1.0:
            raise ParameterError("drift", drift, "must be > 1 (the motor must not reverse)")
        self.cfg, self.act, self.excitation = cfg, actuator, excitation
        h = self.h = cfg.sample_time
        self.N0 = int(round(2.0 * math.pi / (cfg.f_init * h)))  # samples per period
        self.f0 = 2.0 * math.pi / (self.N0 * h)
        if excitation == "multisine":
            ls = np.arange(1, n_lines + 1)
            # Schroeder phases: a low crest factor of the velocity.
            ph = -math.pi * ls * (ls - 1) / n_lines
            amp = np.full(n_lines, float(amplitude))
        else:
            ls, ph, amp = np.array([1]), np.array([0.0]), np.array([float(sine_amplitude)])
        self.lines_w = ls * self.f0
        self.amp, self.phase = amp, ph
        tt = np.arange(self.N0) * h
        vel = (amp[:, None] * self.lines_w[:, None]
               * np.cos(self.lines_w[:, None] * tt + ph[:, None])).sum(axis=0)
        v_d = drift * float(np.max(np.abs(vel)))
        self.v_drift = v_d
        T1 = t_settle + self.N0 * h
        seg = [(t_ramp, 0.0, v_d), (T1, v_d, v_d), (t_ramp, v_d, -v_d), (T1, -v_d, -v_d),
               (t_ramp, -v_d, 0.0), (t_final, 0.0, 0.0)]
        self.drift_profile = _VelocityProfile(seg, cycloidal=cycloidal)
        self.t_ramp = t_ramp
        self.t_env_off = t_ramp + 2 * T1 + t_ramp  # the envelope ramps down with the drift
        k_end1 = int(round((t_ramp + T1) / h))
        k_end2 = int(round((2 * t_ramp + 2 * T1) / h))
        self.windows = [(k_end1 - self.N0, k_end1), (k_end2 - self.N0, k_end2)]
        self.n_steps = int(round(self.drift_profile.duration / h))
        self.S_total = float(sum(cfg.J))
        self.loop = _MotorLoop(cfg.J_m_nom + self.S_total, actuator.k_t, h, i_max=cfg.i_max)
        self.loop.angle.theta = float(theta_m0)
        self.theta_m0 = float(theta_m0)
        self.dob = ReflectedTorqueObserver(cfg.J_m_nom, actuator.k_t, cfg.g_dist, h)
        self.k = 0
        self.w_hat = 0.0  # rigid-motion velocity (Eq. 10, c1 = c2 = 0), end of step
        self.theta_hat_rigid = 0.0
        self.tau_ref_hat = 0.0
        self.i_a: list[float] = []
        self.omega_m: list[float] = []
        self.tau_hat: list[float] = []


    def reference(self, k: int) -> tuple[float, float, float]:
        """Motor reference at step ``k``: drift plus enveloped excitation (rad, rad/s, rad/s^2)."""
        t = k * self.h
        p, v, a = self.drift_profile.at(t)
        e_on, de_on, dde_on = _ramp(t, self.t_ramp)
        e_off, de_off, dde_off = _ramp(t - self.t_env_off, self.t_ramp)
        e, de, dde = e_on - e_off, de_on - de_off, dde_on - dde_off
        arg = self.lines_w * t + self.phase
        s = float(np.sum(self.amp * np.sin(arg)))
        ds = float(np.sum(self.amp * self.lines_w * np.cos(arg)))
        dds = float(-np.sum(self.amp * self.lines_w ** 2 * np.sin(arg)))
        return p + e * s, v + de * s + e * ds, a + dde * s + 2 * de * ds + e * dds

    def step(self, i_a: float, omega_m: float) -> float:
        """Record the sample (A, rad/s), update the DOB and the rigid-motion estimate,
        return the current command (A)."""
        tau_f = self.act.k_t * self.act.friction_current(omega_m)
        self.tau_ref_hat = self.dob.step(i_a, omega_m, tau_f)  # Eq. (8)
        # Eq. (10) with c1 = c2 = 0: trapezoidal velocity, mean-velocity angle (like omega_m).
        w_new = self.w_hat + self.h * self.tau_ref_hat / self.S_total
        self.theta_hat_rigid += 0.5 * self.h * (self.w_hat + w_new)
        self.w_hat = w_new
        if self.k < self.n_steps:
            self.i_a.append(float(i_a))
            self.omega_m.append(float(omega_m))
            self.tau_hat.append(self.tau_ref_hat)
        self.k += 1
        ref = self.reference(self.k)
        ff = self.act.k_t * self.act.friction_current(ref[1])
        return self.loop.step(omega_m, ref, ff)

    # ------------------------------------------------------------------ evaluation
    def _spectra(self, x: np.ndarray, a: int, b: int) -> np.ndarray:
        """DFT of ``x[a:b]`` at the lines (one whole period)."""
        kk = np.arange(a, b)
        E = np.exp(-1j * np.outer(self.lines_w, kk * self.h))
        return E @ x[a:b]

    def _impedance_fit(self, k_start: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray, float]:
        """Fit ``k_t I = c Z(jw; k, B) Theta`` (``c = 1/s``) at the lines over
        ``self.windows``; returns ``([k, B, s], 95 % half-widths, rms residual)``.
        ``k_start``: start value (else a grid search)."""
        i = np.asarray(self.i_a)
        w = np.asarray(self.omega_m)
        h, cfg, act = self.h, self.cfg, self.act
        lw = self.lines_w
        # i_a[k] is the current held over (t_{k-1}, t_k]: centred h/2 before the angle
        # sample t_k, so its phasor is the DFT times exp(+j w h/2).  Theta from the
        # count velocity (exact).
        zoh = np.exp(1j * lw * h / 2)
        T_list, Th_list = [], []
        for a, b in self.windows:
            key = (a, b)
            if key not in self._spec_cache:
                self._spec_cache[key] = (self._spectra(i, a, b), self._spectra(w, a, b))
            Si, Sw = self._spec_cache[key]
            T_list.append(act.k_t * Si * zoh)
            Th_list.append(Sw * h / (1.0 - np.exp(-1j * lw * h)))
        T = np.concatenate(T_list)
        Th = np.concatenate(Th_list)
        wl = np.concatenate([lw] * len(self.windows))
        fit_scale = self.excitation == "multisine"
        # The fit is T = c Z(jw; k, B) Theta, c = 1/s (computed per true torque), so
        # that no parameter value makes the residual vanish trivially (s -> 0, k -> 0).
        # Start value without k_hat_start (that is mode 2's input): a log grid over k
        # with B = 0 and c solved linearly.
        best = (math.inf, 1.0 if k_start is None else float(k_start))
        for k_try in (np.logspace(-3, 3, 121) if k_start is None else ()):
            ZT = driving_point_impedance(wl, cfg.J_m_nom, cfg.J, k_try, 0.0, act.b_visc) * Th
            c_try = float(np.real(np.vdot(ZT, T)) / np.real(np.vdot(ZT, ZT))) if fit_scale else 1.0
            cost = float(np.sum(np.abs(T - c_try * ZT) ** 2))
            if cost < best[0]:
                best = (cost, float(k_try))
        k0 = best[1]
        scale_T = float(np.max(np.abs(T)))

        def model(p: np.ndarray) -> np.ndarray:
            k, B = p[0] * k0, p[1] * 1e-5
            c = p[2] if fit_scale else 1.0
            Z = driving_point_impedance(wl, cfg.J_m_nom, cfg.J, k, B, act.b_visc)
            r = (T - c * Z * Th) / scale_T
            return np.concatenate([r.real, r.imag])

        p0 = np.array([1.0, 0.0, 1.0]) if fit_scale else np.array([1.0, 0.0])
        sol = least_squares(model, p0, method="lm", x_scale="jac")
        Jac = sol.jac
        dof = max(1, Jac.shape[0] - Jac.shape[1])
        s2 = float(np.sum(sol.fun ** 2)) / dof
        cov = s2 * np.linalg.pinv(Jac.T @ Jac)
        ci = student_t.ppf(0.975, dof) * np.sqrt(np.maximum(np.diag(cov), 0.0))
        rms = math.sqrt(float(np.mean(sol.fun ** 2))) * scale_T
        k, B = sol.x[0] * k0, sol.x[1] * 1e-5
        k_ci, B_ci = ci[0] * k0, ci[1] * 1e-5
        if fit_scale:
            c, c_ci = float(sol.x[2]), float(ci[2])
            s_hat, s_ci = 1.0 / c, c_ci / (c * c)
        else:
            s_hat, s_ci = 1.0, 0.0
        return np.array([k, B, s_hat]), np.array([k_ci, B_ci, s_ci]), rms

    def _paper_regression(self) -> tuple[np.ndarray, np.ndarray]:
        """Eq. (10)-(15): ``tau_ref_hat = k xi + B eta`` with ``c1 t + c2`` per analysis
        period in the same least squares, and a ``t^2`` term per period: a residual
        friction error ``d`` (experiment 1's, ~2e-5 N m) is a constant torque while the
        drift keeps the motor from reversing, and the double integral of Eq. (10) turns
        it into ``d t^2 / (2 sum J)`` (0.1 rad over a period, more than the deflection).  ``theta_m`` and ``omega_m`` pass through the
        DOB's low-pass so that they line up with ``tau_ref_hat`` (NOTES.md)."""
        h = self.h
        w = np.asarray(self.omega_m)
        tau = np.asarray(self.tau_hat)
        S = self.S_total
        theta_m = self.theta_m0 + np.cumsum(w) * h  # exact count angle
        a = math.exp(-self.cfg.g_dist * h)
        th_f = lfilter([1 - a], [1, -a], theta_m)
        w_f = lfilter([1 - a], [1, -a], w)
        w_end = np.cumsum(tau) * h / S
        w_mean = w_end - 0.5 * h * tau / S
        th_hat = np.cumsum(w_mean) * h
        rows, ys = [], []
        nwin = len(self.windows)
        for j, (a0, b0) in enumerate(self.windows):
            sl = slice(a0, b0)
            tt = np.arange(a0, b0) * h - a0 * h
            cols = np.zeros((b0 - a0, 2 + 3 * nwin))
            cols[:, 0] = th_f[sl] - th_hat[sl]  # xi (Eq. 12)
            cols[:, 1] = w_f[sl] - w_mean[sl]  # eta
            cols[:, 2 + 3 * j] = tt
            cols[:, 3 + 3 * j] = 1.0
            cols[:, 4 + 3 * j] = tt * tt
            rows.append(cols)
            ys.append(tau[sl])
        A = np.vstack(rows)
        y = np.concatenate(ys)
        x, ci = _ols(A, y)
        return x[:2], ci[:2]

    def result(self) -> ChainEstimate:
        """Evaluate both methods on the recorded data."""
        if not self.done:
            raise ParameterError("ChainExperiment", self.k, "result() before done")
        self._spec_cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        (k, B, s), (k_ci, B_ci, s_ci), rms = self._impedance_fit()
        # The covariance assumes white residuals; the closed loop's transients leak into
        # the lines systematically.  The two periods (forward, backward) are replicates:
        # their spread (standard error of the mean |x1 - x2| / 2, at 1.96) is added in
        # quadrature, so the interval also covers what differs between them.
        if len(self.windows) == 2:
            wins = self.windows
            per = []
            for wsel in ([wins[0]], [wins[1]]):
                self.windows = wsel
                try:
                    per.append(self._impedance_fit(k_start=k)[0])
                finally:
                    self.windows = wins
            spread = 1.96 * np.abs(per[0] - per[1]) / 2.0
            k_ci, B_ci, s_ci = (float(math.hypot(c, d)) for c, d in
                                zip((k_ci, B_ci, s_ci), spread))
        (kp, Bp), (kp_ci, Bp_ci) = self._paper_regression()
        if len(self.windows) == 2:  # replicate spread, as for the impedance fit
            wins = self.windows
            per = []
            for wsel in ([wins[0]], [wins[1]]):
                self.windows = wsel
                try:
                    per.append(self._paper_regression()[0])
                finally:
                    self.windows = wins
            spread = 1.96 * np.abs(per[0] - per[1]) / 2.0
            kp_ci, Bp_ci = float(math.hypot(kp_ci, spread[0])), float(math.hypot(Bp_ci, spread[1]))
        g = stiffness_gamma(self.cfg.J)
        return ChainEstimate(
            k_hat=float(k), k_ci=float(k_ci), B_hat=float(B), B_ci=float(B_ci),
            torque_scale=float(s), torque_scale_ci=float(s_ci),
            k_t_hat=float(self.act.k_t * s),
            k_hat_paper=float(kp * g), k_ci_paper=float(kp_ci * g),
            B_hat_paper=float(Bp), B_ci_paper=float(Bp_ci), k_hat_paper_raw=float(kp),
            gamma=g, lines=tuple(float(v) for v in self.lines_w), rms_residual=float(rms))

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, Any]:
        return {"k": self.k, "theta_m0": self.theta_m0, "loop": self.loop.get_state(),
                "dob": self.dob.get_state(), "w_hat": self.w_hat, "theta_hat_rigid": self.theta_hat_rigid,
                "tau_ref_hat": self.tau_ref_hat, "i_a": list(self.i_a),
                "omega_m": list(self.omega_m), "tau_hat": list(self.tau_hat)}

    def set_state(self, s: dict[str, Any]) -> None:
        self.k = int(s["k"])
        self.theta_m0 = float(s.get("theta_m0", self.theta_m0))
        self.loop.set_state(s["loop"])
        self.dob.set_state(s["dob"])
        self.w_hat = float(s["w_hat"])
        self.theta_hat_rigid = float(s["theta_hat_rigid"])
        self.tau_ref_hat = float(s["tau_ref_hat"])
        self.i_a = [float(v) for v in s["i_a"]]
        self.omega_m = [float(v) for v in s["omega_m"]]
        self.tau_hat = [float(v) for v in s["tau_hat"]]


# ----------------------------------------------------------------------------- identification


def identify(actuator: ActuatorEstimate, chain: ChainEstimate,
             cfg: ControllerConfig) -> IdentifiedModel:
    """The identified model: ``J_m`` nominal, ``J`` as told, ``k``, ``B`` from the
    impedance fit (``B`` clipped at 0), ``k_t`` from experiment 1 times the torque scale,
    friction from experiment 1's currents times that ``k_t``."""
    k_t = chain.k_t_hat
    return IdentifiedModel(J_m=cfg.J_m_nom, J=tuple(cfg.J), k=chain.k_hat,
                           B=max(0.0, chain.B_hat), k_t=k_t,
                           tau_coulomb=max(0.0, k_t * actuator.i_coulomb),
                           b_visc=max(0.0, k_t * actuator.i_visc))
