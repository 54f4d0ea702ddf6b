"""What the off-line experiments drive the motor with: velocity profiles, the
multi-sine, and the collocated motor loop that tracks them (paper Sec. 4.1-4.2).

The tracking accuracy does not matter for identification, only the measurements do;
the loop is collocated (motor angle and velocity), hence stable for any chain.
"""
from __future__ import annotations

import bisect
import math
from typing import Any, Sequence

import numpy as np

from flexdrive_common import fixed_math
from flexdrive_common.errors import ParameterError
from sensorless.measurement import FirstOrderLag
from sensorless.scales import RIG_MOTOR_INERTIA, RIG_SAMPLE_TIME, DriveScales


def ramp(tau: float, T: float) -> tuple[float, float, float]:
    """Raised-cosine blend 0 -> 1 over ``T`` s: value, first and second derivative."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= T:
        return 1.0, 0.0, 0.0
    a = math.pi / T
    sn, cs = fixed_math.sincos(a * tau)  # libm's sin/cos differ between CPUs
    return 0.5 * (1.0 - cs), 0.5 * a * sn, 0.5 * a * a * cs


class VelocityProfile:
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

    def excursion(self, h: float) -> tuple[float, float]:
        """The lowest and highest position (rad) on the grid of ``h`` s, and 0: at a
        segment's end, or inside one that reverses (a ramp from ``+v`` to ``-v``)."""
        ps = [0.0]
        for (T, u, w), t0 in zip(self.segments, self.starts):
            n = int(math.ceil(T / h)) if u * w < 0.0 else 1
            ps += [self.at(min(t0 + j * h, t0 + T))[0] for j in range(1, n + 1)]
        return min(ps), max(ps)

    def at(self, t: float) -> tuple[float, float, float]:
        """Position (rad), velocity (rad/s), acceleration (rad/s^2) at ``t``."""
        if t >= self.duration:
            T, u, w = self.segments[-1]
            return self.pos0[-1] + 0.5 * (u + w) * T + w * (t - self.duration), w, 0.0
        i = max(0, bisect.bisect_right(self.starts, t) - 1)  # np.searchsorted(side="right")
        T, u, w = self.segments[i]
        tau = t - self.starts[i]
        if u == w:
            return self.pos0[i] + u * tau, u, 0.0
        if self.cycloidal:
            c = 2.0 * math.pi / T  # r = tau/T - sin(2 pi tau/T)/(2 pi)
            sn, cs = fixed_math.sincos(c * tau)
            r = tau / T - sn / (2.0 * math.pi)
            dr = (1.0 - cs) / T
            R = tau * tau / (2.0 * T) + (cs - 1.0) / (c * 2.0 * math.pi)
        else:
            a = math.pi / T  # r = (1 - cos(pi tau/T))/2
            r, dr, _ = ramp(tau, T)
            R = 0.5 * (tau - fixed_math.sin(a * tau) / a)
        return self.pos0[i] + u * tau + (w - u) * R, u + (w - u) * r, (w - u) * dr


#: The fewest samples per period of the multi-sine's top line (a quarter of the sample rate).
MULTISINE_MIN_STEPS = 4


class MultiSine:
    """Motor-angle multi-sine ``sum_l a_l sin(w_l t + phi_l)`` (rad) on whole periods.

    ``lines``: integers l of the lines ``l f0``; ``f0`` is the requested fundamental
    rounded so that one period is ``N0`` whole samples of ``h``.  Schroeder phases
    ``-pi l (l-1) / L`` keep the velocity's crest factor low.
    """

    def __init__(self, f_init: float, h: float, n_lines: int, amplitude: float,
                 schroeder: bool = True) -> None:
        self.N0 = int(round(2.0 * math.pi / (f_init * h)))  # samples per period
        if self.N0 < MULTISINE_MIN_STEPS * n_lines:
            raise ParameterError("f_init", f_init, f"a period of {self.N0} samples at h = {h:g} s: "
                                 f"the top line, {n_lines} f_init, needs at least "
                                 f"{MULTISINE_MIN_STEPS} samples per period")
        self.f0 = 2.0 * math.pi / (self.N0 * h)
        ls = np.arange(1, n_lines + 1)
        self.w = ls * self.f0
        self.phase = -math.pi * ls * (ls - 1) / n_lines if schroeder else np.zeros(n_lines)
        self.amp = np.full(n_lines, float(amplitude))
        tt = np.arange(self.N0) * h
        s, c = fixed_math.sincos_array(self.w[:, None] * tt + self.phase[:, None])
        self.peak_speed = float(np.max(np.abs((self.amp[:, None] * self.w[:, None] * c).sum(axis=0))))
        #: the largest angle over a period (rad, from the mean)
        self.peak_angle = float(np.max(np.abs((self.amp[:, None] * s).sum(axis=0))))
        # per step in Python floats (a handful of lines: numpy's per-call cost dominates)
        self._lines = list(zip(self.w.tolist(), self.phase.tolist(), self.amp.tolist()))

    def at(self, t: float) -> tuple[float, float, float]:
        """Angle (rad), velocity (rad/s), acceleration (rad/s^2) at ``t``."""
        s = ds = dds = 0.0
        for w, ph, a in self._lines:  # summed line by line, in order
            arg = w * t + ph
            sn, cs = fixed_math.sincos(arg)
            s += a * sn
            ds += a * w * cs
            dds += a * (w * w) * sn
        return s, ds, -dds


#: The motor loop's rigid-body bandwidth (1/s) and damping (N m s/rad) on the rig
#: (:data:`sensorless.scales.RIG`), carried to a drive by its scales: ``wn`` = 0.29 / time,
#: ``kd`` = 2 zeta J_total wn with zeta = 0.75 on the told inertia (kd near
#: ``sqrt(k J_1)`` damps the modes; on the rig it is 0.55 of that).
MOTOR_LOOP_WN, MOTOR_LOOP_KD = 2.0, 5e-3
#: The loop's damping per ``sqrt(k J_1)`` once the chain's stiffness is known (the rig's
#: 5e-3 N m s/rad per its sqrt(0.1627 x 5.153e-4)): it damps the first mode as on the rig.
MOTOR_LOOP_KD_PER_SQRT_KJ = MOTOR_LOOP_KD / math.sqrt(0.1627 * 5.15299e-4)
#: The loop's integral gain per proportional gain (1/s) on the rig (time^-1).
MOTOR_LOOP_KI_PER_KP = 0.5
#: The velocity filter's cut-off (rad/s) per sample rate, ``0.5 / h``.  The loop's
#: velocity path lags by two samples (the count difference, the command applied one step
#: later, its hold) plus this filter; collocated damping stays passive while the lag is
#: below 90 deg, which holds for chain modes up to ``0.43 / h`` (``0.35 / h`` at the former
#: ``0.3 / h``, where a chain 16x stiffer than the rig, its top mode at 0.36 / h, made the
#: loop oscillate at the current limit).  A wider filter reaches further but passes more
#: of a coarse encoder's count noise (docs/design.md, "The experiments' motor loop").
MOTOR_LOOP_GVEL_H = 0.5


def _passive_edge(g: float) -> float:
    """``w h`` where two samples of delay and a first-order filter at ``g / h`` lag 90
    deg: ``2 x + atan(x / g) = pi / 2``, i.e. ``x sin 2x = g cos 2x``, by bisection
    (fixed_math's sin and cos: libm's differ between CPUs)."""
    lo, hi = 0.0, 0.25 * math.pi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        sn, cs = fixed_math.sincos(2.0 * mid)
        lo, hi = (mid, hi) if mid * sn < g * cs else (lo, mid)
    return lo


#: ``w h`` up to which the rig's velocity path (two samples, the filter at
#: ``MOTOR_LOOP_GVEL_H / h``) stays passive: 0.43.
MOTOR_LOOP_PASSIVE_H = _passive_edge(MOTOR_LOOP_GVEL_H)
#: The widest velocity filter (per sample rate): at the Nyquist rate, a filter no more.
MOTOR_LOOP_GVEL_MAX_H = math.pi


def velocity_filter_h(current_bandwidth: float, h: float) -> float:
    """The motor loop's velocity filter cut-off per sample rate (``g h``) for a current
    loop of ``current_bandwidth`` (rad/s; 0 ideal or not yet known): the filter and the
    current loop in series lag at :data:`MOTOR_LOOP_PASSIVE_H` as the rig's filter alone,
    so the loop stays passive as far up (both low-pass the count's noise on its way to
    the chain); at most :data:`MOTOR_LOOP_GVEL_MAX_H` where the current loop alone lags
    more (then the edge is lower: a run that oscillates is slowed)."""
    if current_bandwidth <= 0.0:
        return MOTOR_LOOP_GVEL_H
    x, g, b = MOTOR_LOOP_PASSIVE_H, MOTOR_LOOP_GVEL_H, current_bandwidth * h
    # tan of the filter's lag, atan(x/g) - atan(x/b), by the difference formula (no libm)
    t = (x / g - x / b) / (1.0 + x * x / (g * b))
    if t <= x / MOTOR_LOOP_GVEL_MAX_H:
        return MOTOR_LOOP_GVEL_MAX_H
    return x / t
#: The loop's damping per ``J_m / h`` at most (the rig's, 5e-3 N m s/rad x 1 ms /
#: 2.09e-5 kg m^2 = 0.24).  Above the chain's modes the motor feels its own inertia
#: only; there the velocity loop crosses over at ``kd / J_m`` = 0.24 / h, where the two
#: samples of delay and the filter leave a phase margin of 37 deg.  A larger ``kd``
#: (the chain's ``MOTOR_LOOP_KD_PER_SQRT_KJ`` rule on a stiff chain, or a drive whose
#: motor is light against its loads) would oscillate there.
MOTOR_LOOP_KD_MAX_H = MOTOR_LOOP_KD * RIG_SAMPLE_TIME / RIG_MOTOR_INERTIA
#: The most of the peak torque ``k_t i_max`` one count's step of the count-difference
#: velocity (``q / h``) may make through ``kd``: half, the other half left to the
#: experiment's own command and the friction.  The velocity steps by ``q / h`` whenever a
#: count edge falls in a sample, so on a coarse encoder at a short sample time a ``kd``
#: made for the chain turns the count noise into a command at the current limit (seen:
#: a single load at 338-375 rad/s, 500-1000 counts, 0.26-0.3 ms, ``kd q / h`` 1-3.5x the
#: peak torque: experiment 2 sat at the limit and faulted).  The rig's loop takes 4.8 % at
#: 8000 counts, 39 % at 1000.
MOTOR_LOOP_COUNT_TORQUE_SHARE = 0.5


class MotorLoop:
    """Collocated PID on the motor's count angle with rigid-body feed-forward.

    Torque command ``J_ff a_ref + kp e + kd (w_ref - w_f) + ki int e + friction ff``,
    divided by ``k_t`` (A).  ``w_f`` is ``omega_m`` through a first-order lag at
    ``MOTOR_LOOP_GVEL_H / h`` (the count-difference velocity is quantised).  Collocated
    PD is passive, so the loop is stable for any chain whose modes lie where the velocity
    path lags less than 90 deg.  The gains are the rig's carried by ``scales``
    (:mod:`sensorless.scales`: a drive scaled in torque or time gets the same loop in its
    own units), in a slower time where the motor's inertia ``J_m`` (kg m^2) caps ``kd``
    (:data:`MOTOR_LOOP_KD_MAX_H`), so the rigid-body damping ratio stays the rig's;
    ``chain_kd`` (N m s/rad), once a stiffness is known, damps the chain's first mode as
    the rig's ``kd`` damps the rig's, within the same cap.  ``slowdown`` (>= 1) divides
    the cap, and a slowed loop (``slowdown`` > 1: a rerun after a run whose command sat
    at the current limit, the loop oscillating on a lag these rules do not know) has no
    velocity filter: its path then lags its two samples only, passive up to ``0.79 / h``,
    and the halved ``kd`` keeps the count noise's torque near the filtered loop's.
    ``current_bandwidth`` (rad/s, 0 ideal or unknown), the identified current loop's:
    the velocity filter widens by its lag (:func:`velocity_filter_h`; the fault hold).
    ``count`` (rad, 0 for an ideal encoder): ``kd`` is also capped so that one count's
    velocity step makes at most :data:`MOTOR_LOOP_COUNT_TORQUE_SHARE` of ``k_t i_max``.
    """

    def __init__(self, J_ff: float, k_t: float, h: float, i_max: float,
                 scales: DriveScales, J_m: float, chain_kd: float | None = None,
                 slowdown: float = 1.0, current_bandwidth: float = 0.0,
                 count: float = 0.0) -> None:
        if not slowdown >= 1.0:
            raise ParameterError("slowdown", slowdown, "must be >= 1")
        self.J_ff, self.k_t, self.h, self.i_max = J_ff, k_t, h, i_max
        # MOTOR_LOOP_KD_MAX_H J_m / h, as ratios to the rig's (exactly the rig's kd there)
        kd_max = MOTOR_LOOP_KD * (J_m / RIG_MOTOR_INERTIA) * (RIG_SAMPLE_TIME / h) / slowdown
        if count > 0.0:
            kd_max = min(kd_max, MOTOR_LOOP_COUNT_TORQUE_SHARE * k_t * i_max * h / count / slowdown)
        kd = MOTOR_LOOP_KD * scales.factor(inertia=1, time=-1)
        if kd > kd_max:  # the rig's loop, slowed until its kd is within the cap
            scales = scales.with_time(scales.time * (kd / kd_max))
            kd = kd_max
        wn = MOTOR_LOOP_WN * scales.factor(time=-1)
        self.kp = J_ff * wn * wn
        self.kd = kd if chain_kd is None else min(chain_kd, kd_max)
        self.ki = self.kp * (MOTOR_LOOP_KI_PER_KP * scales.factor(time=-1))
        g = MOTOR_LOOP_GVEL_MAX_H if slowdown > 1.0 else velocity_filter_h(current_bandwidth, h)
        self.vel = FirstOrderLag(g / h, h)
        self.integ = 0.0

    def step(self, theta_m: float, omega_m: float, ref: tuple[float, float, float],
             tau_ff: float = 0.0) -> float:
        """One sample: count angle (rad), velocity (rad/s), reference (rad, rad/s,
        rad/s^2) and an extra feed-forward torque (N m); returns the command (A)."""
        wf = self.vel.step(omega_m)
        e = ref[0] - theta_m
        self.integ += self.h * e
        tau = (self.J_ff * ref[2] + self.kp * e + self.kd * (ref[1] - wf)
               + self.ki * self.integ + tau_ff)
        return max(-self.i_max, min(self.i_max, tau / self.k_t))

    def get_state(self) -> dict[str, Any]:
        return {"vel": self.vel.get_state(), "integ": self.integ}

    def set_state(self, s: dict[str, Any]) -> None:
        self.vel.set_state(s["vel"])
        self.integ = float(s["integ"])
