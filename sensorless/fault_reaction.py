"""What the controller does once it has stopped itself (phase 9): a controlled stop
(docs/design.md, section 3.9).

``fault_reaction`` 1 (:data:`REACTION_HOLD`, the default): :class:`FaultHold` holds the
motor at its count angle at the fault with the collocated
:class:`~sensorless.excitation.MotorLoop` the experiments use (motor angle and
velocity: passive, hence stable for any chain, its gains the drive's scales'), the
static torque the controller knew at the fault fed forward and the loop's integral
absorbing the rest.  The chain's motion decays through the loop's damping.  The hold
commands from the first sample after the fault (no ramp from the last command: on a
chain that swings, that is a swing's peak torque, not the static one, which is fed
forward), and it releases (command 0)
after ``fault_hold_time`` s (0: never) or when it cannot hold (the command at one
current limit for ``t_limit`` s in a row: a torque beyond the drive; or at either limit
for more than half of ``t_limit`` with its loop slowed up to :data:`HOLD_SLOWDOWN_MAX`:
it oscillates on a chain whose modes lie beyond what the loop damps at this sample time).
``fault_reaction`` 0 (:data:`REACTION_RELEASE`): command 0 at once.
"""
from __future__ import annotations

import math
from typing import Any

from sensorless.config import DriveData
from sensorless.excitation import MotorLoop
from sensorless.monitor import LimitWatch, MonitorConfig
from sensorless.scales import DriveScales

REACTION_RELEASE, REACTION_HOLD = 0, 1
#: The hold's command at either limit for more than this share of ``t_limit`` (averaged,
#: first order) oscillates: the loop is slowed, then released (the monitor's duty bound).
HOLD_DUTY_MAX = MonitorConfig().duty_limit
#: The slowest hold loop (MotorLoop's ``slowdown``) before an oscillating hold releases.
HOLD_SLOWDOWN_MAX = 4.0


class FaultHold:
    """The hold (module docstring).

    Args:
        drive: what the controller is told of the drive (``i_max``, inertias, step).
        k_t: the torque constant in use (N m/A: identified, or the nominal one).
        t0: time of the fault (s); theta0: the count angle then (rad), held.
        tau_static: the static torque on the chain the controller knew at the fault
            (N m, +theta, like ``tau_ext``): fed forward as ``-tau_static``.
        hold_time: release this long after the fault (s); 0: hold for ever.
        t_limit: release once the command sits at one limit this long (s): the
            monitor's own bound, so the motor is never at its limit for more than
            twice it (1 s on any drive) across the fault.
        current_bandwidth: the identified current loop (rad/s; 0 ideal or not known):
            the hold's velocity filter is made for it (:class:`MotorLoop`).
        slowdown: the hold's loop :class:`MotorLoop` ``slowdown`` (a fault in an
            experiment that was slowed holds with its loop).
    """

    def __init__(self, drive: DriveData, k_t: float, t0: float, theta0: float,
                 tau_static: float, hold_time: float,
                 t_limit: float, current_bandwidth: float = 0.0, slowdown: float = 1.0) -> None:
        self.drive, self.k_t = drive, float(k_t)
        self.t0, self.theta0 = float(t0), float(theta0)
        self.tau_static = float(tau_static)
        self.hold_time, self.t_limit = float(hold_time), float(t_limit)
        self.h, self.i_max = drive.sample_time, drive.i_max
        self.current_bandwidth, self.slowdown = float(current_bandwidth), float(slowdown)
        self.loop = self._make_loop()
        #: the command against the limit: runs at one, the share at either over t_limit
        self.limit = LimitWatch(self.i_max, self.h, self.t_limit)
        self.released = False
        self.u = 0.0

    def _make_loop(self) -> MotorLoop:
        d = self.drive
        return MotorLoop(d.J_m_nom + math.fsum(d.J), self.k_t, self.h, self.i_max,
                         DriveScales.of(d), d.J_m_nom, slowdown=self.slowdown,
                         current_bandwidth=self.current_bandwidth, count=d.count)

    @property
    def held_torque(self) -> float:
        """The static torque the hold carries (N m): the loop's integral and the fed-forward
        static torque, without the loop's proportional and damping terms, which answer
        the count's and the chain's motion and average out."""
        return self.loop.ki * self.loop.integ - self.tau_static

    def step(self, t: float, theta_m: float, omega_m: float) -> tuple[float, str | None]:
        """One sample: the command (A) and, when the hold releases now, what to log."""
        if self.released:
            return 0.0, None
        u = self.loop.step(theta_m, omega_m, (self.theta0, 0.0, 0.0), -self.tau_static)
        lim = self.limit
        s = lim.step(u)
        why = None
        if lim.run * self.h >= self.t_limit:
            why = (f"the command sat at {s * self.i_max:+g} A for {lim.run * self.h:.3f} s: the "
                   "motor cannot be held (a torque beyond the drive)")
        elif (lim.duty > HOLD_DUTY_MAX and t - self.t0 >= self.t_limit
              and lim.run * self.h < 0.5 * self.t_limit):  # short runs: it swings
            if self.slowdown < HOLD_SLOWDOWN_MAX:  # the loop oscillates: slower, once more
                integ = self.loop.integ
                self.slowdown *= 2.0
                self.loop = self._make_loop()
                self.loop.integ = integ
                lim.duty = 0.0
            else:
                why = (f"the command sat at the current limit for {100 * lim.duty:.0f} % of the "
                       f"last {self.t_limit:g} s, the hold's loop {self.slowdown:g}x slowed: it "
                       "oscillates on this chain")
        elif self.hold_time > 0.0 and t - self.t0 >= self.hold_time:
            why = f"fault_hold_time = {self.hold_time:g} s has passed"
        if why is None:
            self.u = u
            return u, None
        self.released = True
        msg = (f"fault hold released at t = {t:.3f} s: {why}; the motor released "
               f"{self.held_torque:+.4g} N m held (i_ref {self.u:+.4g} A -> 0)")
        self.u = 0.0
        return 0.0, msg

    def get_state(self) -> dict[str, Any]:
        return {"k_t": self.k_t, "t0": self.t0, "theta0": self.theta0,
                "tau_static": self.tau_static, "hold_time": self.hold_time, "t_limit": self.t_limit,
                "current_bandwidth": self.current_bandwidth, "slowdown": self.slowdown,
                "loop": self.loop.get_state(), "released": self.released, "u": self.u,
                **self.limit.get_state()}

    @classmethod
    def from_state(cls, drive: DriveData, st: dict[str, Any]) -> "FaultHold":
        """The hold :meth:`get_state` saved, continued bit for bit."""
        hold = cls(drive, *(float(st[k]) for k in ("k_t", "t0", "theta0", "tau_static",
                                                    "hold_time", "t_limit",
                                                    "current_bandwidth", "slowdown")))
        hold.loop.set_state(st["loop"])
        hold.limit.set_state(st)
        hold.released, hold.u = bool(st["released"]), float(st["u"])
        return hold
