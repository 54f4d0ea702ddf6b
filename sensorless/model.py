"""What the controller knows or has identified about the drive, and its one
discretisation.

:class:`IdentifiedModel` is plain data.  :class:`DiscreteModel` is the identified chain
(``flexdrive_common.chain``, Eq. 1) discretised exactly (ZOH) at the sample time, once,
augmented with the two slowly leaking disturbance torques the Kalman observer
estimates; the observers, the prediction of the recursive estimate and the control
laws all take their matrices from it, so the chain is discretised in one place.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from flexdrive_common import fixed_linalg
from flexdrive_common.chain import chain_state_space, zoh
from flexdrive_common.errors import require_identified, require_positive
from sensorless.measurement import coulomb_viscous


@dataclass(frozen=True)
class IdentifiedModel:
    """The drive as the controller sees it after the off-line experiments (SI units).

    Attributes:
        J_m: rotor inertia used (kg m^2); the nominal value.
        J: known load inertias (kg m^2).
        k: joint stiffness k_hat (N m/rad).
        B: joint damping the observers and laws are designed for (N m s/rad).
        k_t: torque constant k_t_hat (N m/A).
        tau_coulomb: Coulomb friction of the motor (N m), from experiment 1.
        b_visc: viscous friction of the motor (N m s/rad), from experiment 1.
        tau_load: constant torque on the load side (N m, +theta), from experiment 1; the
            observer starts with it on the last load and the chain deflected by it.
        current_bandwidth: the current loop's bandwidth (rad/s; 0 ideal), from experiment
            1: the observer's current model (:class:`sensorless.current.CurrentLoopModel`).
    """

    J_m: float
    J: tuple[float, ...]
    k: float
    B: float
    k_t: float
    tau_coulomb: float = 0.0
    b_visc: float = 0.0
    tau_load: float = 0.0
    current_bandwidth: float = 0.0

    def __post_init__(self) -> None:
        require_positive("J_m", self.J_m)  # nominal (given), the rest identified
        why = "the off-line experiments do not fit this drive's model"
        for name, unit, positive in (("k", "N m/rad", True), ("k_t", "N m/A", True),
                                     ("B", "N m s/rad", False), ("tau_coulomb", "N m", False),
                                     ("b_visc", "N m s/rad", False),
                                     ("current_bandwidth", "rad/s", False)):
            require_identified(name, getattr(self, name), unit, positive, why)

    @property
    def n(self) -> int:
        """Number of load inertias."""
        return len(self.J)

    @property
    def masses(self) -> np.ndarray:
        """``[J_m, J_1 .. J_n]`` (kg m^2)."""
        return np.array([self.J_m, *self.J])

    def deflection(self, tau: float) -> np.ndarray:
        """Every body's angle relative to the motor's (rad) at rest under a torque ``tau``
        (N m) on the last load: each joint carries it, so body ``i`` sits ``i tau/k``
        ahead of the motor."""
        return np.arange(self.n + 1) * (tau / self.k)

    def friction(self, omega: float) -> float:
        """Identified motor friction torque at ``omega`` (rad/s), N m; 0 at rest."""
        return coulomb_viscous(self.tau_coulomb, self.b_visc, omega)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (for the FMU state)."""
        d = asdict(self)
        d["J"] = list(self.J)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "IdentifiedModel":
        """Inverse of :meth:`to_dict`."""
        return cls(**{**d, "J": tuple(d["J"])})


class DiscreteModel:
    """The identified chain, ZOH-discretised at ``h``, with disturbance states.

    State ``x = [theta (n+1), omega (n+1), d_m, tau_ext]``; inputs ``[current (A), known
    motor torque (N m), torque noise on each body (N m), d_m', tau_ext']``.  ``d_m`` acts
    on the motor, ``tau_ext`` on the last load; both leak with time constant ``t_leak``
    (s).  Attributes: ``Phi`` (nx, nx), ``Gam`` (nx, nu), ``nc`` = 2(n+1) chain states.
    The chain's own ``(Phi_c, gam_c)`` for the current input are :attr:`chain_phi` and
    :attr:`chain_gam` (the upper-left block: the disturbance states do not feed back).
    ``memo`` holds what is derived from this discretisation once per identification (the
    dither's periodic response, :mod:`sensorless.dither`), not once per use.

    Behind a current loop of bandwidth ``bw`` (``model.current_bandwidth`` > 0) the current
    over a step is not held: from ``i0`` at the step's start it runs to the command ``u``
    as ``u + (i0 - u) exp(-bw t)``.  :attr:`gam_lag` is the exact response of the state at
    the step's end to that decaying part, per ampere of ``i0 - u``, so that
    ``x+ = Phi x + Gam[:, 0] u + gam_lag (i0 - u)`` (zero for an ideal loop).  At ``bw h``
    of 0.8 holding the current at its end value misplaces the step's torque by 24 % of its
    change, at 3 by 27 %.
    """

    def __init__(self, model: IdentifiedModel, h: float, t_leak: float) -> None:
        require_positive("h", h)
        require_positive("t_leak", t_leak)
        self.model, self.h, self.t_leak = model, float(h), float(t_leak)
        m = model.n + 1
        nc = 2 * m
        A, G = chain_state_space(model.J_m, model.J, model.k, model.B, model.b_visc)
        nx = nc + 2
        Aa = np.zeros((nx, nx))
        Aa[:nc, :nc] = A
        Aa[:nc, nc] = G[:, 0]
        Aa[:nc, nc + 1] = G[:, 1]
        Aa[nc, nc] = Aa[nc + 1, nc + 1] = -1.0 / t_leak
        Ga = np.zeros((nx, 2 + m + 2))
        Ga[:nc, 0] = G[:, 0] * model.k_t
        Ga[:nc, 1] = G[:, 0]
        for i, Ji in enumerate(model.masses):
            Ga[m + i, 2 + i] = 1.0 / Ji
        Ga[nc, 2 + m] = 1.0
        Ga[nc + 1, 2 + m + 1] = 1.0
        self.Phi, self.Gam = zoh(Aa, Ga, self.h)
        bw = model.current_bandwidth
        self.gam_lag = np.zeros(nx)
        if bw > 0.0:  # [x; i]' = [[Aa, Ga_i], [0, -bw]] [x; i]: the state's part from i(0)
            aug = np.zeros((nx + 1, nx + 1))
            aug[:nx, :nx] = Aa * self.h
            aug[:nx, nx] = Ga[:, 0] * self.h
            aug[nx, nx] = -bw * self.h
            self.gam_lag = fixed_linalg.expm(aug)[:nx, nx].copy()
        self.m, self.nc, self.nx = m, nc, nx
        self.memo: dict[tuple[Any, ...], Any] = {}

    @property
    def chain_phi(self) -> np.ndarray:
        """Chain transition over one step, ``[theta, omega]`` (2(n+1) square)."""
        return self.Phi[: self.nc, : self.nc]

    @property
    def chain_gam(self) -> np.ndarray:
        """Chain response to one ampere held over the step (2(n+1),)."""
        return self.Gam[: self.nc, 0]
