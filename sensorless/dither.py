"""Dither at rest: a small periodic motor motion, well above the chain's modes, that
keeps the motor sliding once the reference has come to rest.

Why.  Once arrived, a motor with Coulomb friction may stick and slip against the
command the count noise drives, or walk across its counts.  A sinusoidal motor motion
of a few counts at a frequency the chain does not follow (above twice its top mode)
keeps it sliding, so the Coulomb friction is a known square wave in the direction of
the dither's own motor velocity (:meth:`RestDither.motor_velocity`), compensated as
while moving, and the loop sees no dead zone.  The dither's own count toggling is not
free (the moving count feeds the observer quantisation noise), so where a sitting motor
is best left alone it starts only once the motor hunts (:class:`HuntDetector`,
``dither_trigger``; :func:`~sensorless.config.auto_dither_trigger`).

The feedback must not fight it: the dither's periodic steady-state response on the
identified chain (``x_d``, the same discrete model the observer runs, exact at the
samples for the held input) is subtracted from the observer's prediction before the
gains, so the law acts on the motion the dither does not explain.  The steady state,
not a simulation from rest: the rigid mode would integrate the start into a drift, and
the chain's nearly undamped modes would keep the start's transient for ever.  The
response goes through the identified current loop when the observer's model does
(``model_current`` 1, :class:`~sensorless.current.CurrentLoopModel`), so the response
the gains do not see is the lagged one the observer tracks.

The period is a whole number of steps (``round(1 / (f h))``), so the sequence repeats
exactly; the amplitude ramps in over ``t_ramp`` so the arrival is not kicked (the
response is scaled with it: the ramp is slow against the period).  Evidence:
docs/design.md, sections 3.6 and 3.7.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from flexdrive_common import fixed_linalg, fixed_math
from flexdrive_common.chain import modal_frequencies
from flexdrive_common.errors import ParameterError
from sensorless.config import (DITHER_AUTO, ControllerConfig, auto_dither_counts,
                               auto_dither_trigger)
from sensorless.current import pole
from sensorless.measurement import CountSpan
from sensorless.model import DiscreteModel


#: The default dither's frequency per the identified chain's highest mode: above twice
#: the top mode, which the dither's response model needs (the chain must not follow it);
#: 50 Hz on the rig (top mode 14.3 Hz), where the dither was measured.
DITHER_PER_TOP_MODE = 3.5
#: The fewest samples per dither period (a quarter of the sample rate at most).
DITHER_MIN_STEPS = 4


def top_mode(dm: DiscreteModel) -> float:
    """The identified chain's highest mode (rad/s)."""
    mod = dm.model
    return float(np.max(modal_frequencies(mod.J_m, mod.J, mod.k)))


def dither_frequency(cfg: ControllerConfig, dm: DiscreteModel) -> float:
    """The dither's frequency (Hz): ``dither_freq`` as given, or with ``dither_freq`` -1
    :data:`DITHER_PER_TOP_MODE` times the identified top mode, at most
    ``1 / (DITHER_MIN_STEPS h)``, lowered towards :data:`DITHER_MIN_PER_TOP_MODE` times it
    where the amplitude would ask for more than :data:`DITHER_CURRENT_SHARE` of ``i_max``
    (:func:`dither_plan`); 0 where even the highest is not above twice the top mode (a
    chain too stiff for the sample time: no dither)."""
    return dither_plan(cfg, dm)[0]


def _rule_frequency(cfg: ControllerConfig, dm: DiscreteModel) -> float:
    """``dither_freq`` as given, or its rule before the current's cap (Hz; 0: none)."""
    c = cfg.control
    if c.dither_freq != DITHER_AUTO:
        return c.dither_freq
    f_top = top_mode(dm) / (2.0 * math.pi)
    f_max = 1.0 / (DITHER_MIN_STEPS * dm.h)
    if 2.0 * f_top >= f_max:
        return 0.0
    return min(DITHER_PER_TOP_MODE * f_top, f_max)


def dither_period(dm: DiscreteModel, freq: float) -> int:
    """The dither's period (steps) at ``freq`` (Hz); refuses a frequency the identified
    chain follows (below twice its highest mode) or one of fewer than 4 steps."""
    h = dm.h
    n = int(round(1.0 / (freq * h)))
    if n < DITHER_MIN_STEPS:
        raise ParameterError("dither_freq", freq, f"a period of {n} steps at h = {h:g} s: "
                             "at least 4 are needed")
    w = 2.0 * math.pi / (n * h)
    w_top = top_mode(dm)
    if w < 2.0 * w_top:
        raise ParameterError("dither_freq", freq, f"must be above twice the identified "
                             f"chain's highest mode, {w_top / (2.0 * math.pi):.3g} Hz")
    return n


def current_pole(cfg: ControllerConfig, dm: DiscreteModel) -> float:
    """The pole per step of the current loop the observer's model runs on: the
    identified loop's with ``model_current`` 1, none (0) when the model is driven by
    the command itself."""
    return pole(dm.model.current_bandwidth, dm.h) if cfg.observer.model_current == 1 else 0.0


def _periodic_response(dm: DiscreteModel, n: int, a: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_solve_periodic`, solved once per model (``dm.memo``): the amplitude's choice
    (made for the law and for the fail-safe's bound) and the dither itself read it
    (read-only arrays)."""
    key = ("dither_response", int(n), float(a))
    if key not in dm.memo:
        dm.memo[key] = _solve_periodic(dm, n, a)
    return dm.memo[key]


def _solve_periodic(dm: DiscreteModel, n: int, a: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Xr, Xi)``: the chain's periodic response to ``u_k = sin(w k h)``, ``w`` one
    period of ``n`` steps, through a current loop of pole ``a`` per step (the current
    held over ``[t_k, t_{k+1}]`` is ``i_k = a i_{k-1} + (1 - a) u_k``, as
    :class:`~sensorless.current.CurrentLoopModel` makes it; ``a`` 0: ``i_k = u_k``), is
    ``x_k = Xr sin(w k h) + Xi cos(w k h)``, with ``(z I - Phi) (Xr + j Xi) = Gam G`` at
    ``z = exp(j w h)``, ``G = (1 - a) / (1 - a / z)``, solved as one real system (fixed
    order: the same bits on every CPU)."""
    h, nc = dm.h, dm.nc
    w = 2.0 * math.pi / (n * h)
    c, s_ = fixed_math.cos(w * h), fixed_math.sin(w * h)
    g_r, g_i = 1.0, 0.0
    if a > 0.0:
        dr, di = 1.0 - a * c, a * s_  # 1 - a / z
        den = dr * dr + di * di
        g_r, g_i = (1.0 - a) * dr / den, -(1.0 - a) * di / den
    A = np.zeros((2 * nc, 2 * nc))
    A[:nc, :nc] = A[nc:, nc:] = c * np.eye(nc) - dm.chain_phi
    A[:nc, nc:] = -s_ * np.eye(nc)
    A[nc:, :nc] = s_ * np.eye(nc)
    X = fixed_linalg.solve(A, np.concatenate([dm.chain_gam * g_r, dm.chain_gam * g_i]))
    X.setflags(write=False)  # shared through dm.memo
    return X[:nc], X[nc:]


def _motor_gain(Xr: np.ndarray, Xi: np.ndarray) -> float:
    """The motor's angle amplitude (rad) per A of dither, from the periodic response."""
    return math.hypot(float(Xr[0]), float(Xi[0]))


#: With ``dither`` -1, a dither whose torque amplitude is below this many times the
#: identified Coulomb friction is raised until it is not (and to at least
#: :data:`HIGH_FRICTION_COUNTS`): a sinusoidal torque of amplitude ``T`` against Coulomb
#: friction ``tau_c`` leaves the motor sticking wherever ``|T sin| < tau_c``, a fifth of
#: the period at ``T = 3 tau_c`` (docs/design.md, section 3.7).
DITHER_FRICTION_RATIO = 3.0
#: The fewest counts of a dither raised against a high friction (above): measured at 5x
#: the rig's friction, where 1.5 counts (2.25 mN m) left the motor sticking at its
#: reversals and 2 held the loads within 0.05 deg.
HIGH_FRICTION_COUNTS = 2.0


def dither_counts(cfg: ControllerConfig, dm: DiscreteModel) -> float:
    """The dither's amplitude (counts) on the identified model: ``dither`` as given, or
    with ``dither`` -1 the encoder's amplitude (:func:`~sensorless.config.auto_dither_counts`),
    raised where its torque is below :data:`DITHER_FRICTION_RATIO` times the identified
    Coulomb friction to the counts whose torque is that (at least
    :data:`HIGH_FRICTION_COUNTS`), and lowered to
    what :data:`DITHER_CURRENT_SHARE` of ``i_max`` moves (none below
    :data:`DITHER_MIN_COUNTS`): :func:`dither_plan`."""
    return dither_plan(cfg, dm)[1]


#: The dither's current amplitude at most this share of ``i_max``, a fifth left to the
#: feedback, the static torque and the friction: a dither that reaches the limit clips,
#: and its clipped half-waves push the chain's rigid mode into a cycle at the limit (seen
#: on a 4000-count drive whose motor needed 108 % of ``i_max`` for 1.5 counts at a quarter
#: of the sample rate).  The rig's dither takes 3 % at 8000 counts, 64 % at 500; half of
#: ``i_max`` was tried and cost a drive at 64 % (8x stiffer joints, 4000 counts) 0.044 deg
#: p-p against 0.026.
DITHER_CURRENT_SHARE = 0.8
#: The lowest frequency per the identified top mode the dither is moved down to for its
#: current (the current falls with the frequency squared): above twice the top mode,
#: which its response model needs, with a margin for the mode's error.
DITHER_MIN_PER_TOP_MODE = 2.5
#: A default dither lowered for its current below this many counts is not run: it
#: would not cross a count edge.
DITHER_MIN_COUNTS = 0.5


def dither_plan(cfg: ControllerConfig, dm: DiscreteModel) -> tuple[float, float]:
    """``(frequency Hz, amplitude counts)`` of the dither at rest (``(0, 0)``: none).

    The rules' frequency (:func:`_rule_frequency`) and amplitude; where the amplitude's
    current (:class:`RestDither`'s, through the identified chain) exceeds
    :data:`DITHER_CURRENT_SHARE` ``i_max``, a default frequency is lowered (at most to
    :data:`DITHER_MIN_PER_TOP_MODE` times the top mode) and then a default amplitude,
    so that it fits.  A value the user gave is kept."""
    c = cfg.control
    freq = _rule_frequency(cfg, dm)
    if freq <= 0.0:
        return 0.0, 0.0
    q = cfg.drive.count
    if c.dither != DITHER_AUTO:
        counts = c.dither
    else:
        counts = auto_dither_counts(cfg.drive.encoder_cpr)
        tau_c = dm.model.tau_coulomb
        if q > 0.0 and tau_c > 0.0:
            torque = counts * _current_per_count(cfg, dm, freq) * dm.model.k_t  # N m
            if torque < DITHER_FRICTION_RATIO * tau_c:
                counts = max(HIGH_FRICTION_COUNTS, counts * DITHER_FRICTION_RATIO * tau_c / torque)
    if q <= 0.0 or counts <= 0.0:
        return freq, counts
    cap = DITHER_CURRENT_SHARE * cfg.drive.i_max
    if c.dither_freq == DITHER_AUTO:
        f_low = DITHER_MIN_PER_TOP_MODE * top_mode(dm) / (2.0 * math.pi)
        for _ in range(3):  # J w^2: one step nearly lands; the period's rounding aside
            need = counts * _current_per_count(cfg, dm, freq)
            if need <= cap or freq <= f_low:
                break
            freq = max(f_low, freq * math.sqrt(cap / need))
    if c.dither == DITHER_AUTO:
        per_count = _current_per_count(cfg, dm, freq)
        if counts * per_count > cap:
            counts = cap / per_count
            if counts < DITHER_MIN_COUNTS:
                counts = 0.0
    return freq, counts


def _current_per_count(cfg: ControllerConfig, dm: DiscreteModel, freq: float) -> float:
    """The dither current's amplitude (A) per count of the motor's at ``freq`` (Hz)."""
    Xr, Xi = _periodic_response(dm, dither_period(dm, freq), current_pole(cfg, dm))
    return cfg.drive.count / _motor_gain(Xr, Xi)


def dither_trigger(cfg: ControllerConfig) -> float:
    """When the dither starts (``dither_trigger`` counts; 0 from the moment of rest):
    as given, or with ``dither_trigger`` -1 the encoder's
    (:func:`~sensorless.config.auto_dither_trigger`)."""
    c = cfg.control
    return c.dither_trigger if c.dither_trigger != DITHER_AUTO else auto_dither_trigger(
        cfg.drive.encoder_cpr)


class RestDither:
    """The dither command and its response on the identified chain.

    Args:
        dm: the identified model, discretised (its chain part drives ``x_d``).
        counts: the motor's amplitude (counts of the encoder).
        freq: frequency (Hz); the period is rounded to a whole number of steps.
        q: one count (rad).
        t_start: when the reference comes to rest (s): the ramp starts there.
        t_ramp: ramp-in time (s).
        current_pole: the pole per step of the current loop between the command and
            the chain (:func:`current_pole`; 0: none).
    """

    def __init__(self, dm: DiscreteModel, counts: float, freq: float, q: float, t_start: float,
                 t_ramp: float = 0.3, current_pole: float = 0.0) -> None:
        self.period = n = dither_period(dm, freq)
        self.counts = float(counts)
        #: the share of the planned amplitude in use (:meth:`watch` halves it)
        self.scale = 1.0
        self._clipped = False  # a command of the running period was clipped
        self._clipped_last = False  # ... and of the period before
        Xr, Xi = _periodic_response(dm, n, current_pole)
        #: amplitude of the dither current (A)
        self.amplitude = counts * q / _motor_gain(Xr, Xi)
        sc = [fixed_math.sincos(2.0 * math.pi * i / n) for i in range(n)]
        self.table = [si for si, _ in sc]
        # the response at t_i per A, one list per phase i (the state before u_i acts)
        self.response = [(Xr * si + Xi * ci).tolist() for si, ci in sc]
        # the same products at full amplitude (scale * v with scale = amplitude), made once
        a = self.amplitude
        self.table_full = [a * v for v in self.table]
        self.response_full = [[a * v for v in r] for r in self.response]
        # the motor's velocity over [t_i, t_{i+1}] (the mean of its ends) per A, per
        # phase i: the friction's sign while the dither runs (motor_velocity)
        m = dm.nc // 2
        self.velocity = [0.5 * r[m] + 0.5 * r2[m] for r, r2 in
                         zip(self.response, self.response[1:] + self.response[:1])]
        self.t_ramp = float(t_ramp)
        self.start(t_start)
        self.x_d: list[float] = [0.0] * dm.nc  # the dither's response at t_{k+1}

    def start(self, t: float) -> None:
        """Start (the ramp) at ``t`` (s)."""
        self.t_start = float(t)

    def _ramp(self, t: float) -> float:
        """The amplitude's share at ``t`` (s): 0 to 1 over ``t_ramp`` from the start."""
        return (t - self.t_start) / self.t_ramp if self.t_ramp > 0.0 else 1.0

    def watch(self, clipped: bool, k: int) -> None:
        """Sample ``k``: whether the dither made the command it is part of clip at the
        current limit.  Two periods in a row with a clip halve the amplitude from the next
        period on (one alone is the feedback's noise peak meeting the dither's; in every
        period it is the dither's own peak); below :data:`DITHER_MIN_COUNTS`
        (:attr:`running` False) the dither is to stop.

        Why: the feedback acts on the motion the dither's periodic response on the
        identified chain (``x_d``) does not explain, and a clipped dither is not that
        response.  The difference is fed back as motion of the chain, which drives the
        command further into the limit: the motor then swings tens of counts (seen on a
        single-load drive whose count noise took half of ``i_max``, where the default
        dither took 0.71 ``i_max``)."""
        self._clipped = self._clipped or clipped
        if (k + 1) % self.period == 0:
            halve = self._clipped and self._clipped_last
            if halve:
                self.scale *= 0.5
            self._clipped_last = self._clipped and not halve  # a halving starts afresh
            self._clipped = False

    def get_state(self) -> dict[str, Any]:
        """Its start, its amplitude's share and its clip watch (JSON-able)."""
        return {"t_start": self.t_start, "scale": self.scale,
                "clipped": [self._clipped_last, self._clipped]}

    def set_state(self, st: dict[str, Any]) -> None:
        self.start(float(st["t_start"]))
        self.scale = float(st["scale"])
        self._clipped_last, self._clipped = (bool(v) for v in st["clipped"])

    @property
    def running(self) -> bool:
        """Whether the amplitude :meth:`watch` left is at least :data:`DITHER_MIN_COUNTS`."""
        return self.counts * self.scale >= DITHER_MIN_COUNTS

    def motor_velocity(self, t: float, k: int) -> float:
        """The dither response's motor velocity (rad/s) over ``[t_{k+1}, t_{k+2}]``, the
        step the command of sample ``k`` (time ``t``, s) is held over (the mean of its
        ends): the sign the Coulomb friction takes while the dither runs.  The motor's
        motion is the dither's (the loop's is slow and small against it), and this sign
        carries no count noise, unlike the observer's (docs/design.md, section 3.6).  It
        grows with the ramp as the dither does, so the compensation does too."""
        scale = self.amplitude * min(max(self._ramp(t), 0.0), 1.0) * self.scale
        return scale * self.velocity[(k + 1) % self.period]

    def step(self, t: float, k: int) -> float:
        """Sample ``k`` (time ``t``, s): ``x_d`` becomes the response at ``t_{k+1}``;
        returns the dither (A) for ``[t_{k+1}, t_{k+2}]``."""
        i = (k + 1) % self.period
        ramp = self._ramp(t)
        if ramp >= 1.0 and self.scale == 1.0:  # the per-step path: the tables at full amplitude
            self.x_d = self.response_full[i]
            return self.table_full[i]
        scale = self.amplitude * min(max(ramp, 0.0), 1.0) * self.scale
        self.x_d = [scale * v for v in self.response[i]]
        return scale * self.table[i]


class HuntDetector:
    """Tells a motor that hunts at rest from one that sits: the count's span within
    fixed windows of ``n_window`` samples, from ``t_from`` (s) on.  A motor that sits
    toggles one count edge (a span of 1 count per window); one that hunts, walks or
    slips now and then spans more, in some windows (docs/design.md, section 3.7).

    Args:
        q: one count (rad).
        counts: the span (counts) that is hunting.
        t_from: when to start looking (s): after the arrival's transient.
        n_window: window length (samples).
        windows: how many windows must span more ...
        recent: ... among the last ``recent`` (``windows`` in a row when equal; a
            settling motor's last count change spans one or two).
    """

    def __init__(self, q: float, counts: float, t_from: float, n_window: int,
                 windows: int = 2, recent: int | None = None) -> None:
        self.span = counts * q
        self.t_from, self.n_window = float(t_from), int(n_window)
        self.window = CountSpan()
        self.hunting = False
        self.windows = int(windows)
        self.recent = int(recent) if recent is not None else self.windows
        if not 1 <= self.windows <= self.recent:
            raise ParameterError("hunt_windows", windows, f"must be in 1..{self.recent}")
        self.history: deque[int] = deque(maxlen=self.recent)  # the last windows: 1 spanned more

    def step(self, t: float, k: int, theta_count: float) -> bool:
        """One sample (index ``k``, time ``t``, the count angle in rad); True from the
        end of the window that makes ``windows`` of the last ``recent`` span more than
        ``counts`` on."""
        if self.hunting or t < self.t_from:
            return self.hunting
        self.window.add(theta_count)
        if (k + 1) % self.n_window == 0:  # the window ends
            self.history.append(1 if self.window.close() > self.span else 0)
            self.hunting = sum(self.history) >= self.windows
        return self.hunting

    def restart(self, t_from: float) -> None:
        """Forget the windows seen and look again from ``t_from`` (s): after a load
        torque step at rest, whose answer spans counts without the motor hunting."""
        if not self.hunting:
            self.t_from = float(t_from)
            self.window.close()
            self.history.clear()

    def get_state(self) -> dict[str, Any]:
        return {**self.window.get_state(), "hunting": self.hunting, "history": list(self.history),
                "t_from": self.t_from}

    def set_state(self, st: dict[str, Any]) -> None:
        self.window.set_state(st)
        self.hunting = bool(st["hunting"])
        self.history = deque((int(v) for v in st["history"]), maxlen=self.recent)
        self.t_from = float(st["t_from"])


class PeriodMean:
    """The mean of the last ``n`` samples (the dither's period): what a reading of a
    torque estimate is while the dither runs.  The dither's friction square wave,
    compensated by a smoothed sign, leaves a ripple at its frequency on the observer's
    disturbance states, which a mean over whole periods removes (docs/design.md,
    section 3.4).

    A running sum, recomputed correctly rounded (``math.fsum``) once per period so its
    rounding cannot drift.
    """

    def __init__(self, n: int) -> None:
        if int(n) != n or n < 1:
            raise ParameterError("period", n, "must be an integer >= 1")
        self.n = int(n)
        self.buf = [0.0] * self.n
        self.i = self.count = 0
        self.total = 0.0

    def add(self, x: float) -> float:
        """Add a sample; the mean of the last ``n`` (of all, before ``n`` were added)."""
        old = self.buf[self.i]
        self.buf[self.i] = x
        self.i = (self.i + 1) % self.n
        self.count = min(self.count + 1, self.n)
        self.total = math.fsum(self.buf) if self.i == 0 else self.total + (x - old)
        return self.total / self.count

    def get_state(self) -> dict[str, Any]:
        return {"buf": list(self.buf), "i": self.i, "count": self.count, "total": self.total}

    def set_state(self, st: dict[str, Any]) -> None:
        self.buf = [float(v) for v in st["buf"]]
        self.i, self.count, self.total = int(st["i"]), int(st["count"]), float(st["total"])
