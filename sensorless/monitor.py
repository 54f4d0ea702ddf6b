"""The fail-safe: checks that the controller's model fits the plant, and says which
check failed when it does not: a sensorless controller must stop itself where it cannot
control, and never leave a motor at its current limit (docs/design.md, section 3.9).

:class:`Monitor` runs in control after the law, once per sample, on what the controller
measures and commands (never on the plant's truth).  Each check has a physical bound:

* ``current limit``: the command at +i_max or -i_max for ``t_limit`` s in a row, or at
  either limit for more than ``duty_limit`` of the last ``t_window`` s (a chattering
  command is as saturated as a constant one);
* ``runaway``: the motor's count angle farther from the controlled load's reference
  than the chain can deflect under the full current (``n k_t i_max / k_hat``) plus
  ``margin``;
* ``not still``: ``t_settle`` s after the reference has come to rest, the motor's count
  angle spans more than ``angle_still`` (plus ``still_counts`` counts) within each of
  ``still_windows`` windows of ``t_window`` s in a row (a load-torque step's response
  swings once; the angle, not the measured velocity: at 2000 counts one count per
  step reads as 3.1 rad/s, and a motor toggling one count is still);
* ``innovation``: the observer's innovation (count angle minus its prediction),
  low-passed over ``t_window``, above ``innovation_counts`` counts, and never below
  ``sigma`` rad, the bound of an ideal encoder (a finer count is no reason for a tighter
  bound: at 2^20 counts/rev 20 counts are 1.2e-4 rad, which models good enough to
  control exceeded): the model no longer explains the motor's motion;
* ``prediction`` (a counting encoder, at rest): the model's prediction of the motor's
  count ``prediction_horizon`` first-mode periods ahead (:class:`CountPrediction`)
  errs, in rms over each window of ``prediction_window`` periods, by more than the
  encoder's quantisation can make it err at most, in ``prediction_windows`` windows in
  a row, each more than the one before: the model does not fit the chain at rest and
  the law does not damp the misfit (one that decays is left to ``not still``).

:func:`check_identification` judges the identified model once, before control.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from flexdrive_common import fixed_linalg, fixed_math
from flexdrive_common.chain import modal_frequencies
from flexdrive_common.errors import FlexDriveError, require_positive
from sensorless.estimates import ChainEstimate
from sensorless.kalman import KalmanChainObserver
from sensorless.measurement import CountSpan
from sensorless.model import IdentifiedModel
from sensorless.scales import DriveScales


@dataclass(frozen=True)
class MonitorConfig:
    """Bounds of the checks (SI units, the rig's: :meth:`scaled`); see the module
    docstring."""

    t_limit: float = 0.5
    duty_limit: float = 0.5
    t_window: float = 1.0
    margin: float = 0.5
    t_settle: float = 4.0
    angle_still: float = math.radians(1.0)
    still_counts: float = 4.0
    #: windows in a row: a load-torque step's response swings once, a cycle goes on
    still_windows: int = 3
    innovation_counts: float = 20.0
    sigma: float = 1e-3
    #: the ``prediction`` check: 1 on, 0 off
    prediction: int = 1
    #: its horizon, in periods of the identified first mode
    prediction_horizon: float = 0.5
    #: its window, in periods of the identified first mode (whole periods: the rms of
    #: a swing at the mode does not depend on where the window starts)
    prediction_window: float = 2.0
    #: windows in a row above the bound, each above the one before: a load-torque
    #: step's burst (the horizon and the observer's settling, within one window) falls
    #: in at most two
    prediction_windows: int = 3
    #: identification: widest relative 95 % interval of k accepted
    k_ci_max: float = 0.05
    #: identification: torque scale (true per nominal torque) accepted
    scale_range: tuple[float, float] = (0.7, 1.4)

    def scaled(self, scales: DriveScales) -> "MonitorConfig":
        """These bounds (the rig's) carried to a drive of ``scales``: the windows by its
        time scale; ``t_limit`` at most the rig's 0.5 s (a motor is never left at its
        limit for long, whatever the drive's size)."""
        ft = scales.factor(time=1)
        return replace(self, t_limit=min(self.t_limit * ft, self.t_limit),
                       t_window=self.t_window * ft, t_settle=self.t_settle * ft)

    def __post_init__(self) -> None:
        for name in ("t_limit", "duty_limit", "t_window", "margin", "t_settle", "angle_still",
                     "still_counts", "still_windows", "innovation_counts", "sigma", "k_ci_max",
                     "prediction_horizon", "prediction_window", "prediction_windows"):
            require_positive(name, getattr(self, name))


class FaultDetected(FlexDriveError):
    """A check failed: ``check`` names it, ``detail`` gives its numbers."""

    def __init__(self, check: str, detail: str) -> None:
        super().__init__(f"{check}: {detail}")
        self.check, self.detail = check, detail


def check_identification(chain: ChainEstimate, model: IdentifiedModel, top_line: float,
                         cfg: MonitorConfig = MonitorConfig()) -> None:
    """Raise :class:`FaultDetected` if the identification is outside physical sense."""
    if not (math.isfinite(chain.k_hat) and chain.k_hat > 0.0):
        raise FaultDetected("identification", f"k_hat = {chain.k_hat!r} N m/rad is not a stiffness")
    if chain.k_ci > cfg.k_ci_max * chain.k_hat:
        raise FaultDetected("identification", f"k_hat = {chain.k_hat:.5g} N m/rad has a 95 % "
                            f"interval of +-{chain.k_ci:.3g} ({100 * chain.k_ci / chain.k_hat:.1f} %, "
                            f"more than {100 * cfg.k_ci_max:g} %): the data do not determine it")
    lo, hi = cfg.scale_range
    if not lo <= chain.torque_scale <= hi:
        raise FaultDetected("identification", f"torque scale {chain.torque_scale:.4g} outside "
                            f"[{lo:g}, {hi:g}]: k_t would be {chain.k_t_hat:.4g} N m/A")
    w1 = float(modal_frequencies(model.J_m, model.J, model.k)[0])
    if top_line > 0.6 * w1:
        raise FaultDetected("identification", f"the excitation's top line {top_line:.3g} rad/s "
                            f"is above 0.6 x the identified first mode {w1:.3g} rad/s: the "
                            "rigid-motion experiment excited the resonances (lower f_init)")


class LimitWatch:
    """The command against the current limit ``i_max`` (A), one sample at a time: the
    limit it is at (:attr:`sign`: +1, -1, 0 within), the samples in a row at that one
    (:attr:`run`), and the share of samples at either limit averaged over ``t_window`` s
    (:attr:`duty`, first order).  What the monitor, the experiments and the fault hold
    judge a command stuck at, or chattering against, the limit by."""

    def __init__(self, i_max: float, h: float, t_window: float) -> None:
        self.at_limit = float(i_max) * (1.0 - 1e-9)  # a clipped command, rounding aside
        self.a = fixed_math.exp(-h / t_window)
        self.run = 0
        self.sign = 0.0
        self.duty = 0.0

    def step(self, u: float) -> float:
        """The command ``u`` (A) of one sample; returns :attr:`sign`."""
        if abs(u) >= self.at_limit:
            s = 1.0 if u > 0.0 else -1.0  # copysign for a non-zero u at the limit
            self.run = self.run + 1 if s == self.sign else 1
        else:
            s = 0.0
            self.run = 0
        self.sign = s
        a = self.a
        self.duty = a * self.duty + (1.0 - a) * (1.0 if s != 0.0 else 0.0)
        return s

    def get_state(self) -> dict[str, Any]:
        return {"run": self.run, "sign": self.sign, "duty": self.duty}

    def set_state(self, st: dict[str, Any]) -> None:
        self.run, self.sign, self.duty = int(st["run"]), float(st["sign"]), float(st["duty"])


class CountPrediction:
    """The identified model's prediction of the motor's count angle ``N`` samples ahead
    and its error (rad): what the ``prediction`` check of :class:`Monitor` judges.

    What: at sample ``k``, the count angle (plus ``q/2``) minus what the model predicted
    of it at ``k - N`` from the observer's estimate there, driven by the currents the
    observer was given since.  The observer's innovations ``nu`` give it without running
    the model again: ``e_k = nu_k + C d_k``, ``d_k = sum_{m=1}^{N-1} Phi^m L nu_{k-m}``
    (the corrections the observer made since ``k - N``), kept by ``d_{k+1} = Phi (d_k +
    L nu_k) - Phi^N L nu_{k-N+1}`` and summed afresh from the last ``N`` innovations every
    ``N`` samples, so rounding cannot build up: one fixed-order matrix-vector product a
    sample, the same bits on every CPU.

    Why not the innovation itself: the observer corrects the model every sample with
    gains made for a robust loop (its process noise is a design choice, not the drive's),
    so its innovation stays at the count's noise where the model is wrong; over half a
    period of the first mode the model's own dynamics must carry the prediction, and a
    wrong chain shows (docs/design.md, section 3.9).

    Bound (:attr:`bound`, rad): the count's quantisation error is within ``+-q/2`` at every
    sample.  If the model fits, that is all there is to ``e``: ``e_k = v_k - C Phi^N
    eps_{k-N}``, ``eps`` the observer's posterior error, ``eps_j = B eps_{j-1} - L v_j``
    with ``B = (I - L C) Phi``.  So ``|e_k| <= q/2 (1 + sum_j |C Phi^N B^j L|)`` whatever
    the sequence of the quantisation errors (correlated, periodic under the dither): no
    distribution assumed.  On the rig that is 34 counts; the rms the count's noise gives
    if it were white (``q^2/12``) is 9.8 counts, and the rig shows 9.0.
    """

    def __init__(self, Phi: np.ndarray, L: np.ndarray, q: float, N: int) -> None:
        nx = Phi.shape[0]
        self.N, self.nx, self.q = int(N), nx, float(q)
        self.L = [float(v) for v in L]
        self._phi = fixed_linalg.matvec(Phi, "prediction_phi")
        PhiN, P, n = np.eye(nx), np.array(Phi, float), self.N  # Phi^N by squaring
        while n:
            if n & 1:
                PhiN = fixed_linalg.matmul(PhiN, P)
            P, n = fixed_linalg.matmul(P, P), n >> 1
        self.PhiN_L = fixed_linalg.matmul(PhiN, np.asarray(L, float)).tolist()
        ImLC = np.eye(nx)
        ImLC[:, 0] -= np.asarray(L, float)  # I - L C, C = e_0'
        self.bound = 0.5 * self.q * _error_gain(PhiN[0].tolist(), fixed_linalg.matmul(ImLC, Phi),
                                                self.L, self.N)
        self.ring = [0.0] * self.N  # the last N innovations, the oldest at ``head``
        self.head = 0
        self.d = [0.0] * nx
        self.k = 0

    def step(self, nu: float) -> float:
        """One sample's innovation (rad); returns the prediction's error ``e_k`` (rad)."""
        e = nu + self.d[0]
        N, ring = self.N, self.ring
        ring[self.head] = nu  # the ring now holds nu_{k-N+1} .. nu_k
        self.head = (self.head + 1) % N
        self.k += 1
        if self.k % N == 0:  # afresh: d_{k+1} = Phi (L nu_k + Phi (L nu_{k-1} + ...))
            acc = [0.0] * self.nx
            for j in range(1, N):  # nu_{k-N+2} .. nu_k
                v = ring[(self.head + j) % N]
                acc = self._phi([a + l * v for a, l in zip(acc, self.L)])
            self.d = acc
        else:
            oldest = ring[self.head]  # nu_{k-N+1}
            px = self._phi([a + l * nu for a, l in zip(self.d, self.L)])
            self.d = [p - g * oldest for p, g in zip(px, self.PhiN_L)]
        return e

    def get_state(self) -> dict[str, Any]:
        return {"ring": list(self.ring), "head": self.head, "d": list(self.d), "k": self.k}

    def set_state(self, st: dict[str, Any]) -> None:
        self.ring = [float(v) for v in st["ring"]]
        self.head, self.k = int(st["head"]), int(st["k"])
        self.d = [float(v) for v in st["d"]]


def _error_gain(c: list[float], B: np.ndarray, L: list[float], N: int,
                max_steps: int = 10_000_000) -> float:
    """``1 + sum_j |c B^j L|`` (dimensionless): the 1-norm of the prediction error's
    response to the count's error, correctly rounded block by block, until a block of
    ``max(N, 1000)`` terms adds less than 1e-12 of the sum (the observer's error decays
    within a few thousand samples on the rig)."""
    step = fixed_linalg.matvec(np.vstack([B, c]), "prediction_error")  # [B z; c z]
    z, total, block, n = list(L), 1.0, [], max(N, 1000)
    for _ in range(max_steps):
        out = step(z)
        block.append(abs(out[-1]))
        z = out[:-1]
        if len(block) == n:
            part = math.fsum(block)
            total = math.fsum((total, part))
            block = []
            if part <= 1e-12 * total:
                break
    return math.fsum((total, *block))


class Monitor:
    """The online checks (module docstring) for one control phase.

    Args:
        model: the model in use (``k``, ``k_t``, ``n``).
        i_max: current limit (A).
        h: sample time (s).
        q: one encoder count (rad), 0 for an ideal encoder.
        at_rest_checks: False for the estimation test (the forcing is intended).
        dither: the motor's dither amplitude at rest (rad, :mod:`sensorless.dither`):
            the ``not still`` bound grows by 2.5 x it (its p-p, and a quarter for the
            model's error in the motor's impedance).
        observer: the Kalman observer whose innovation :meth:`step` is given: the
            ``prediction`` check runs on its model and gains (None: no such check).
        innovation_scale: the innovation bound's factor: the innovation's standard
            deviation the observer's tuning expects per the default tuning's
            (:mod:`sensorless.robustness`: a less certain motor, larger innovations).
    """

    def __init__(self, model: IdentifiedModel, i_max: float, h: float, q: float,
                 cfg: MonitorConfig = MonitorConfig(), at_rest_checks: bool = True,
                 dither: float = 0.0, observer: KalmanChainObserver | None = None,
                 innovation_scale: float = 1.0) -> None:
        self.cfg, self.i_max, self.h = cfg, float(i_max), float(h)
        self.reach = model.n * model.k_t * i_max / model.k + cfg.margin
        self.span_max = cfg.angle_still + cfg.still_counts * q + 2.5 * dither
        self.n_window = max(1, int(round(cfg.t_window / h)))
        self.window = CountSpan()  # the count angle's range in the current window
        self.swinging = 0  # windows in a row whose span exceeded span_max
        # q 0: an ideal encoder
        self.nu_max = max(cfg.innovation_counts * q, cfg.sigma) * float(innovation_scale)
        self.at_rest_checks = at_rest_checks
        self.a = fixed_math.exp(-h / cfg.t_window)  # window as a first-order average
        self.limit = LimitWatch(i_max, h, cfg.t_window)
        self.nu = 0.0  # averaged |innovation|
        #: the command averaged over t_window (A): the static torque the loop held, for
        #: the fault reaction (sensorless.fault_reaction)
        self.u_mean = 0.0
        self.k = 0
        # the prediction check: a counting encoder's quantisation is its bound's scale
        self.pred: CountPrediction | None = None
        self.pred_W = 0  # its window (samples)
        self.pred_sum, self.pred_n = 0.0, 0  # the window so far: sum of e^2 (rad^2), samples
        self.pred_run: list[float] = []  # rms (rad) of the windows in a row above the bound
        self.pred_rms = 0.0  # the last window's rms (rad)
        if cfg.prediction and observer is not None and q > 0 and at_rest_checks:
            T1 = 2.0 * math.pi / float(modal_frequencies(model.J_m, model.J, model.k)[0])
            N = max(1, int(round(cfg.prediction_horizon * T1 / h)))
            self.pred_W = max(1, int(round(cfg.prediction_window * T1 / h)))
            self.pred = CountPrediction(observer.Phi, observer.L, q, N)

    def step(self, t: float, u: float, theta_m: float, theta_ref: float, t_rest: float,
             innovation: float) -> None:
        """One sample; raises :class:`FaultDetected`.  ``t_rest``: when the reference
        came (or comes) to rest (s), ``inf`` for a trajectory that does not."""
        c, a = self.cfg, self.a
        self.k = k = self.k + 1
        lim = self.limit
        s = lim.step(u)
        self.u_mean = a * self.u_mean + (1.0 - a) * u
        # the count angle's span over consecutive windows of t_window
        self.window.add(theta_m)
        self.nu = a * self.nu + (1.0 - a) * abs(innovation)
        warm = k * self.h >= c.t_window
        if lim.run * self.h >= c.t_limit:
            raise FaultDetected("current limit", f"i_ref at {s * self.i_max:+g} A for "
                                f"{lim.run * self.h:.3f} s in a row (limit {c.t_limit:g} s)")
        if warm and lim.duty > c.duty_limit:
            raise FaultDetected("current limit", f"i_ref at the limit for {100 * lim.duty:.0f} % "
                                f"of the last {c.t_window:g} s (limit {100 * c.duty_limit:.0f} %)")
        if warm and self.nu > self.nu_max:
            raise FaultDetected("innovation", f"the count angle departs from the observer's "
                                f"prediction by {self.nu:.3g} rad on average over {c.t_window:g} s "
                                f"(bound {self.nu_max:.3g} rad): the model does not fit")
        if not self.at_rest_checks:
            return
        if self.pred is not None:
            self._step_prediction(t, innovation, t_rest)
        if abs(theta_m - theta_ref) > self.reach:
            raise FaultDetected("runaway", f"motor at {theta_m:.4g} rad, {theta_m - theta_ref:+.4g} "
                                f"rad from the reference {theta_ref:.4g} rad; the chain cannot "
                                f"deflect more than {self.reach:.3g} rad under the current limit")
        if k % self.n_window == 0:  # a window ends: count the windows it swung in
            span = self.window.close()
            swung = t >= t_rest + c.t_settle and span > self.span_max
            self.swinging = self.swinging + 1 if swung else 0
            if self.swinging >= c.still_windows:
                raise FaultDetected("not still", f"{t - t_rest:.2f} s after the reference came "
                                    f"to rest the motor still swings over "
                                    f"{math.degrees(span):.3g} deg within {c.t_window:g} s, "
                                    f"{self.swinging} windows in a row (bound "
                                    f"{math.degrees(self.span_max):.3g} deg)")

    def _step_prediction(self, t: float, innovation: float, t_rest: float) -> None:
        """The ``prediction`` check's sample: windows from when the horizon lies wholly
        after the reference came to rest (the move's accelerations make a small misfit
        that the law controls show as much as a large one at rest)."""
        pred = self.pred
        e = pred.step(innovation)
        if t < t_rest + pred.N * self.h:
            self.pred_sum, self.pred_n = 0.0, 0
            return
        self.pred_sum += e * e
        self.pred_n += 1
        if self.pred_n < self.pred_W:
            return
        self.pred_rms = rms = math.sqrt(self.pred_sum / self.pred_n)
        self.pred_sum, self.pred_n = 0.0, 0
        run = self.pred_run
        if rms <= pred.bound or (run and rms <= run[-1]):
            run.clear()  # within what the count explains, or the misfit's effect decays
        if rms > pred.bound:
            run.append(rms)
        if len(run) >= self.cfg.prediction_windows:
            q, c = pred.q, self.cfg
            raise FaultDetected("prediction", f"{t - t_rest:.2f} s after the reference came to "
                                f"rest the model's prediction of the motor's count "
                                f"{pred.N * self.h:.3g} s ahead errs by "
                                + ", ".join(f"{r / q:.3g}" for r in run[-c.prediction_windows:])
                                + f" counts rms in {c.prediction_windows} windows of "
                                f"{self.pred_W * self.h:.3g} s in a row, growing, more than the "
                                f"encoder's quantisation can cause ({pred.bound / q:.3g} counts): "
                                "the model does not fit and the law does not damp the misfit")

    def get_state(self) -> dict[str, Any]:
        st = {**{k: getattr(self, k) for k in ("nu", "k", "swinging", "u_mean")},
              **self.limit.get_state(), **self.window.get_state()}
        if self.pred is not None:
            st["prediction"] = {**self.pred.get_state(), "sum": self.pred_sum, "n": self.pred_n,
                                "run": list(self.pred_run), "rms": self.pred_rms}
        return st

    def set_state(self, st: dict[str, Any]) -> None:
        self.k, self.swinging, self.nu = int(st["k"]), int(st["swinging"]), float(st["nu"])
        self.limit.set_state(st)
        self.u_mean = float(st.get("u_mean", 0.0))
        self.window.set_state(st)
        p = st.get("prediction")
        if self.pred is not None and p is not None:
            self.pred.set_state(p)
            self.pred_sum, self.pred_n = float(p["sum"]), int(p["n"])
            self.pred_run = [float(v) for v in p["run"]]
            self.pred_rms = float(p["rms"])
