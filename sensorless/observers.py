"""The flexible-motion observers behind one protocol (paper Sec. 3.1 and beyond).

Every observer takes the step's :class:`~sensorless.measurement.Sample`, the command
the plant applies over the coming step and the known motor-side torque, and returns
:class:`~sensorless.kalman.ChainEstimates`.  :class:`KalmanObserver` is the
steady-state Kalman filter; :class:`RecursiveObserver` is the paper's recursive chain
(Eq. 16-20) for the loads, with the motor's own state, the disturbances and the
one-step prediction taken from the Kalman filter it runs beside (the recursion gives
angles only).  :class:`ObserverBank` runs them on one discretisation: the selected one
(the recursive chain needs the Kalman filter beside it), and the other too only when
asked to (``observers`` = 1, the default: the FMU outputs both).
"""
from __future__ import annotations

from typing import Any, Protocol


import numpy as np

from flexdrive_common import fixed_linalg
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
        # x_next = phi [theta, omega] + gam i: one fixed-order sum per row
        self._predict = fixed_linalg.matvec(np.hstack([self.phi, self.gam[:, None]]),
                                                    "recursive_predict")

    def estimate(self, s: Sample, base: ChainEstimates, i_applied: float) -> ChainEstimates:
        """Advance the recursion by one sample and combine it with ``base``."""
        rec = self.chain.step_list(s.tau_ref_hat, s.theta_m, s.omega_m)
        theta = [base.theta_list[0], *rec]
        w_base = base.omega_list
        # the chain's velocities, or the filter's where the chain has none (a path
        # that is not strictly proper: all NaN)
        omega = [w_base[0], *(self.chain.omega_list if self.chain.velocities_available
                              else w_base[1:])]
        x_next = self._predict(theta, omega, i_applied)
        return ChainEstimates.of_lists(theta, omega, base.tau_ext, base.d_motor, x_next,
                                       base.theta_count)

    def get_state(self) -> dict[str, Any]:
        return self.chain.get_state()

    def set_state(self, state: dict[str, Any]) -> None:
        self.chain.set_state(state)


class ObserverBank:
    """The observers on one model; :attr:`selected` says which feeds back.

    ``step`` returns the selected estimate; :attr:`kalman_est` and
    :attr:`recursive_est` hold both when :attr:`run_recursive` (``observers`` = 1; the FMU
    outputs both, whichever feeds back).  Otherwise only the selected one runs (the
    recursive chain always with its Kalman filter) and the recursive estimate stays None.
    """

    def __init__(self, cfg: ControllerConfig, dm: DiscreteModel, tuning: KalmanTuning,
                 initial_angle: float) -> None:
        self.kalman = KalmanChainObserver(dm, tuning, initial_angle,
                                          use_measured_current=cfg.observer.model_current == 1)
        chain = RecursiveChainObserver(dm.model, cfg.measurement.g_dist, cfg.measurement.g_lpf, dm.h)
        self.recursive = RecursiveObserver(chain, dm)
        self.selected = cfg.observer.observer
        self.run_recursive = cfg.observer.observers == 1 or self.selected == OBSERVER_RECURSIVE
        self.kalman_est: ChainEstimates | None = None
        self.recursive_est: ChainEstimates | None = None

    def step(self, s: Sample, i_applied: float, tau_known: float) -> ChainEstimates:
        self.kalman_est = self.kalman.step(s, i_applied, tau_known)
        if self.run_recursive:
            self.recursive_est = self.recursive.estimate(s, self.kalman_est, i_applied)
        return self.recursive_est if self.selected == OBSERVER_RECURSIVE else self.kalman_est

    def get_state(self) -> dict[str, Any]:
        return {"kalman": self.kalman.get_state(), "recursive": self.recursive.get_state()}

    def set_state(self, state: dict[str, Any]) -> None:
        self.kalman.set_state(state["kalman"])
        self.recursive.set_state(state["recursive"])
