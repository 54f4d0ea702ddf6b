"""What the controller knows or has identified about the drive (plain data)."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class IdentifiedModel:
    """The drive as the controller sees it after the off-line experiments (SI units).

    Attributes:
        J_m: rotor inertia used by the observers (kg m^2); the nominal value unless
            identified.
        J: known load inertias (kg m^2).
        k: joint stiffness k_hat (N m/rad).
        B: joint damping B_hat (N m s/rad).
        k_t: torque constant k_t_hat (N m/A): the nominal one corrected by experiment
            1 and the torque scale of experiment 2.
        tau_coulomb: Coulomb friction of the motor (N m), from experiment 1.
        b_visc: viscous friction of the motor (N m s/rad), from experiment 1.
    """

    J_m: float
    J: tuple[float, ...]
    k: float
    B: float
    k_t: float
    tau_coulomb: float = 0.0
    b_visc: float = 0.0

    @property
    def n(self) -> int:
        """Number of load inertias."""
        return len(self.J)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (for the FMU state)."""
        d = asdict(self)
        d["J"] = list(self.J)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "IdentifiedModel":
        """Inverse of :meth:`to_dict`."""
        return cls(**{**d, "J": tuple(d["J"])})
