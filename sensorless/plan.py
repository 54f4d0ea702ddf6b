"""What the off-line experiments need from the drive, computed from the told data before
they run: the motor's travel, the peak current and the time of each.

The travel is the motor reference's range from the start (rad; the loads follow within
the chain's deflection), the peak current the rigid-body torque of the reference's
acceleration over the told inertia, ``(J_m_nom + sum J) |a| / k_t_nom`` (A; friction and
a static load add to it), the time the experiment's duration (s).  Experiment 2 is
planned on its first band; with ``f_init`` -1 it may run again on another
(:func:`sensorless.experiments.band_for`), and each run is planned and checked again
before it starts (:func:`check_travel`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flexdrive_common.errors import ParameterError
from sensorless.config import ControllerConfig
from sensorless.estimates import ActuatorEstimate
from sensorless.experiments import ActuatorExperiment, ChainExperiment


@dataclass(frozen=True)
class ExperimentNeeds:
    """One experiment's needs (SI units; module docstring)."""

    name: str
    travel: tuple[float, float]
    peak_current: float
    duration: float

    @property
    def span(self) -> float:
        """The largest distance from the start (rad)."""
        return max(abs(self.travel[0]), abs(self.travel[1]))

    def line(self, i_max: float) -> str:
        """The needs for a person."""
        return (f"{self.name}: the motor turns {self.travel[0]:+.3g} .. {self.travel[1]:+.3g} rad "
                f"from its start, peak current {self.peak_current:.3g} A ({100 * self.peak_current / i_max:.0f} % "
                f"of i_max, before friction), {self.duration:.3g} s")


def needs_of(exp: ActuatorExperiment | ChainExperiment, name: str, J_total: float,
             k_t: float) -> ExperimentNeeds:
    """The needs of the experiment ``exp`` (its reference, sample by sample)."""
    lo = hi = a_max = 0.0
    p0 = exp.reference(0)[0]
    for k in range(exp.n_steps):
        p, _, a = exp.reference(k)
        lo, hi, a_max = min(lo, p - p0), max(hi, p - p0), max(a_max, abs(a))
    tiny = 1e-9 * max(hi - lo, 1.0)  # rounding of the profile's own sums, not travel
    lo, hi = (0.0 if abs(lo) < tiny else lo), (0.0 if abs(hi) < tiny else hi)
    return ExperimentNeeds(name, (lo, hi), J_total * a_max / k_t, exp.duration)


def experiment_needs(cfg: ControllerConfig, e1: ActuatorExperiment | None = None
                     ) -> list[ExperimentNeeds]:
    """Both experiments' needs for the drive ``cfg`` tells: experiment 1 as ``e1`` (the one
    that will run; None: made here), experiment 2 on its first band, with the data
    sheet's ``k_t`` and no friction."""
    d = cfg.drive
    e1 = e1 if e1 is not None else ActuatorExperiment(d, travel_limit=cfg.identification.travel_limit)
    e2 = ChainExperiment(d, cfg.identification, ActuatorEstimate.nominal(d))
    return [actuator_needs(cfg, e1), chain_needs(cfg, e2)]


def actuator_needs(cfg: ControllerConfig, exp: ActuatorExperiment) -> ExperimentNeeds:
    """Experiment 1's needs, as ``exp`` runs."""
    return needs_of(exp, "experiment 1 (actuator)", exp.J_total, cfg.drive.k_t_nom)


def chain_needs(cfg: ControllerConfig, exp: ChainExperiment) -> ExperimentNeeds:
    """Experiment 2's needs on the band ``exp`` runs."""
    d = cfg.drive
    return needs_of(exp, f"experiment 2 (chain, f_init {exp.f_init:.4g} rad/s)",
                    d.J_m_nom + math.fsum(d.J), d.k_t_nom)


def check_travel(cfg: ControllerConfig, needs: ExperimentNeeds) -> None:
    """Refuse an experiment that needs more travel than ``travel_limit`` allows (0: the
    motor turns freely), naming the bound."""
    limit = cfg.identification.travel_limit
    if limit > 0.0 and needs.span > limit * (1.0 + 1e-9):  # a profile fitted to it, rounded
        raise ParameterError("travel_limit", limit,
                             f"{needs.name} needs the motor to turn up to {needs.span:.3g} rad "
                             f"from its start; raise travel_limit or free the drive")
