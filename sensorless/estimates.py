"""Results of the identification and the model built from them (plain data, SI units)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from sensorless.config import K_PAPER_CORRECTED, K_PAPER_PRINTED, DriveData
from sensorless.model import IdentifiedModel


@dataclass(frozen=True)
class ActuatorEstimate:
    """Result of experiment 1.

    Attributes:
        k_t: torque constant (N m/A) from the momentum change between plateaus with the
            known total inertia ``J_m_nom + sum J``.
        i_coulomb: Coulomb friction as the current that balances it (A).
        i_visc: viscous friction as current per speed (A s/rad).
        tau_coulomb: Coulomb friction torque ``k_t i_coulomb`` (N m).
        b_visc: viscous friction ``k_t i_visc`` (N m s/rad).
        tau_load, tau_load_ci: a constant torque on the load side (N m; positive in +theta,
            like ``tau_ext``) and its 95 % half-width.
        plateau_speeds, plateau_currents: mean motor speed (rad/s) and mean current (A)
            over each plateau window (the data of the friction fit).
        current_bandwidth: the current loop's bandwidth (rad/s; 0 ideal) and
        current_noise: the current sensor's noise (A, standard deviation), both from the
            commands and the measured currents (:func:`sensorless.current.fit_current_loop`).
    """

    k_t: float
    i_coulomb: float
    i_visc: float
    tau_coulomb: float
    b_visc: float
    tau_load: float = 0.0
    tau_load_ci: float = 0.0
    plateau_speeds: tuple[float, ...] = ()
    plateau_currents: tuple[float, ...] = ()
    current_bandwidth: float = 0.0
    current_noise: float = 0.0

    @classmethod
    def nominal(cls, drive: DriveData) -> "ActuatorEstimate":
        """What is known before experiment 1: the data sheet's ``k_t``, no friction."""
        return cls(k_t=drive.k_t_nom, i_coulomb=0.0, i_visc=0.0, tau_coulomb=0.0, b_visc=0.0)

    def friction_current(self, omega: float) -> float:
        """Friction at speed ``omega`` (rad/s) as current (A); 0 at rest."""
        if omega == 0.0:
            return 0.0
        return math.copysign(self.i_coulomb, omega) + self.i_visc * omega

    @property
    def friction_coefficients(self) -> tuple[float, float]:
        """``(tau_coulomb, b_visc)`` (N m, N m s/rad) at this ``k_t``."""
        return self.k_t * self.i_coulomb, self.k_t * self.i_visc

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["plateau_speeds"] = list(self.plateau_speeds)
        d["plateau_currents"] = list(self.plateau_currents)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ActuatorEstimate":
        return cls(**{**d, "plateau_speeds": tuple(d["plateau_speeds"]),
                      "plateau_currents": tuple(d["plateau_currents"])})


@dataclass(frozen=True)
class ChainEstimate:
    """Result of experiment 2 (``*_ci`` are 95 % half-widths).

    Attributes:
        k_hat, k_ci: stiffness (N m/rad) from the driving-point impedance fit.
        B_hat, B_ci: damping (N m s/rad) from the same fit (poorly determined:
            docs/design.md, section 2.5).
        torque_scale, torque_scale_ci: true torque per torque computed with experiment
            1's ``k_t`` (1 = experiment 1 was right).
        k_t_hat: the torque constant the controller should use (N m/A).
        k_hat_paper, k_ci_paper, B_hat_paper, B_ci_paper: the paper's Eq. (15) with the
            ``gamma`` correction (docs/design.md, section 2.2), on the band below 4 rad/s.
        k_hat_paper_raw: the paper's Eq. (15) as printed (no correction; ~k/gamma).
        gamma: ``sum_j S_j^2 / S_1^2`` of the known inertias.
        lines: excitation lines (rad/s).
        rms_residual: RMS torque residual of the impedance fit (N m).
    """

    k_hat: float
    k_ci: float
    B_hat: float
    B_ci: float
    torque_scale: float
    torque_scale_ci: float
    k_t_hat: float
    k_hat_paper: float
    k_ci_paper: float
    B_hat_paper: float
    B_ci_paper: float
    k_hat_paper_raw: float
    gamma: float
    lines: tuple[float, ...]
    rms_residual: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["lines"] = list(self.lines)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ChainEstimate":
        return cls(**{**d, "lines": tuple(d["lines"])})


def identify(actuator: ActuatorEstimate, chain: ChainEstimate, drive: DriveData,
             k_source: int = 0) -> IdentifiedModel:
    """The identified model: ``J_m`` nominal, ``J`` as told, ``k`` from the fit
    ``k_source`` names (the impedance fit, or Eq. 15 corrected or as printed), ``k_t``
    from experiment 1 times the impedance fit's torque scale (Eq. 15 cannot separate a
    torque scale: experiment 1's ``k_t`` is kept with it), friction and the load torque
    from experiment 1 (currents times that ``k_t``), as is the current loop.  ``B``: the
    lower end of its 95 % interval (at least 0): an observer and a law that count on
    damping the chain lacks let the modes grow, while under-estimating it costs little
    (docs/design.md, section 2.5)."""
    if k_source == K_PAPER_CORRECTED:
        k, B, B_ci, k_t = chain.k_hat_paper, chain.B_hat_paper, chain.B_ci_paper, actuator.k_t
    elif k_source == K_PAPER_PRINTED:
        k, B, B_ci, k_t = chain.k_hat_paper_raw, chain.B_hat_paper, chain.B_ci_paper, actuator.k_t
    else:
        k, B, B_ci, k_t = chain.k_hat, chain.B_hat, chain.B_ci, chain.k_t_hat
    scale = k_t / actuator.k_t
    return IdentifiedModel(J_m=drive.J_m_nom, J=tuple(drive.J), k=k, B=max(0.0, B - B_ci), k_t=k_t,
                           tau_coulomb=max(0.0, k_t * actuator.i_coulomb),
                           b_visc=max(0.0, k_t * actuator.i_visc),
                           tau_load=actuator.tau_load * scale,
                           current_bandwidth=actuator.current_bandwidth)
