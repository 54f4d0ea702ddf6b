"""The flexible-motion observers behind one protocol (paper Sec. 3.1 and beyond).

Every observer takes the step's :class:`~sensorless.measurement.Sample`, the command
the plant applies over the coming step and the known motor-side torque, and returns
:class:`~sensorless.kalman.ChainEstimates`.  :class:`KalmanObserver` is the
steady-state Kalman filter; :class:`RecursiveObserver` is the paper's recursive chain
(Eq. 16-20) for the loads, with the motor's own state, the disturbances and the
one-step prediction taken from the Kalman filter it runs beside (the recursion gives
angles only).  :class:`ObserverBank` runs both on one discretisation.
"""
from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from sensorless.config import OBSERVER_RECURSIVE, ControllerConfig
from sensorless.kalman import ChainEstimates, KalmanChainObserver, KalmanTuning
from sensorless.measurement import Sample
from sensorless.model import DiscreteModel
from sensorless.recursive import RecursiveChainObserver


class Observer(Protocol):
    """What the control laws need of an observer."""

    def step(self, s: Sample, i_applied: float, tau_known: float) -> ChainEstimates: ...

    def get_state(self) -> dict[str, Any]: ...

    def set_state(self, state: dict[str, Any]) -> None: ...


class RecursiveObserver:
    """The recursive chain's load angles in the Kalman filter's estimates.

    The loads' angles and velocities are the recursion's; the motor's, ``d_m``,
    ``tau_ext`` are the filter's, and the prediction for the next step is made from the
    recursion's state with the identified chain (:class:`DiscreteModel`).
    """

    def __init__(self, chain: RecursiveChainObserver, dm: DiscreteModel) -> None:
        self.chain, self.dm = chain, dm
        self.phi, self.gam = dm.chain_phi.copy(), dm.chain_gam.copy()

    def estimate(self, s: Sample, base: ChainEstimates, i_applied: float) -> ChainEstimates:
        """Advance the recursion by one sample and combine it with ``base``."""
        rec = self.chain.step(s.tau_ref_hat, s.theta_m, s.omega_m)
        theta = np.concatenate(([base.theta[0]], rec))
        w_rec = np.asarray(self.chain.omega_hat, dtype=float)
        omega = np.concatenate(([base.omega[0]], np.where(np.isfinite(w_rec), w_rec, base.omega[1:])))
        x_next = self.phi @ np.concatenate((theta, omega)) + self.gam * i_applied
        return ChainEstimates(theta=theta, omega=omega, tau_ext=base.tau_ext,
                              d_motor=base.d_motor, x_next=x_next, theta_count=base.theta_count)

    def get_state(self) -> dict[str, Any]:
        return self.chain.get_state()

    def set_state(self, state: dict[str, Any]) -> None:
        self.chain.set_state(state)


class ObserverBank:
    """Both observers on one model; :attr:`selected` says which feeds back.

    ``step`` returns the selected estimate; :attr:`kalman_est` and
    :attr:`recursive_est` hold both (the FMU outputs both, whichever feeds back).
    """

    def __init__(self, cfg: ControllerConfig, dm: DiscreteModel, tuning: KalmanTuning,
                 initial_angle: float) -> None:
        self.kalman = KalmanChainObserver(dm, tuning, initial_angle,
                                          use_measured_current=cfg.observer.model_current == 1)
        chain = RecursiveChainObserver(dm.model, cfg.measurement.g_dist, cfg.measurement.g_lpf, dm.h)
        self.recursive = RecursiveObserver(chain, dm)
        self.selected = cfg.observer.observer
        self.kalman_est: ChainEstimates | None = None
        self.recursive_est: ChainEstimates | None = None

    def step(self, s: Sample, i_applied: float, tau_known: float) -> ChainEstimates:
        self.kalman_est = self.kalman.step(s, i_applied, tau_known)
        self.recursive_est = self.recursive.estimate(s, self.kalman_est, i_applied)
        return self.recursive_est if self.selected == OBSERVER_RECURSIVE else self.kalman_est

    def get_state(self) -> dict[str, Any]:
        return {"kalman": self.kalman.get_state(), "recursive": self.recursive.get_state()}

    def set_state(self, state: dict[str, Any]) -> None:
        self.kalman.set_state(state["kalman"])
        self.recursive.set_state(state["recursive"])
