"""The two off-line identification experiments (paper Sec. 2.2-2.4, 4.1-4.2): they drive
the motor and record; the fits (:mod:`sensorless.fits`) are pure functions of what they
recorded.

Both are step-wise: the supervisor calls ``step(sample)`` once per sample (a
:class:`~sensorless.measurement.Sample`) and applies the returned current command (A)
one step later.  ``get_state``/``set_state`` carry every recorded sample, so a restore
is bit-exact.

Experiment 1, :class:`ActuatorExperiment` (actuator and friction).
    A collocated PID on the motor's count angle drives a velocity profile of ramps and
    plateaus at ``+v1, -v1, +v2, -v2`` that integrates to zero, so the run ends at rest
    where it started.  Its fit is :func:`sensorless.fits.fit_actuator`.

Experiment 2, :class:`ChainExperiment` (stiffness and damping, Eq. 10-15).
    The same loop tracks a drift velocity (forward, then backward, back to angle 0) plus
    a multi-sine on ``l f0``, ``l = 1..5`` (``excitation`` 1), or the paper's single sine
    at ``f0`` (``excitation`` 0); ``f0`` is ``f_init`` rounded to whole samples per
    period.  The drift keeps the motor from reversing, so Coulomb friction is a constant
    torque, off the lines (within a ``travel_limit`` the drift cannot take, the
    excitation runs about the start and the identified friction is taken off the
    current, :meth:`ChainExperiment.records`).  One whole period per direction is analysed
    (:attr:`ChainExperiment.windows`).  Its fits are
    :func:`sensorless.fits.fit_impedance` and :func:`sensorless.fits.fit_paper_regression`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flexdrive_common.errors import ParameterError, require_non_negative, require_positive
from flexdrive_common.chain import modal_frequencies
from sensorless.config import MULTISINE_LINES, NOMINAL_J, DriveData, IdentificationConfig
from sensorless.estimates import ActuatorEstimate
from sensorless.excitation import (MOTOR_LOOP_KD_PER_SQRT_KJ, MULTISINE_MIN_STEPS, MotorLoop, MultiSine,
                                   VelocityProfile, ramp)
from sensorless.measurement import Sample
from sensorless.monitor import LimitWatch, MonitorConfig
from sensorless.scales import DriveScales

#: The fundamental (rad/s) the chain experiment's times and amplitudes were measured at.
F_INIT_RIG = 1.0
#: The rig's first mode (rad/s, its nominal data): against it the rig's band,
#: ``F_INIT_RIG`` .. 5 ``F_INIT_RIG``, tops out at 0.30 of the first mode, low enough to
#: stay quasi-rigid and high enough for the ``w^2`` term that separates the torque
#: scale from the stiffness (docs/design.md, section 2.3).
W1_RIG = float(modal_frequencies(2.09e-5, NOMINAL_J, 0.1627)[0])
#: Steps of the band per octave: a third of an octave (ISO 266's series), so a first
#: mode known within +-12 % puts the band where the rig's stands.
BAND_STEPS_PER_OCTAVE = 3
#: Most runs of experiment 2 while the band is placed (and the loop slowed).
BAND_RUNS = 4
#: The share of a run's commands at the current limit beyond which an experiment runs
#: again with its motor loop twice slower (and no velocity filter: MotorLoop).  The drift and the excitation ask at most the
#: rig's share of the peak torque (the rig's runs never reach the limit), so a command at
#: the limit is the loop's own oscillation or count noise through its damping, which
#: leaves the lines unreadable (k's interval 8 % .. 2e5 % on the drives it was seen on).
SATURATION_SHARE_MAX = 0.01
#: The most analysis periods a rerun of experiment 2 takes, per the first run's: k's
#: interval falls as one over the root of the data (4x: half the interval).
PERIODS_FACTOR_MAX = 4
#: Over the first half of experiment 1's final rest the motor loop's command carries a
#: square wave at half the sample rate of this share of ``i_max``, so that the current
#: loop's lag shows behind a fine encoder too (the loop then hardly moves its command
#: between steps).  A jump of a tenth of ``i_max`` every step shows a pole of 0.05 per step
#: as 0.005 ``i_max``, above a sensor noise of 0.0067 ``i_max``, over 600 or more steps;
#: at half the sample rate the motor only jiggles by about ``0.05 (J/J_m) (h/time)^2 / 4``
#: rad, and the second half of the rest lets the loop settle before experiment 2
#: (docs/design.md, section 3.2).
CURRENT_PROBE_SHARE = 0.05
#: Samples either side over which experiment 1's fit reads the direction of motion from
#: the count angle (:func:`sensorless.fits.fit_actuator`).
DIRECTION_PAD_STEPS = 25
#: Most runs of experiment 1: the first, and up to three slowed after a saturated one:
#: 2x (the first rerun: no velocity filter, passive up to ``0.79 / h``), then by
#: :data:`EXP1_SLOWDOWN_STEP` each, 8x and 32x.
EXP1_RUNS = 4
#: How much slower each further rerun of experiment 1 runs.  Beyond ``0.79 / h`` even the
#: unfiltered velocity path lags more than 90 deg at the chain's top mode (sooner behind a
#: slow current loop), so the loop's damping there is negative in proportion to ``kd``;
#: each rerun divides it until the chain's own damping outweighs it (two loads at
#: 0.82 / h behind a current loop at 3 / h: within the limit at 8x, tests/test_motor_loop.py;
#: at 0.6 / h behind one at 0.8 / h: at 16x).  A factor of 4, not 2, reaches 32x in three
#: reruns, each of which oscillates at the limit for up to the monitor's window before it
#: is stopped, on a drive no slower loop holds.
EXP1_SLOWDOWN_STEP = 4.0
#: A run whose command sits at the current limit for more than this share of the
#: monitor's window (its ``duty_limit``) is stopped at once (``oscillating``).
DUTY_MAX = MonitorConfig().duty_limit


def band_for(w1: float) -> float:
    """Experiment 2's fundamental (rad/s) for a chain whose first mode is ``w1`` (rad/s):
    the rig's band moved with the mode, on a third-octave grid through ``F_INIT_RIG``
    (exactly 1 rad/s for the rig's own).  NaN for a ``w1`` not finite and positive (the
    run did not see the chain: the supervisor then moves two octaves up)."""
    if not (math.isfinite(w1) and w1 > 0.0):
        return math.nan
    steps = round(BAND_STEPS_PER_OCTAVE * math.log2(w1 / W1_RIG))
    return F_INIT_RIG * 2.0 ** (steps / BAND_STEPS_PER_OCTAVE)


#: How far (octaves) a band may sit from the rig's placement against the first mode
#: before experiment 2 runs again: half an octave either way (the stiffness half to twice
#: the rig's at its inertias), which holds the rig's band over the range it was validated
#: on (k -32 .. +54 %) and keeps every line below 0.42 of the first mode (the
#: identification check asks for 0.6).
BAND_TOLERANCE_OCTAVES = 0.5


def highest_band(top_line_per_f: float, h: float) -> float:
    """The highest fundamental (rad/s) on the band's third-octave grid whose top line
    (``top_line_per_f`` times it) keeps ``MULTISINE_MIN_STEPS`` samples per period at
    ``h`` s."""
    f_max = 2.0 * math.pi / (MULTISINE_MIN_STEPS * h * top_line_per_f)
    steps = math.floor(BAND_STEPS_PER_OCTAVE * math.log2(f_max / F_INIT_RIG) + 1e-9)
    return F_INIT_RIG * 2.0 ** (steps / BAND_STEPS_PER_OCTAVE)


def band_stands(f_init: float, w1: float) -> bool:
    """Whether the band on ``f_init`` (rad/s) suits a chain whose first mode is ``w1``
    (rad/s): within :data:`BAND_TOLERANCE_OCTAVES` of the rig's placement."""
    return abs(math.log2((f_init / w1) / (F_INIT_RIG / W1_RIG))) <= BAND_TOLERANCE_OCTAVES


@dataclass(frozen=True)
class Records:
    """What an experiment recorded, one entry per sample (SI units).

    Attributes:
        h: sample time (s).
        i_a: measured current (A).
        omega_m: count-difference velocity (rad/s).
        tau_hat: disturbance observer's reflected torque (N m); empty in experiment 1.
        theta_m0: the count angle before the first sample (rad).
        i_ref: the command computed at each sample (A), applied over the step after it
            (the current-loop fit, :func:`sensorless.current.fit_current_loop`).
        i_coulomb: the identified Coulomb friction as current at each sample (A), at the
            direction the counts moved (:meth:`ChainExperiment.records`), taken off ``i_a``
            before the line spectra; empty where the motor does not reverse in the analysis
            (the friction is then constant, off the lines).
    """

    h: float
    i_a: np.ndarray
    omega_m: np.ndarray
    tau_hat: np.ndarray
    theta_m0: float = 0.0
    i_ref: np.ndarray = field(default_factory=lambda: np.zeros(0))
    i_coulomb: np.ndarray = field(default_factory=lambda: np.zeros(0))


class _Experiment:
    """What both experiments share: ``n_steps`` samples of ``h`` s, counted by ``k``."""

    def __init__(self, h: float) -> None:
        self.h = h
        self.k = 0
        self.n_steps = 0
        #: the commands against the current limit (:meth:`_watch`)
        self.limit = LimitWatch(math.inf, self.h, math.inf)
        self.t_watch = math.inf
        self.i_a: list[float] = []
        self.omega_m: list[float] = []
        self.tau_hat: list[float] = []
        self.i_ref: list[float] = []
        self.theta_m0 = 0.0

    @property
    def duration(self) -> float:
        """Simulated duration (s)."""
        return self.n_steps * self.h

    @property
    def done(self) -> bool:
        """All samples taken."""
        return self.k >= self.n_steps

    def _record(self, s: Sample, tau: bool) -> None:
        if self.k < self.n_steps:
            self.i_a.append(s.i_a)
            self.omega_m.append(s.omega_m)
            if tau:
                self.tau_hat.append(s.tau_ref_hat)
        self.k += 1

    def _watch(self, i_max: float, t_window: float) -> None:
        """Watch the commands against ``i_max`` (A) over ``t_window`` (s): :attr:`oscillating`."""
        self.limit, self.t_watch = LimitWatch(i_max, self.h, t_window), float(t_window)

    def _command(self, u: float) -> float:
        """Record the command computed at the sample just recorded; returns it."""
        if len(self.i_ref) < self.n_steps:
            self.i_ref.append(u)
        self.limit.step(u)
        return u

    @property
    def oscillating(self) -> bool:
        """The command at the current limit for more than ``DUTY_MAX`` of the last
        ``t_watch`` s: the motor loop oscillates (the experiments' references ask at most
        the rig's share of the peak torque), and the run is stopped."""
        return self.k * self.h >= self.t_watch and self.limit.duty > DUTY_MAX

    @property
    def duty(self) -> float:
        """The share of the commands at the current limit over the last ``t_watch`` s."""
        return self.limit.duty

    @property
    def saturated_share(self) -> float:
        """The share of the commands so far at the current limit (0 .. 1)."""
        at = self.limit.at_limit
        return sum(abs(u) >= at for u in self.i_ref) / len(self.i_ref) if self.i_ref else 0.0

    def records(self) -> Records:
        """The recorded arrays (after :attr:`done`)."""
        if not self.done:
            raise ParameterError(type(self).__name__, self.k, f"records before done ({self.n_steps} samples)")
        return Records(self.h, np.asarray(self.i_a), np.asarray(self.omega_m),
                       np.asarray(self.tau_hat), self.theta_m0, np.asarray(self.i_ref))

    def get_state(self) -> dict[str, Any]:
        return {"k": self.k, "loop": self.loop.get_state(), "limit": self.limit.get_state(),
                "i_a": list(self.i_a),
                "omega_m": list(self.omega_m), "tau_hat": list(self.tau_hat),
                "i_ref": list(self.i_ref), "theta_m0": self.theta_m0, **self._extra_state()}

    def set_state(self, s: dict[str, Any]) -> None:
        self.k = int(s["k"])
        self.loop.set_state(s["loop"])
        self.limit.set_state(s["limit"])
        self.i_a = [float(v) for v in s["i_a"]]
        self.omega_m = [float(v) for v in s["omega_m"]]
        self.tau_hat = [float(v) for v in s["tau_hat"]]
        self.i_ref = [float(v) for v in s["i_ref"]]
        self.theta_m0 = float(s["theta_m0"])
        self._set_extra_state(s)

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _set_extra_state(self, s: dict[str, Any]) -> None:
        pass


class ActuatorExperiment(_Experiment):
    """Experiment 1: plateaus at ``+v1, -v1, +v2, -v2`` (rad/s) between smooth ramps.

    Args:
        drive: nominal ``J_m_nom``, ``k_t_nom``, the known ``J``, ``i_max``, ``h``.
        speeds: the two plateau speeds (rad/s) on the rig, each run in both directions.
        t_ramp, t_plateau, t_window: ramp and plateau durations and the averaging window
            at the end of each plateau (s) on the rig.
        t_rest, t_final: rest before the first ramp and after the last (s) on the rig.
        cycloidal: cycloidal ramps (less ringing) instead of raised-cosine ones.
        slowdown: the motor loop's (:class:`~sensorless.excitation.MotorLoop`): a rerun's,
            after a run whose command sat at the current limit.
        theta_m0: the count angle at the start (rad): the profile runs from it.
        time_factor: the run's times (and its motor loop's, as ``slowdown``) this many
            times the drive's: a rerun on a chain whose first mode is this much slower than
            the rig's (the speeds kept, so the travel grows with it).
        travel_limit: the farthest the reference may go from the start (rad; 0: free);
            beyond it the profile is centred on the start and its speeds scaled by
            :attr:`speed_factor` (docs/design.md, section 3.3); refused (ParameterError)
            where the slower plateau would cross a count in more than
            :data:`DIRECTION_PAD_STEPS` samples.

    The speeds and times are the rig's (:data:`sensorless.scales.RIG`), carried to the
    drive by its experiments' time (:meth:`~sensorless.scales.DriveScales.for_experiments`):
    speeds 0.29 and 0.86 / time, ramps 5.6 x time, so the ramps take at most the rig's
    share of the peak torque, and the travel is the rig's.
    """

    def __init__(self, drive: DriveData, speeds: tuple[float, float] = (2.0, 6.0),
                 t_ramp: float = 0.8, t_plateau: float = 1.1, t_window: float = 0.75,
                 t_rest: float = 0.3, t_final: float = 1.2, cycloidal: bool = True,
                 slowdown: float = 1.0, theta_m0: float = 0.0, travel_limit: float = 0.0,
                 time_factor: float = 1.0) -> None:
        super().__init__(drive.sample_time)
        require_non_negative("travel_limit", travel_limit)
        if not time_factor >= 1.0:
            raise ParameterError("time_factor", time_factor, "must be >= 1")
        for name, val in (("t_ramp", t_ramp), ("t_plateau", t_plateau), ("t_window", t_window)):
            require_positive(name, val)
        if not (len(speeds) == 2 and 0.0 < speeds[0] < speeds[1]):
            raise ParameterError("speeds", speeds, "two speeds, 0 < v1 < v2")
        if not t_window <= t_plateau:
            raise ParameterError("t_window", t_window, "must not exceed t_plateau")
        # the rig's speeds and times carried to this drive (sensorless.scales): the same
        # share of the peak torque on the ramps, the same travel
        scales = DriveScales.for_experiments(drive)
        ft = scales.factor(time=1) * float(time_factor)
        v1, v2 = float(speeds[0]) * scales.factor(time=-1), float(speeds[1]) * scales.factor(time=-1)
        times = (t_rest * ft, t_ramp * ft, t_plateau * ft, t_window * ft, t_final * ft)
        seg, self.plateaus = self._segments(v1, v2, 0.0, *times)
        #: the speeds' factor that fits ``travel_limit`` (1: the free profile)
        self.speed_factor = 1.0
        lo, hi = VelocityProfile(seg, cycloidal=cycloidal).excursion(self.h)
        limit = float(travel_limit)
        if limit > 0.0 and max(-lo, hi) > limit:
            # about the start: centred by a slow move before and after, and every speed
            # (and so every position) scaled to fit the limit
            self.speed_factor = f = min(1.0, limit / (0.5 * (hi - lo)))
            v_min = drive.count / (DIRECTION_PAD_STEPS * self.h)
            if f * v1 < v_min:
                raise ParameterError(
                    "travel_limit", limit,
                    f"experiment 1 needs at least {v_min / v1 * 0.5 * (hi - lo):.3g} rad either side "
                    f"of its start: its slower plateau, {v1:.3g} rad/s on a free drive, must cross a "
                    f"count in {DIRECTION_PAD_STEPS} samples ({v_min:.3g} rad/s) for the fit to read "
                    "its direction")
            seg, self.plateaus = self._segments(f * v1, f * v2, -0.5 * f * (hi + lo), *times)
        self.profile = VelocityProfile(seg, cycloidal=cycloidal)
        self.n_steps = int(round(self.profile.duration / self.h))
        self.J_total = drive.J_m_nom + float(sum(drive.J))
        self.loop = MotorLoop(self.J_total, drive.k_t_nom, self.h, drive.i_max, scales,
                              drive.J_m_nom, slowdown=slowdown * float(time_factor),
                              count=drive.count)
        self._watch(drive.i_max, MonitorConfig().scaled(scales).t_window * float(time_factor))
        self.theta_m0 = float(theta_m0)
        #: the current-loop probe (:data:`CURRENT_PROBE_SHARE`): its first sample and
        #: length (the first half of the final rest) and its amplitude (A)
        n_final = min(int(round(times[4] / self.h)), self.n_steps)
        self.probe_from, self.n_probe = self.n_steps - n_final, n_final // 2
        self.probe_amplitude = CURRENT_PROBE_SHARE * drive.i_max

    def _segments(self, v1: float, v2: float, centre: float, t_rest: float, t_ramp: float,
                  t_plateau: float, t_window: float, t_final: float
                  ) -> tuple[list[tuple[float, float, float]], list[tuple[int, int, float]]]:
        """The profile's segments and plateau windows (module docstring), moved by
        ``centre`` (rad) before the first plateau and back after the last, each move a
        ramp up and down over ``t_ramp`` each (at most 0.56 of the profile's largest
        acceleration, the ramp from ``+v2`` to ``-v2``)."""
        t_move = t_ramp
        v_c = centre / t_move  # two ramps of t_move move by v_c t_move / 2 each
        seg = [(t_rest, 0.0, 0.0)]
        if centre != 0.0:
            seg += [(t_move, 0.0, v_c), (t_move, v_c, 0.0)]
        seg.append((t_ramp, 0.0, v1))
        plateaus: list[tuple[int, int, float]] = []
        levels = [v1, -v1, v2, -v2]
        t = sum(T for T, _, _ in seg)
        for i, v in enumerate(levels):
            seg.append((t_plateau, v, v))
            k1 = int(round((t + t_plateau) / self.h))
            plateaus.append((k1 - int(round(t_window / self.h)), k1, v))
            t += t_plateau
            nxt = levels[i + 1] if i + 1 < len(levels) else 0.0
            seg.append((t_ramp, v, nxt))
            t += t_ramp
        if centre != 0.0:
            seg += [(t_move, 0.0, -v_c), (t_move, -v_c, 0.0)]
        seg.append((t_final, 0.0, 0.0))
        return seg, plateaus

    def reference(self, k: int) -> tuple[float, float, float]:
        """The motor reference at step ``k`` (rad, rad/s, rad/s^2)."""
        p, v, a = self.profile.at(k * self.h)
        return p + self.theta_m0, v, a

    def step(self, s: Sample) -> float:
        """Record the sample and return the current command (A): the motor loop's, with
        the current-loop probe (:data:`CURRENT_PROBE_SHARE`) over the final rest's first
        half."""
        k = self.k
        self._record(s, tau=False)
        u = self.loop.step(s.theta_m, s.omega_m, self.reference(self.k))
        if self.probe_from <= k < self.probe_from + self.n_probe:  # within the loop's limit
            u += self.probe_amplitude if k % 2 else -self.probe_amplitude
            u = max(-self.loop.i_max, min(self.loop.i_max, u))
        return self._command(u)


class ChainExperiment(_Experiment):
    """Experiment 2: drift plus excitation, forward then back, with analysis windows.

    Args:
        drive: the known drive data.
        ident: ``f_init``, ``excitation`` and ``travel_limit`` (beyond it: no drift, the
            excitation about the start, :attr:`oscillates`).
        k_est: a stiffness estimate (N m/rad) from an earlier run: the motor loop's
            damping is then made for it (:data:`~sensorless.excitation.MOTOR_LOOP_KD_PER_SQRT_KJ`).
        f_init: the fundamental of this run (rad/s); None: ``ident``'s, or with
            ``f_init`` -1 the rig's first band (:data:`F_INIT_RIG`) in the drive's time.
        actuator: experiment 1's result (the loop's ``k_t`` and friction feed-forward).
        n_lines: lines of the multi-sine.
        amplitude: motor-angle amplitude per line of the multi-sine (rad).
        sine_amplitude: motor-angle amplitude of the single sine (rad).
        drift: drift speed as a multiple of the excitation's peak speed (> 1: no reversal).
        t_ramp, t_settle: ramp and settling times (s) before each analysis period (the
            closed loop's transients leak into the lines: 3 s keeps k's interval below
            0.5 % also on a heavier chain).
        t_final: rest at the end (s).
        theta_m0: the count angle at the start (rad); the reference is absolute.
        slowdown: the motor loop's (:class:`~sensorless.excitation.MotorLoop`): a rerun's,
            after a run whose command sat at the current limit.
        periods_factor: times as many analysis periods (a rerun's, after a run whose
            interval on k was too wide).

    The amplitudes and times are the rig's with ``f_init`` = 1 rad/s
    (:data:`sensorless.scales.RIG`): times scale with the slower of the excitation's
    period and the drive's time (``t_settle`` 0.48 periods on the rig), the multi-sine's
    amplitude with ``1 / (time f_init)^2`` above the rig's band (the same share of the
    peak torque) and not beyond the rig's 0.3 rad below it; the paper's single sine keeps
    its angle.
    """

    def __init__(self, drive: DriveData, ident: IdentificationConfig, actuator: ActuatorEstimate,
                 f_init: float | None = None, k_est: float | None = None,
                 n_lines: int = MULTISINE_LINES, amplitude: float = 0.3,
                 sine_amplitude: float = 2.0, drift: float = 1.25, t_ramp: float = 1.5,
                 t_settle: float = 3.0, t_final: float = 1.0, theta_m0: float = 0.0,
                 slowdown: float = 1.0, periods_factor: int = 1) -> None:
        super().__init__(drive.sample_time)
        if int(periods_factor) != periods_factor or periods_factor < 1:
            raise ParameterError("periods_factor", periods_factor, "must be an integer >= 1")
        scales = DriveScales.for_experiments(drive)  # the experiments' time (and the loop's)
        self._watch(drive.i_max, MonitorConfig().scaled(scales).t_window)
        if int(n_lines) != n_lines or n_lines < 1:
            raise ParameterError("n_lines", n_lines, "must be an integer >= 1")
        for name, val in (("amplitude", amplitude), ("sine_amplitude", sine_amplitude),
                          ("t_ramp", t_ramp)):
            require_positive(name, val)
        for name, val in (("t_settle", t_settle), ("t_final", t_final)):
            require_non_negative(name, val)
        if not drift > 1.0:
            raise ParameterError("drift", drift, "must be > 1 (the motor must not reverse)")
        self.act = actuator
        self.multisine = ident.excitation == 1
        h = self.h
        if f_init is None:  # the first band of f_init -1: the rig's, in this drive's time
            f_init = (F_INIT_RIG * scales.factor(time=-1) if ident.auto_band
                      else ident.f_init)
        require_positive("f_init", f_init)
        self.f_init = float(f_init)
        self.top_line = ident.top_line(self.f_init)
        # the rig's values carried to this band and drive (sensorless.scales; the
        # rigid-body torque of a line is J_total a w^2, a share of torque = inertia/time^2)
        per = F_INIT_RIG / self.f_init
        ft = scales.factor(time=1)
        # settling: the slower of the band's and the motor loop's time (the loop's
        # transients leak into the lines; its gains are in the drive's time)
        slow = max(per, ft)
        t_ramp, t_settle, t_final = t_ramp * slow, t_settle * slow, t_final * slow
        # the rig's share of the peak torque, and at most the rig's angle: in the drive's
        # own time (the torque's), not the experiments' (no shorter than the rig's in
        # samples), which at a long sample time would leave a light chain's lines a small
        # share of the torque and, on a coarse encoder, a fraction of a count
        ft_own = DriveScales.of(drive).factor(time=1)
        amplitude = amplitude * min(1.0, (per / ft_own) ** 2)
        self.sine = (MultiSine(self.f_init, h, n_lines, amplitude) if self.multisine
                     else MultiSine(self.f_init, h, 1, sine_amplitude))
        self.N0, self.lines_w = self.sine.N0, self.sine.w
        lines_n = n_lines if self.multisine else 1
        # whole periods analysed per direction: as many as take the rig's one period in
        # this drive's time (a band above the rig's gets more periods: the same data)
        rig_period = 2.0 * math.pi / F_INIT_RIG * ft
        self.periods = max(1, int(round(rig_period / (self.N0 * h)))) * int(periods_factor)
        n_win = self.periods * self.N0
        T1 = t_settle + n_win * h

        def drift_profile(v_d: float) -> VelocityProfile:
            return VelocityProfile([(t_ramp, 0.0, v_d), (T1, v_d, v_d), (t_ramp, v_d, -v_d),
                                    (T1, -v_d, -v_d), (t_ramp, -v_d, 0.0), (t_final, 0.0, 0.0)])

        self.drift_profile = drift_profile(drift * self.sine.peak_speed)
        lo, hi = self.drift_profile.excursion(h)
        limit = ident.travel_limit
        #: about the start, without the drift: the travel the drift needs is beyond
        #: ``travel_limit``; the excitation's amplitude is then scaled to fit it too
        #: (:attr:`amplitude_factor`), and the Coulomb friction, which now flips on the
        #: lines, is taken off the current before the fit (:attr:`Records.i_coulomb`)
        self.oscillates = limit > 0.0 and max(-lo, hi) + self.sine.peak_angle > limit
        #: the excitation's amplitude factor that fits ``travel_limit`` (1: the free one)
        self.amplitude_factor = 1.0
        if self.oscillates:
            self.amplitude_factor = min(1.0, limit / self.sine.peak_angle)
            self.sine = MultiSine(self.f_init, h, lines_n,
                                  self.amplitude_factor * (amplitude if self.multisine else sine_amplitude))
            self.drift_profile = drift_profile(0.0)
        self.t_ramp = t_ramp
        self.t_env_off = t_ramp + 2 * T1 + t_ramp  # the envelope ramps down with the drift
        k_end1 = int(round((t_ramp + T1) / h))
        k_end2 = int(round((2 * t_ramp + 2 * T1) / h))
        #: the analysis periods (first sample, last+1), forward and backward
        self.windows = ((k_end1 - n_win, k_end1), (k_end2 - n_win, k_end2))
        self.n_steps = int(round(self.drift_profile.duration / h))
        self.S_total = float(sum(drive.J))
        chain_kd = (None if k_est is None
                    else MOTOR_LOOP_KD_PER_SQRT_KJ * math.sqrt(k_est * drive.J[0]))
        # in the band's time where it is slower than the drive's (as the times above):
        # against a chain that much softer than the rig's, a loop in the drive's time pins
        # the motor and leaves the chain undamped by it (docs/design.md, section 3.3)
        self.loop = MotorLoop(drive.J_m_nom + self.S_total, actuator.k_t, h, drive.i_max,
                              scales, drive.J_m_nom, chain_kd,
                              slowdown * max(1.0, per / ft), count=drive.count)
        self.theta_m0 = float(theta_m0)
        self.w_hat = 0.0  # rigid-motion velocity (Eq. 10, c1 = c2 = 0), end of step
        self.theta_hat_rigid = 0.0

    def reference(self, k: int) -> tuple[float, float, float]:
        """Motor reference at step ``k``: drift plus enveloped excitation (rad, rad/s, rad/s^2)."""
        t = k * self.h
        p, v, a = self.drift_profile.at(t)
        e_on, de_on, dde_on = ramp(t, self.t_ramp)
        e_off, de_off, dde_off = ramp(t - self.t_env_off, self.t_ramp)
        e, de, dde = e_on - e_off, de_on - de_off, dde_on - dde_off
        s, ds, dds = self.sine.at(t)
        return p + e * s, v + de * s + e * ds, a + dde * s + 2 * de * ds + e * dds

    def step(self, s: Sample) -> float:
        """Record the sample, update the online rigid-motion estimate (Eq. 10 with
        c1 = c2 = 0, trapezoidal), return the current command (A)."""
        w_new = self.w_hat + self.h * s.tau_ref_hat / self.S_total
        self.theta_hat_rigid += 0.5 * self.h * (self.w_hat + w_new)
        self.w_hat = w_new
        self._record(s, tau=True)
        ref = self.reference(self.k)
        # friction, and holding experiment 1's load torque
        ff = self.act.k_t * self.act.friction_current(ref[1]) - self.act.tau_load
        return self._command(self.loop.step(s.theta_m, s.omega_m, ref, ff))

    def records(self) -> Records:
        """The recorded arrays (after :attr:`done`), with the Coulomb friction's current
        where the run :attr:`oscillates`: at the direction the counts moved in over the
        samples either side (the centred count difference; 0 where none was crossed), which
        dates a reversal within a sample.  Read from the reference's direction instead, the
        loop's lag at each reversal left k 0.3 % / 1.1 % off (interval 1.3 / 2.8 %) on the rig
        at 0.5 / 2 rad (Coulomb 0.2 / 1 mN m), against 0.0 / 0.3 % (0.3 / 0.7 %)
        (docs/design.md, section 3.2)."""
        rec = super().records()
        if not self.oscillates:
            return rec
        w = rec.omega_m
        moved = w + np.append(w[1:], 0.0)  # (theta[k+1] - theta[k-1]) / h
        return dataclasses.replace(rec, i_coulomb=self.act.i_coulomb * np.sign(moved))

    def _extra_state(self) -> dict[str, Any]:
        return {"w_hat": self.w_hat, "theta_hat_rigid": self.theta_hat_rigid}

    def _set_extra_state(self, s: dict[str, Any]) -> None:
        self.w_hat = float(s["w_hat"])
        self.theta_hat_rigid = float(s["theta_hat_rigid"])
