"""The identification's fits: pure functions of what the experiments recorded
(:class:`~sensorless.experiments.Records`), paper Sec. 2.3-2.4 and beyond.

* :func:`fit_actuator`: experiment 1's momentum balances -> ``k_t``, friction.
* :func:`fit_impedance`: experiment 2's spectra at the lines against the exact
  driving-point impedance ``Z(jw; k, B)`` with a free torque scale (the ``w^2``
  dependence separates the torque scale from the stiffness: docs/design.md, section 2.3).
* :func:`fit_paper_regression`: the paper's Eq. (10)-(15), with ``c1, c2`` in the
  same least squares, on the band below 4 rad/s the paper assumes (Fig. 5).
* :func:`fit_chain`: both, with the forward/backward replicate spread in the intervals.

Every result is the same on every CPU: no BLAS or LAPACK call (their kernels round
differently from one CPU to the next).  Sums of products are elementwise products summed
by numpy's fixed-order reductions, the least squares are
:func:`flexdrive_common.fixed_linalg.lstsq` (Householder QR in fixed order), the
impedance is the chain's Schur complement eliminated body by body, complex arithmetic
is done in real and imaginary parts (numpy's complex multiply, divide and abs, and its
``exp``, ``log`` and ``power``, have SIMD variants chosen by the CPU's features), and the
nonlinear fit is MINPACK's Levenberg-Marquardt (``least_squares(method='lm')``: its own
QR, no BLAS) on those residuals.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import butter, lfilter, sosfiltfilt
from scipy.stats import t as student_t

from flexdrive_common import fixed_math
from flexdrive_common import fixed_linalg
from flexdrive_common.chain import chain_matrices
from flexdrive_common.errors import require_identified
from sensorless.config import DriveData
from sensorless.estimates import ActuatorEstimate, ChainEstimate
from sensorless.current import fit_current_loop
from sensorless.experiments import DIRECTION_PAD_STEPS, Records
from sensorless.scales import DriveScales

Window = tuple[int, int]
#: Upper end (rad/s) of the band where the rigid-motion assumption holds (Fig. 5).
PAPER_BAND = 4.0
#: The impedance fit's unit of ``B`` on the rig (N m s/rad; the rig's B is 0.88 of it),
#: carried to a drive by its torque and time scales.
B_UNIT_RIG = 1e-5
#: 10^(1/20), the ratio of fit_impedance's start grid (a literal: the same bits everywhere)
_DECADE_20 = 1.1220184543019633


def stiffness_gamma(J: Sequence[float]) -> float:
    """``gamma = sum_j S_j^2 / S_1^2``, ``S_j = sum_{i>=j} J_i`` (dimensionless): the paper's
    Eq. (15) returns ``k / gamma`` for ``n > 1`` loads (docs/design.md, section 2.2)."""
    S = np.cumsum(np.asarray(J, dtype=float)[::-1])[::-1]
    return float(np.sum(S ** 2) / S[0] ** 2)


# Complex arithmetic in real and imaginary parts: numpy's complex multiply, divide and
# abs have SIMD variants (chosen by the CPU's features, not by OpenBLAS) that round
# differently; real multiplies, adds and divides are IEEE-exact on every CPU.
Parts = tuple[np.ndarray, np.ndarray]


def _cmul(a: Parts, b: Parts) -> Parts:
    return a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0]


def _cdiv(a: Parts, b: Parts) -> Parts:
    d = b[0] * b[0] + b[1] * b[1]
    return (a[0] * b[0] + a[1] * b[1]) / d, (a[1] * b[0] - a[0] * b[1]) / d


def _impedance_parts(w: np.ndarray, J_m: float, J: Sequence[float], k: float, B: float,
                     b_visc: float = 0.0) -> Parts:
    """:func:`driving_point_impedance` as (real, imaginary) parts."""
    M, D, K = chain_matrices(J_m, J, k, B, b_visc)
    w = np.asarray(w, dtype=float)
    n = M.shape[0]
    # Z = -w^2 M + j w D + K is tridiagonal (a chain, M diagonal): eliminate the loads
    # from the last one back, elementwise over the frequencies (no LAPACK solve)
    Y = (K[n - 1, n - 1] - w * w * M[n - 1, n - 1], w * D[n - 1, n - 1])
    for i in range(n - 2, -1, -1):
        off = (np.full_like(w, K[i, i + 1]), w * D[i, i + 1])  # Z[i, i+1] = Z[i+1, i]
        q = _cdiv(_cmul(off, off), Y)
        Y = (K[i, i] - w * w * M[i, i] - q[0], w * D[i, i] - q[1])
    return Y


def driving_point_impedance(w: np.ndarray, J_m: float, J: Sequence[float], k: float,
                            B: float, b_visc: float = 0.0) -> np.ndarray:
    """Motor torque per motor angle (N m/rad) at ``w`` (rad/s): the Schur complement of
    the chain's dynamic stiffness ``-w^2 M + j w D + K`` (Eq. 1) onto the motor."""
    re, im = _impedance_parts(w, J_m, J, k, B, b_visc)
    return re + 1j * im


def ols(A: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear least squares with 95 % half-widths from the covariance ``s^2 (A'A)^-1``."""
    x, AtA_inv = fixed_linalg.lstsq(A, y)
    dof = max(1, A.shape[0] - A.shape[1])
    s2 = float(np.sum((y - fixed_linalg.matmul(A, x)) ** 2)) / dof
    cov = s2 * AtA_inv
    return x, student_t.ppf(0.975, dof) * np.sqrt(np.maximum(np.diag(cov), 0.0))


def half_widths(jac: np.ndarray, fun: np.ndarray) -> np.ndarray:
    """95 % half-widths of a nonlinear least-squares fit from its Jacobian ``jac`` and
    residual ``fun`` at the solution (``s^2 (J'J)^-1``).  A parameter whose column is
    exactly zero (the residual does not move with it at all: lines so far below the
    first mode that k changes nothing the doubles hold) is undetermined: an infinite
    half-width, so the band's rule moves on (not an error); the others' from the
    columns that do move."""
    dof = max(1, jac.shape[0] - jac.shape[1])
    live = [i for i in range(jac.shape[1]) if np.any(jac[:, i])]
    ci = np.full(jac.shape[1], math.inf)
    if live:
        cov = (float(np.sum(fun ** 2)) / dof
               * fixed_linalg.lstsq(jac[:, live], np.zeros(jac.shape[0]))[1])
        ci[live] = student_t.ppf(0.975, dof) * np.sqrt(np.maximum(np.diag(cov), 0.0))
    return ci


def fit_actuator(rec: Records, plateaus: Sequence[tuple[int, int, float]],
                 J_total: float) -> ActuatorEstimate:
    """Momentum balance between averaging windows of experiment 1.

    ``k_t i - tau_c sign(w) - b w + tau_L = dP/dt`` with ``P = J_total w_m + sum J_i (w_i -
    w_m)`` and ``tau_L`` an unknown constant torque on the load side (gravity on an arm,
    a belt's preload: it does not flip with the direction, Coulomb friction does);
    averaged over a plateau window the last term of ``P`` is small.  Between windows A
    and B: ``k_t dmean(int i) - tau_c dmean(int sign w) - b dmean(theta_m) + tau_L dmean(t)
    = J_total dmean(w_m)``, linear in ``(k_t, tau_c, b, tau_L)``.  Each plateau window is
    split in two halves: 8 windows, 7 equations for 4 unknowns.  A Coulomb torque on the
    loads flips with the common motion: it is found in ``tau_c``.  The current loop's
    bandwidth and the sensor's noise: :func:`~sensorless.current.fit_current_loop` on the
    same run's commands and measured currents.
    """
    h, i, w = rec.h, rec.i_a, rec.omega_m
    Ci, Cw = np.cumsum(i) * h, np.cumsum(w) * h
    # The direction of motion from the count angle over +-25 ms, not the sign of each
    # step's count difference: with a coarse encoder a slow motor crosses no count in
    # most steps (2 rad/s at 2000 counts: 0.6 counts per step), and sign(omega_m) = 0
    # there read as standing still (Coulomb friction came out 2.4x too high).
    pad = DIRECTION_PAD_STEPS
    theta = np.concatenate((np.full(pad, Cw[0]), Cw, np.full(pad, Cw[-1])))
    Cs = np.cumsum(np.sign(theta[2 * pad:] - theta[:-2 * pad])) * h
    t = np.arange(1, len(i) + 1) * h
    wins: list[Window] = []
    speeds, currents = [], []
    for a, b, _ in plateaus:
        m = (a + b) // 2
        wins += [(a, m), (m, b)]
        speeds.append(float(np.mean(w[a:b])))
        currents.append(float(np.mean(i[a:b])))
    feats = np.array([[np.mean(Ci[a:b]), -np.mean(Cs[a:b]), -np.mean(Cw[a:b]), np.mean(t[a:b]),
                       J_total * np.mean(w[a:b])] for a, b in wins])
    d = feats[1:] - feats[:1]
    x, ci = ols(d[:, :4], d[:, 4])
    k_t, tau_c, b_v, tau_L = (float(v) for v in x)
    require_identified("k_t", k_t, "N m/A", True,
                       "experiment 1 (friction, torque constant) does not fit this drive")
    loop = fit_current_loop(rec.i_ref, i, h)
    return ActuatorEstimate(current_bandwidth=loop.bandwidth, current_noise=loop.noise,
                            k_t=k_t, i_coulomb=tau_c / k_t, i_visc=b_v / k_t,
                            tau_coulomb=tau_c, b_visc=b_v, tau_load=tau_L,
                            tau_load_ci=float(ci[3]),
                            plateau_speeds=tuple(speeds), plateau_currents=tuple(currents))


def line_spectra(rec: Records, windows: Sequence[Window], lines: np.ndarray,
                 k_t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Motor torque ``T`` and angle ``Theta`` phasors at the lines over each window, and
    the lines repeated (concatenated over windows).  ``i_a[k]`` is held over
    ``(t_{k-1}, t_k]``: centred ``h/2`` before the angle sample, hence ``exp(+j w h/2)``;
    ``Theta`` from the count velocity, ``Omega h / (1 - exp(-j w h))`` (exact)."""
    (Tr, Ti), (Hr, Hi) = _line_spectra_parts(rec, windows, lines, k_t)
    return Tr + 1j * Ti, Hr + 1j * Hi, np.concatenate([lines] * len(windows))


def _line_spectra_parts(rec: Records, windows: Sequence[Window], lines: np.ndarray,
                        k_t: float) -> tuple[Parts, Parts]:
    """:func:`line_spectra`'s ``T`` and ``Theta`` as (real, imaginary) parts."""
    h = rec.h
    lines = np.asarray(lines, dtype=float)
    # sin and cos by fixed_math: numpy's float64 sin/cos call libm, which differs between CPUs
    sh, ch = fixed_math.sincos_array(lines * h / 2)
    s1, c1 = fixed_math.sincos_array(lines * h)
    zoh = (ch, sh)
    den = (1.0 - c1, s1)  # 1 - exp(-j w h)
    T: list[Parts] = []
    Th: list[Parts] = []
    # the current that moves the chain: without a Coulomb friction that flips on the lines
    i_chain = rec.i_a - rec.i_coulomb if rec.i_coulomb.size else rec.i_a
    for a, b in windows:
        arg = np.outer(lines, np.arange(a, b) * h)
        s, c = fixed_math.sincos_array(arg)  # exp(-j arg) = c - j s
        # sums of elementwise products (E @ x would be a BLAS product)
        i_a, w_m = i_chain[None, a:b], rec.omega_m[None, a:b]
        Ti = _cmul((k_t * np.sum(c * i_a, axis=1), -(k_t * np.sum(s * i_a, axis=1))), zoh)
        Tw = _cdiv((np.sum(c * w_m, axis=1) * h, -np.sum(s * w_m, axis=1) * h), den)
        T.append(Ti)
        Th.append(Tw)
    return ((np.concatenate([t[0] for t in T]), np.concatenate([t[1] for t in T])),
            (np.concatenate([t[0] for t in Th]), np.concatenate([t[1] for t in Th])))


def fit_impedance(T: np.ndarray, Th: np.ndarray, wl: np.ndarray, drive: DriveData,
                  b_visc: float, fit_scale: bool, k_start: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """Fit ``T = c Z(jw; k, B) Theta`` (``c = 1/s``, ``s`` the torque scale); returns
    ``([k, B, s], 95 % half-widths, rms residual in N m)``.  Without ``k_start`` a
    log grid over ``k`` (B = 0, ``c`` solved linearly) gives the start value: the
    controller does not know ``k`` before this fit."""
    Tp = (np.real(T).astype(float), np.imag(T).astype(float))
    Hp = (np.real(Th).astype(float), np.imag(Th).astype(float))
    best = (math.inf, 1.0 if k_start is None else float(k_start))
    # the log grid 1e-3 .. 1e3 N m/rad on the rig, in the drive's torque scale
    # (sensorless.scales), 20 points a decade, as a geometric sequence of exact
    # products (numpy's power, and libm's pow, have CPU-specific variants)
    scales = DriveScales.of(drive)
    grid = [1e-3 * scales.factor(torque=1)]
    for _ in range(120 if k_start is None else 0):
        grid.append(grid[-1] * _DECADE_20)
    grid = grid if k_start is None else []
    for k_try in grid:
        ZT = _cmul(_impedance_parts(wl, drive.J_m_nom, drive.J, k_try, 0.0, b_visc), Hp)
        c_try = (float(np.sum(ZT[0] * Tp[0] + ZT[1] * Tp[1]) / np.sum(ZT[0] * ZT[0] + ZT[1] * ZT[1]))
                 if fit_scale else 1.0)
        er, ei = Tp[0] - c_try * ZT[0], Tp[1] - c_try * ZT[1]
        cost = float(np.sum(er * er + ei * ei))
        if cost < best[0]:
            best = (cost, float(k_try))
    k0 = best[1]
    scale_T = float(np.sqrt(np.max(Tp[0] * Tp[0] + Tp[1] * Tp[1])))
    B_unit = B_UNIT_RIG * scales.factor(torque=1, time=1)  # the fit's unit of B (N m s/rad)

    def residual(p: np.ndarray) -> np.ndarray:
        c = p[2] if fit_scale else 1.0
        ZH = _cmul(_impedance_parts(wl, drive.J_m_nom, drive.J, p[0] * k0, p[1] * B_unit, b_visc), Hp)
        return np.concatenate([(Tp[0] - c * ZH[0]) / scale_T, (Tp[1] - c * ZH[1]) / scale_T])

    sol = least_squares(residual, np.array([1.0, 0.0, 1.0] if fit_scale else [1.0, 0.0]),
                        method="lm", x_scale="jac")
    ci = half_widths(sol.jac, sol.fun)
    rms = math.sqrt(float(np.mean(sol.fun ** 2))) * scale_T
    if fit_scale:
        c, c_ci = float(sol.x[2]), float(ci[2])
        s_hat, s_ci = 1.0 / c, c_ci / (c * c)
    else:
        s_hat, s_ci = 1.0, 0.0
    return (np.array([sol.x[0] * k0, sol.x[1] * B_unit, s_hat]),
            np.array([ci[0] * k0, ci[1] * B_unit, s_ci]), rms)


def told_stiffness(wl: np.ndarray, J_m: float, J: Sequence[float], k: float, B: float,
                   b_visc: float, drive: DriveData) -> float:
    """The stiffness (N m/rad) the impedance fit finds on a plant told only ``drive``'s
    inertias, without noise: :func:`fit_impedance` on the exact driving-point impedance
    of the true chain (``J_m``, ``J``, ``k``, ``B``, ``b_visc``) at the lines ``wl``
    (rad/s), with the torque scale free as in experiment 2.  A plant scaled as a whole
    is invisible from the motor (tests/test_identification.py), so this, not the true
    ``k``, is what ``k_hat`` can reach: the benchmark and the tests measure the
    identification's own error against it."""
    Z = driving_point_impedance(wl, J_m, J, k, B, b_visc)
    return float(fit_impedance(Z, np.ones_like(Z), wl, drive, b_visc, True)[0][0])


def fit_paper_regression(rec: Records, windows: Sequence[Window], J: Sequence[float],
                         g_dist: float, band: float | None = PAPER_BAND
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (10)-(15): ``tau_ref_hat = k xi + B eta`` with ``c1 t + c2`` per window in the
    same least squares, and a ``t^2`` term per window (a residual friction error ``d`` is
    a constant torque while the drift keeps the motor from reversing; Eq. 10's double
    integral turns it into ``d t^2 / (2 sum J)``).  ``theta_m``, ``omega_m`` pass through
    the DOB's low-pass to line up with ``tau_ref_hat`` (docs/design.md, section 3.1).  ``band`` (rad/s):
    every signal is low-passed there first (zero-phase Butterworth, order 4), the band
    the paper assumes rigid (Fig. 5); None: the whole record.  Returns ``([k, B],
    half-widths)``, ``k`` as printed (``~k/gamma``)."""
    h, w, tau = rec.h, rec.omega_m, rec.tau_hat
    S = float(sum(J))
    theta_m = rec.theta_m0 + np.cumsum(w) * h  # exact count angle
    a = fixed_math.exp(-g_dist * h)
    th_f = lfilter([1 - a], [1, -a], theta_m)
    w_f = lfilter([1 - a], [1, -a], w)
    w_end = np.cumsum(tau) * h / S
    w_mean = w_end - 0.5 * h * tau / S
    th_hat = np.cumsum(w_mean) * h
    xi, eta = th_f - th_hat, w_f - w_mean  # Eq. (12)
    if band is not None:
        # linear, so applying one filter to every signal keeps Eq. (13) exact
        sos = butter(4, band * h / math.pi, output="sos")
        xi, eta, tau = (sosfiltfilt(sos, v) for v in (xi, eta, tau))
    rows, ys = [], []
    nwin = len(windows)
    for j, (a0, b0) in enumerate(windows):
        tt = np.arange(b0 - a0) * h
        cols = np.zeros((b0 - a0, 2 + 3 * nwin))
        cols[:, 0], cols[:, 1] = xi[a0:b0], eta[a0:b0]
        cols[:, 2 + 3 * j], cols[:, 3 + 3 * j], cols[:, 4 + 3 * j] = tt, 1.0, tt * tt
        rows.append(cols)
        ys.append(tau[a0:b0])
    x, ci = ols(np.vstack(rows), np.concatenate(ys))
    return x[:2], ci[:2]


def _with_spread(ci: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The covariance assumes white residuals; the closed loop's transients leak into the
    lines systematically.  The forward and backward periods are replicates: their spread
    (``1.96 |a - b| / 2``) is added in quadrature."""
    d = 1.96 * np.abs(a - b) / 2.0
    return np.sqrt(ci * ci + d * d)


def fit_chain(rec: Records, windows: Sequence[Window], lines: np.ndarray, drive: DriveData,
              actuator: ActuatorEstimate, g_dist: float, multisine: bool) -> ChainEstimate:
    """Both fits of experiment 2 (the impedance fit; Eq. 15 for comparison), with
    intervals that include the forward/backward spread.  With the single sine the
    torque scale cannot be separated from ``k``: it is held at experiment 1's."""
    T, Th, wl = line_spectra(rec, windows, lines, actuator.k_t)
    x, ci, rms = fit_impedance(T, Th, wl, drive, actuator.b_visc, multisine)
    nl = len(lines)
    per = [fit_impedance(T[j * nl:(j + 1) * nl], Th[j * nl:(j + 1) * nl], lines, drive,
                         actuator.b_visc, multisine, k_start=x[0])[0]
           for j in range(len(windows))]
    if len(per) == 2:
        ci = _with_spread(ci, per[0], per[1])
    band = PAPER_BAND if lines.max() > PAPER_BAND else None
    kp, kp_ci = fit_paper_regression(rec, windows, drive.J, g_dist, band)
    perp = [fit_paper_regression(rec, [wdw], drive.J, g_dist, band)[0] for wdw in windows]
    if len(perp) == 2:
        kp_ci = _with_spread(kp_ci, perp[0], perp[1])
    g = stiffness_gamma(drive.J)
    return ChainEstimate(
        k_hat=float(x[0]), k_ci=float(ci[0]), B_hat=float(x[1]), B_ci=float(ci[1]),
        torque_scale=float(x[2]), torque_scale_ci=float(ci[2]),
        k_t_hat=float(actuator.k_t * x[2]),
        k_hat_paper=float(kp[0] * g), k_ci_paper=float(kp_ci[0] * g),
        B_hat_paper=float(kp[1]), B_ci_paper=float(kp_ci[1]), k_hat_paper_raw=float(kp[0]),
        gamma=g, lines=tuple(float(v) for v in lines), rms_residual=float(rms))
