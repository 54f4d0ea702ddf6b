"""The drive's own units, from what the controller is told: no hidden units.

Every default of the controller with a physical unit is a dimensionless number times
these scales (docs/design.md, section 3.10):

* ``torque`` (N m): the peak torque the command allows, ``k_t_nom i_max``;
* ``current`` (A): the command's limit ``i_max`` (what a weight on the command is
  relative to);
* ``inertia`` (kg m^2): the whole drive, ``J_m_nom + sum J``;
* ``time`` (s): ``sqrt(inertia / torque)``, the time the peak torque takes to turn the
  resting drive by half a radian (``theta = tau t^2 / (2 J)``).

Why these: a drive whose inertias, stiffness, damping, ``k_t`` and frictions are all
scaled by one factor draws the same currents and counts as the paper's rig, so it must
behave the same; and one whose stiffness, ``k_t`` and frictions are scaled by ``F^2``,
damping by ``F`` and sample time by ``1/F`` must give the rig's trace in time ``t/F``.
A constant in N m, N m s/rad, N m/sqrt(Hz) or s breaks both; ``torque`` and ``time``
follow both scalings (``time`` by ``1/F``).

The defaults were measured on the rig (``DriveData()``'s values), so each one is written
as its rig value times :meth:`DriveScales.factor`, which is exactly 1.0 on the rig: the
rig's traces stay bit for bit what they were.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from sensorless.config import DriveData


@dataclass(frozen=True)
class DriveScales:
    """The drive's torque (N m), current (A) and inertia (kg m^2) scales; ``time`` (s)
    follows."""

    torque: float
    current: float
    inertia: float
    #: a time scale (s) other than the torque's (:meth:`with_time`); None: the torque's
    time_override: float | None = None

    @classmethod
    def of(cls, drive: DriveData) -> "DriveScales":
        """The scales of what ``drive`` tells (the data sheet's, not the plant's truth)."""
        return cls(torque=drive.k_t_nom * drive.i_max, current=drive.i_max,
                   inertia=drive.J_m_nom + math.fsum(drive.J))

    @classmethod
    def for_experiments(cls, drive: DriveData) -> "DriveScales":
        """The scales the off-line experiments run in: :meth:`of`, with a time no shorter
        than the rig's in samples (``RIG.time`` per the rig's 1 ms).  A current limit
        above the rig's would otherwise shorten the ramps in proportion, and a ramp that
        takes a larger share of a larger torque rings the chain harder (docs/design.md,
        section 3.10); below it, the time is the torque's (the same share of the peak
        torque as the rig's).  Both hold under a scaling of the drive in torque or in
        time."""
        own = cls.of(drive)
        floor = RIG.time * drive.sample_time / RIG_SAMPLE_TIME
        return own if own.time >= floor else own.with_time(floor)

    def with_time(self, time: float) -> "DriveScales":
        """These scales with another time scale (s), the torque and the inertia kept:
        the experiments' (:meth:`for_experiments`) or the control's, which the chain's
        first mode sets (:meth:`sensorless.supervisor.SensorlessController.control_scales`)."""
        return DriveScales(torque=self.torque, current=self.current, inertia=self.inertia,
                           time_override=time)

    @property
    def time(self) -> float:
        """``sqrt(inertia / torque)`` (s), or the time it was given (:meth:`with_time`)."""
        if self.time_override is not None:
            return self.time_override
        return math.sqrt(self.inertia / self.torque)

    def factor(self, torque: float = 0.0, time: float = 0.0, current: float = 0.0,
               inertia: float = 0.0) -> float:
        """``(torque / rig's)^a (time / rig's)^b (current / rig's)^c (inertia / rig's)^d``
        for a quantity of dimension ``(N m)^a s^b A^c (kg m^2)^d`` (angles are
        dimensionless): the factor that carries a value measured on the rig to this
        drive.  Exactly 1.0 on the rig.  A motion's quantity (a loop's damping, kg m^2/s)
        is written in inertia and time, a torque's (a threshold, N m) in torque."""
        out = 1.0
        for mine, rig, power in ((self.torque, RIG.torque, torque), (self.time, RIG.time, time),
                                 (self.current, RIG.current, current),
                                 (self.inertia, RIG.inertia, inertia)):
            if power != 0:
                out *= (mine / rig) ** power
        return out


#: The rig's sample time (s), where every default was measured.
RIG_SAMPLE_TIME = DriveData().sample_time
#: The rig's motor inertia (kg m^2) as the controller is told it by default.
RIG_MOTOR_INERTIA = DriveData().J_m_nom
#: The paper's rig as the controller is told it by default, where every default was
#: measured: 0.0812 N m peak torque, 2 A, 1.67e-3 kg m^2, 0.143 s.
RIG = DriveScales.of(DriveData())
