"""The closed loop's tolerance of a motor damping the model does not have, and the
observer's motor-torque noise raised until the loop has as much as the validated rigs.

Why.  The Kalman observer's closed-loop tuning trusts the motor's model (a quiet
command), and an LQR on an observer's estimate keeps none of the margins a full-state
LQR has.  A drive's motor damping and friction are never known exactly, and Coulomb
friction acts on a swinging motor as a damping ``4 tau_c / (pi A w)`` (its describing
function at amplitude ``A`` and frequency ``w``), largest for the smallest swings.  A loop
that turns unstable beyond an unmodelled motor damping ``b_crit`` therefore keeps the
motor in a friction limit cycle of amplitude ``A = 4 tau_c / (pi w b_crit)``, ``w`` the
frequency at which it turns unstable.  On single-load drives of the widened benchmark
that formula gave 60-76 counts against 61-100 seen, while the loads shook 0.3-1 deg p-p
(docs/design.md, section 3.4).  The motor's white torque noise ``w_motor`` enters the
observer where the command does: raising it is loop-transfer recovery at the plant's
input, which brings the loop's tolerance back towards the full-state LQR's, for more
count noise in the command.

The rule: ``w_motor`` is doubled until the loop, observer and law as designed on the
identified model, is stable with an extra motor damping of :data:`MOTOR_DAMPING_MARGIN`
times the drive's ``inertia / time`` (its scales, :mod:`sensorless.scales`), and with a
third and a ninth of it, or until the friction's limit cycle the loop allows (the
formula above, with the identified ``tau_c``) is within one count, below what the
encoder resolves and the loop could act on.  Both are dimensionless and the same under a
scaling of the drive in torque or in time.  The rig's own loop tolerates 0.18 of the
damping at 8000 counts and 0.26 at 2000, and every rig of the standard random-rig
benchmark (where the defaults were validated) at least 0.116, so they keep their tuning
bit for bit.  Where the identified friction is too small to cycle, a raised
``w_motor`` only costs: on stiff single-load drives at 500-4000 counts it set the motor
toggling its count (the loads 0.08-0.16 deg p-p against 0.01-0.05).

Each doubling also lets the loop's fastest oscillation (at half the sample rate, the
one-step delay's) ring longer; that alone is no reason to stop (docs/design.md, section
3.4: a guard on it kept fine-encoder single loads in their friction cycle).

The count's own noise is the other limit.  The law cancels the observer's disturbance
torques (``d_m``, ``tau_ext``), and their estimates follow the count at the rate their
random walks (``w_dm``, ``w_ext``) allow: on a stiff chain at a long sample time that
rate nears the sample rate and the count's quantisation reaches the command nearly
undivided: the command clips, and the chain runs away during the move (docs/design.md,
section 3.4).  :func:`quiet_tuning` halves both random
walks until the count's noise (white, ``q^2/12``) makes a command of at most
:data:`COUNT_NOISE_COMMAND_SHARE` ``i_max`` rms: three standard deviations within the
feedback's share of the limit (``1 - FF_SHARE``, the feed-forward having the rest).
Every standard random rig's loop makes 0.032 ``i_max`` or less and keeps its tuning.

Since the observer then expects larger innovations (its motor is less certain), the
fail-safe's innovation bound grows with the innovation's standard deviation the tuning
predicts (:func:`~sensorless.kalman.innovation_sigma`); with the default bound it stopped
fine-encoder drives that ended within 0.005-0.017 deg p-p without the check.

The loop is the one :class:`~sensorless.damped_pid.DampedPid` runs on
:class:`~sensorless.kalman.KalmanChainObserver`'s estimate: the command computed at
``t_k`` is applied over ``[t_{k+1}, t_{k+2}]`` through the identified current loop, the
law acts on the observer's prediction for ``t_{k+1}``, integrates the filtered
controlled load and cancels the estimated disturbance torques; the friction, the dither,
the sensors' noise and the limit are left out (a linear loop).  Its eigenvalues come from
LAPACK, whose last bits may differ between CPUs, as does the Lyapunov solution of
:func:`command_noise`: they only decide how many doublings and halvings are taken
(comparisons with margins), never a value the controller computes with.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

import scipy.linalg

from sensorless.config import FF_SHARE
from sensorless.current import pole
from sensorless.kalman import KalmanTuning, kalman_gain
from sensorless.model import DiscreteModel
from sensorless.scales import DriveScales

#: The unmodelled motor damping the loop must tolerate, per the drive's
#: ``inertia / time`` (dimensionless): below the rig's own loop's 0.18 (8000 counts;
#: 0.26 at 2000) and every standard random rig's (0.116-0.38 on seed 3's 200), so the
#: drives the defaults were validated on keep them (at 0.15 one of them doubled and
#: ended 0.0507 deg off).  The single-load drives whose motor was left in a friction
#: limit cycle tolerated 0.013-0.05.
MOTOR_DAMPING_MARGIN = 0.1
#: How many times ``w_motor`` is doubled at most (64x): a bound on the search, past the
#: 32x the traced drives needed.
W_MOTOR_DOUBLINGS = 6
#: The friction limit cycle (amplitude, counts) the loop may allow without the margin: one
#: count, within the encoder's resolution.
LIMIT_CYCLE_COUNTS = 1.0
#: The fractions of the margin's damping the loop is checked at: none (the nominal loop,
#: behind its current loop), and below the margin (a loop stable at the margin and
#: unstable below it would still cycle at the amplitudes between).
MARGIN_POINTS = (0.0, 1.0 / 9.0, 1.0 / 3.0, 1.0)
#: The command's rms (per ``i_max``) the count's quantisation noise may make through the
#: loop: three standard deviations within the feedback's share of the limit.
COUNT_NOISE_COMMAND_SHARE = (1.0 - FF_SHARE) / 3.0
#: How many times ``w_dm`` and ``w_ext`` are halved at most (1/64): a bound on the search,
#: past the 1/8 the traced drives needed.
DISTURBANCE_HALVINGS = 6


def closed_loop(dm: DiscreteModel, L: np.ndarray, K: np.ndarray, K_pid: np.ndarray,
                j: int, b: float, gain: float = 1.0) -> np.ndarray:
    """The linear closed loop's transition matrix per step, its state
    ``[x_plant, x_pred, xi, v_prev, u, i]``: the identified chain with ``b`` (N m s/rad)
    more motor damping than the model, behind the identified current loop (``i`` the
    current at the sample, rising within the step as :attr:`DiscreteModel.gam_lag` has
    it); the observer of gain ``L`` on ``dm``, told that current (measured-current mode,
    noise-free); the law's gains ``K`` (and the fixed PID's ``K_pid``, zero unless given)
    on load ``j``; ``u`` the command the plant applies over the coming step."""
    mod = dm.model
    plant = DiscreteModel(replace(mod, b_visc=mod.b_visc + b), dm.h, dm.t_leak)
    nc, nx, h, k_t = dm.nc, dm.nx, dm.h, mod.k_t
    a = pole(mod.current_bandwidth, h)
    n = nc + nx + 4
    p, o = slice(0, nc), slice(nc, nc + nx)
    i_xi, i_v, i_u, i_i = nc + nx, nc + nx + 1, nc + nx + 2, nc + nx + 3
    A = np.zeros((n, n))
    # the plant over [t_k, t_k+1]: from the current i_k towards the command u_k
    A[p, p] = plant.chain_phi
    A[p, i_u] = plant.chain_gam - plant.gam_lag[:nc]
    A[p, i_i] = plant.gam_lag[:nc]
    A[i_i, i_i], A[i_i, i_u] = a, 1.0 - a
    A[p, i_u] *= gain  # the plant's torque per command, ``gain`` x the model's
    A[i_i, i_u] *= gain
    # the filtered state x = x_pred + L (theta_m - x_pred[0]) as rows over the loop's state
    X = np.zeros((nx, n))
    X[:, o] = np.eye(nx)
    X[:, nc] -= L
    X[:, 0] += L
    # the prediction for t_{k+1}, the next step's x_pred: Phi x + Gam u + gam_lag (i - u)
    Xn = dm.Phi @ X
    Xn[:, i_u] += dm.Gam[:, 0] - dm.gam_lag
    Xn[:, i_i] += dm.gam_lag
    A[o] = Xn
    A[i_xi] = X[j] * h
    A[i_xi, i_xi] += 1.0
    u_fb = -(K[:nc] @ Xn[:nc]) - K[nc] * A[i_xi]
    u_fb[i_v] -= K[nc + 1]
    pid = -(K_pid[:nc] @ Xn[:nc]) - K_pid[nc] * A[i_xi]
    A[i_v] = u_fb - pid
    A[i_u] = u_fb - (X[nc] + X[nc + 1]) / k_t
    if K[nc] == 0.0:  # no integral: xi feeds nothing, its eigenvalue 1 is not the loop's
        keep = [i for i in range(n) if i != i_xi]
        A = A[np.ix_(keep, keep)]
    return A


def _eigenvalues(dm: DiscreteModel, L: np.ndarray, K: np.ndarray, K_pid: np.ndarray, j: int,
                 b: float) -> np.ndarray:
    """The loop's eigenvalues (per step) with ``b`` more motor damping."""
    return np.linalg.eigvals(closed_loop(dm, L, K, K_pid, j, b))


def _radius(ev: np.ndarray) -> float:
    """The spectral radius (per step) of the eigenvalues ``ev``."""
    return float(np.max(np.abs(ev)))


def tolerates(dm: DiscreteModel, L: np.ndarray, K: np.ndarray, K_pid: np.ndarray, j: int,
              b: float, points: tuple[float, ...] = MARGIN_POINTS) -> bool:
    """Whether the loop (:func:`closed_loop`) is stable with each of ``points``
    (:data:`MARGIN_POINTS`: none, fractions of it and all of it) of ``b`` more motor
    damping."""
    return all(_radius(_eigenvalues(dm, L, K, K_pid, j, f * b)) < 1.0 for f in points)


def command_noise(dm: DiscreteModel, L: np.ndarray, K: np.ndarray, K_pid: np.ndarray,
                  j: int, q: float) -> float:
    """The rms (A) of the command that the count's quantisation, white noise of variance
    ``q^2/12`` (``q`` in rad) on the angle the observer reads, makes in the nominal loop
    (:func:`closed_loop`): from the discrete Lyapunov equation of its state; infinite
    where that loop is not stable."""
    A = closed_loop(dm, L, K, K_pid, j, 0.0)
    if _radius(np.linalg.eigvals(A)) >= 1.0:
        return math.inf
    nc, nx = dm.nc, dm.nx
    noise = A[:, 0].copy()  # the plant's motor angle enters the observer's rows only so
    noise[:nc] = 0.0
    i_u = nc + nx + 2 - (1 if K[nc] == 0.0 else 0)  # without an integral, no xi state
    P = scipy.linalg.solve_discrete_lyapunov(A, np.outer(noise, noise) * (q * q / 12.0))
    return math.sqrt(max(float(P[i_u, i_u]), 0.0))


def quiet_tuning(dm: DiscreteModel, tuning: KalmanTuning, K: np.ndarray, K_pid: np.ndarray,
                 j: int, scales: DriveScales, q: float) -> tuple[KalmanTuning, int]:
    """``(tuning, halvings)``: ``tuning`` with ``w_dm`` and ``w_ext`` halved the fewest
    times (at most :data:`DISTURBANCE_HALVINGS`) for the count's noise to make at most
    :data:`COUNT_NOISE_COMMAND_SHARE` ``i_max`` (``scales.current``) rms of command
    (:func:`command_noise`; ``q`` in rad, 0: an ideal encoder, nothing to do).  A halving
    that leaves the nominal loop unstable, or that loses :func:`robust_tuning`'s aim which
    ``tuning`` met, is not taken."""
    if q <= 0.0:
        return tuning, 0
    limit = COUNT_NOISE_COMMAND_SHARE * scales.current
    b_unit = scales.inertia / scales.time
    t, L = tuning, kalman_gain(dm, tuning)
    rms = command_noise(dm, L, K, K_pid, j, q)  # infinite: the nominal loop is unstable
    if math.isinf(rms):
        return tuning, 0  # the linear loop says nothing of its noise
    keep_robust = _robust(dm, L, K, K_pid, j, b_unit, q)
    for d in range(1, DISTURBANCE_HALVINGS + 1):
        if rms <= limit:
            return t, d - 1
        halved = replace(tuning, w_dm=tuning.w_dm * 0.5 ** d, w_ext=tuning.w_ext * 0.5 ** d)
        L_halved = kalman_gain(dm, halved)
        rms_halved = command_noise(dm, L_halved, K, K_pid, j, q)
        if math.isinf(rms_halved) or (keep_robust and not _robust(dm, L_halved, K, K_pid, j, b_unit, q)):
            return t, d - 1
        t, L, rms = halved, L_halved, rms_halved
    return t, DISTURBANCE_HALVINGS


def friction_cycle(dm: DiscreteModel, L: np.ndarray, K: np.ndarray, K_pid: np.ndarray, j: int,
                   b_unit: float) -> float:
    """The amplitude (rad) of the limit cycle the identified Coulomb friction keeps the
    motor in, ``4 tau_c / (pi w b_crit)``: ``b_crit`` the least unmodelled motor damping
    that makes the loop unstable (bisected in ratio over ``1e-6 .. 1e3 b_unit``, N m
    s/rad) and ``w`` the frequency (rad/s) it turns unstable at; 0 without friction or
    where no damping in that range does."""
    tau_c = dm.model.tau_coulomb
    def stable(b: float) -> bool:
        return _radius(_eigenvalues(dm, L, K, K_pid, j, b)) < 1.0
    lo, hi = 1e-6 * b_unit, 1e3 * b_unit
    if tau_c <= 0.0 or stable(hi):
        return 0.0
    if not stable(lo):
        return math.inf
    for _ in range(40):  # to 1e-4 of b_crit
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    ev = _eigenvalues(dm, L, K, K_pid, j, hi)
    w = abs(float(np.angle(ev[int(np.argmax(np.abs(ev)))]))) / dm.h
    return 4.0 * tau_c / (math.pi * w * lo) if w > 0.0 else math.inf


def robust_tuning(dm: DiscreteModel, tuning: KalmanTuning, K: np.ndarray, K_pid: np.ndarray,
                  j: int, scales: DriveScales, q: float) -> tuple[KalmanTuning, int]:
    """``(tuning, doublings)``: ``tuning`` with ``w_motor`` doubled the fewest times (at
    most :data:`W_MOTOR_DOUBLINGS`) for the loop to tolerate :data:`MOTOR_DAMPING_MARGIN`
    ``inertia / time`` of unmodelled motor damping, or to let the identified friction
    cycle the motor by :data:`LIMIT_CYCLE_COUNTS` counts of ``q`` (rad; 0, an ideal
    encoder: the margin alone) at most.  A doubling that leaves the nominal loop unstable
    is not taken: the one before it is kept.  Where the default's nominal loop is not
    stable already (behind a current loop so slow that the loop leans on the friction's
    damping), the linear loop says nothing of a margin: the default is kept."""
    b_unit = scales.inertia / scales.time
    last = tuning
    for d in range(W_MOTOR_DOUBLINGS + 1):
        t = replace(tuning, w_motor=tuning.w_motor * 2.0 ** d) if d else tuning
        L = kalman_gain(dm, t)
        if _radius(_eigenvalues(dm, L, K, K_pid, j, 0.0)) >= 1.0:
            return last, max(d - 1, 0)
        if _robust(dm, L, K, K_pid, j, b_unit, q):
            return t, d
        last = t
    return last, W_MOTOR_DOUBLINGS


def _robust(dm: DiscreteModel, L: np.ndarray, K: np.ndarray, K_pid: np.ndarray, j: int,
            b_unit: float, q: float) -> bool:
    """:func:`robust_tuning`'s aim for a loop whose nominal point is stable: it tolerates
    :data:`MOTOR_DAMPING_MARGIN` ``b_unit`` (N m s/rad) at the margin's other points, or
    its friction cycle is within :data:`LIMIT_CYCLE_COUNTS` counts of ``q`` (rad)."""
    if tolerates(dm, L, K, K_pid, j, MOTOR_DAMPING_MARGIN * b_unit,
                 tuple(f for f in MARGIN_POINTS if f != 0.0)):
        return True
    return q > 0.0 and friction_cycle(dm, L, K, K_pid, j, b_unit) <= LIMIT_CYCLE_COUNTS * q
