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
  low-passed over ``t_window``, above ``innovation_counts`` counts (or ``sigma`` rad
  for an ideal encoder): the model no longer explains the motor's motion.

:func:`check_identification` judges the identified model once, before control.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from flexdrive_common import fixed_math
from flexdrive_common.chain import modal_frequencies
from flexdrive_common.errors import FlexDriveError, require_positive
from sensorless.estimates import ChainEstimate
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
                     "still_counts", "still_windows", "innovation_counts", "sigma", "k_ci_max"):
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
    """

    def __init__(self, model: IdentifiedModel, i_max: float, h: float, q: float,
                 cfg: MonitorConfig = MonitorConfig(), at_rest_checks: bool = True,
                 dither: float = 0.0) -> None:
        self.cfg, self.i_max, self.h = cfg, float(i_max), float(h)
        self.reach = model.n * model.k_t * i_max / model.k + cfg.margin
        self.span_max = cfg.angle_still + cfg.still_counts * q + 2.5 * dither
        self.n_window = max(1, int(round(cfg.t_window / h)))
        self.window = CountSpan()  # the count angle's range in the current window
        self.swinging = 0  # windows in a row whose span exceeded span_max
        self.nu_max = cfg.innovation_counts * q if q > 0 else cfg.sigma
        self.at_rest_checks = at_rest_checks
        self.a = fixed_math.exp(-h / cfg.t_window)  # window as a first-order average
        self.run = 0  # samples in a row at one limit
        self.sign = 0.0
        self.duty = 0.0  # averaged share of samples at a limit
        self.nu = 0.0  # averaged |innovation|
        #: the command averaged over t_window (A): the static torque the loop held, for
        #: the fault reaction (sensorless.fault_reaction)
        self.u_mean = 0.0
        self.k = 0
        self._at_limit = self.i_max * (1.0 - 1e-9)

    def step(self, t: float, u: float, theta_m: float, theta_ref: float, t_rest: float,
             innovation: float) -> None:
        """One sample; raises :class:`FaultDetected`.  ``t_rest``: when the reference
        came (or comes) to rest (s), ``inf`` for a trajectory that does not."""
        c, a = self.cfg, self.a
        self.k = k = self.k + 1
        at = abs(u) >= self._at_limit
        if at:
            s = 1.0 if u > 0.0 else -1.0  # copysign for a non-zero u at the limit
            self.run = self.run + 1 if s == self.sign else 1
        else:
            s = 0.0
            self.run = 0
        self.sign = s
        self.duty = a * self.duty + (1.0 - a) * (1.0 if at else 0.0)
        self.u_mean = a * self.u_mean + (1.0 - a) * u
        # the count angle's span over consecutive windows of t_window
        self.window.add(theta_m)
        self.nu = a * self.nu + (1.0 - a) * abs(innovation)
        warm = k * self.h >= c.t_window
        if self.run * self.h >= c.t_limit:
            raise FaultDetected("current limit", f"i_ref at {s * self.i_max:+g} A for "
                                f"{self.run * self.h:.3f} s in a row (limit {c.t_limit:g} s)")
        if warm and self.duty > c.duty_limit:
            raise FaultDetected("current limit", f"i_ref at the limit for {100 * self.duty:.0f} % "
                                f"of the last {c.t_window:g} s (limit {100 * c.duty_limit:.0f} %)")
        if warm and self.nu > self.nu_max:
            raise FaultDetected("innovation", f"the count angle departs from the observer's "
                                f"prediction by {self.nu:.3g} rad on average over {c.t_window:g} s "
                                f"(bound {self.nu_max:.3g} rad): the model does not fit")
        if not self.at_rest_checks:
            return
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

    def get_state(self) -> dict[str, Any]:
        return {**{k: getattr(self, k) for k in ("run", "sign", "duty", "nu", "k", "swinging",
                                                 "u_mean")},
                **self.window.get_state()}

    def set_state(self, st: dict[str, Any]) -> None:
        self.run, self.k, self.swinging = int(st["run"]), int(st["k"]), int(st["swinging"])
        self.sign, self.duty, self.nu = (float(st[k]) for k in ("sign", "duty", "nu"))
        self.u_mean = float(st.get("u_mean", 0.0))
        self.window.set_state(st)
