"""The controller's sequence: experiments, identification, observers and control.

:class:`SensorlessController` is everything the controller FMU does, in plain Python:
one call of :meth:`SensorlessController.step` per sample with the two measurements
(``i_a`` in A, ``omega_m`` in rad/s) of the step just ended; the command it leaves in
``out.i_ref`` is applied by the plant one step later (INTERFACE.md coupling).

Phases (the FMU's ``phase`` output):

====  =====================================================================
0     initialising (before the first step)
1     experiment 1: the actuator (friction, torque constant), motor driven
2     experiment 2: the chain (stiffness, damping, torque scale)
3     identified; the motor is released (mode 1 ends here)
4     control of the selected load (set-point or trajectory, damping)
5     estimation test (Fig. 7): forcing through the resonances, both observers
====  =====================================================================

Mode 0 runs 1 -> 2 -> 4 (or 5), mode 1 runs 1 -> 2 -> 3, mode 2 starts in 4 (or 5)
with ``k_hat_start``, ``B_hat_start`` and the nominal actuator data.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from flexdrive_common.chain import chain_state_space, zoh
from flexdrive_common.errors import InputError
from fmu_src.sensorless_config import (MODE_CONTROL, MODE_IDENTIFY, OBSERVER_RECURSIVE,
                                       ControllerConfig)
from fmu_src.sensorless_control import (ControlOptions, EstimationController, MultiMove,
                                        SineTrajectory)
from fmu_src.sensorless_dob import CountAngle, ReflectedTorqueObserver
from fmu_src.sensorless_identification import (ActuatorEstimate, ActuatorExperiment,
                                               ChainEstimate, ChainExperiment, identify)
from fmu_src.sensorless_kalman import ChainEstimates, KalmanChainObserver, KalmanTuning
from fmu_src.sensorless_model import IdentifiedModel
from fmu_src.sensorless_recursive import RecursiveChainObserver

PHASES: dict[int, str] = {
    0: "initialising",
    1: "experiment 1 (actuator: friction, torque constant)",
    2: "experiment 2 (chain: stiffness, damping)",
    3: "identified, motor released (mode 1 ends here)",
    4: "control",
    5: "estimation test: forcing through the resonances (Fig. 7)",
}
P_INIT, P_EXP1, P_EXP2, P_IDENTIFIED, P_CONTROL, P_FORCING = range(6)

#: Lines of the Fig. 7 forcing (rad/s): through the rig's 16.8 and 30.2 rad/s modes,
#: below the band where the recursive chain's inverse blows noise up (~45 rad/s).
FORCING_LINES = tuple(4.0 + 2.0 * i for i in range(18))


@dataclass
class ControllerOutputs:
    """The controller's outputs after a step (SI units; see the FMU's variables)."""

    n: int
    i_ref: float = 0.0
    theta_hat_m: float = 0.0
    theta_hat: list[float] = field(default_factory=list)
    theta_hat_kalman: list[float] = field(default_factory=list)
    theta_hat_recursive: list[float] = field(default_factory=list)
    theta_hat_rigid: float = 0.0
    tau_ref_hat: float = 0.0
    tau_ext_hat: float = 0.0
    k_hat: float = 0.0
    B_hat: float = 0.0
    k_hat_ci: float = 0.0
    B_hat_ci: float = 0.0
    k_hat_paper: float = 0.0
    k_t_hat: float = 0.0
    tau_coulomb_hat: float = 0.0
    b_visc_hat: float = 0.0
    theta_ref_traj: float = 0.0
    phase: int = P_INIT

    def __post_init__(self) -> None:
        for name in ("theta_hat", "theta_hat_kalman", "theta_hat_recursive"):
            if not getattr(self, name):
                setattr(self, name, [0.0] * self.n)


class SensorlessController:
    """The whole controller: see the module docstring for the phases."""

    def __init__(self, cfg: ControllerConfig) -> None:
        cfg.validate()
        self.cfg = cfg
        self.h = cfg.sample_time
        self.k = 0  # step counter: t_k = k h
        self.angle = CountAngle()
        self.u_last = 0.0  # command the plant applies over the current step
        self.out = ControllerOutputs(n=cfg.n, k_t_hat=cfg.k_t_nom)
        self.exp1: ActuatorExperiment | None = None
        self.exp2: ChainExperiment | None = None
        self.actuator: ActuatorEstimate | None = None
        self.chain: ChainEstimate | None = None
        self.model: IdentifiedModel | None = None
        self.kalman: KalmanChainObserver | None = None
        self.recursive: RecursiveChainObserver | None = None
        self.dob: ReflectedTorqueObserver | None = None
        self.control: EstimationController | None = None
        self.t_phase = 0.0
        self.theta_hold = 0.0
        self._tau_known = 0.0
        if cfg.mode == MODE_CONTROL:
            self._start_observers(IdentifiedModel(
                J_m=cfg.J_m_nom, J=tuple(cfg.J), k=cfg.k_hat_start, B=cfg.B_hat_start,
                k_t=cfg.k_t_nom, tau_coulomb=cfg.tau_coulomb_start, b_visc=cfg.b_visc_start))
        else:
            self.exp1 = ActuatorExperiment(cfg)
            self.phase = P_EXP1

    # ------------------------------------------------------------------ phases
    @property
    def phase(self) -> int:
        return self.out.phase

    @phase.setter
    def phase(self, value: int) -> None:
        self.out.phase = value
        self.t_phase = self.k * self.h

    def _start_observers(self, model: IdentifiedModel) -> None:
        """Build the observers and the controller on ``model``; enter control."""
        cfg = self.cfg
        self.model = model
        theta0 = self.angle.value
        # The closed-loop tuning trades estimation accuracy for a quiet command; the
        # estimation test has no loop to disturb and uses the estimation preset.
        tuning = (KalmanTuning.for_estimation(cfg.encoder_cpr) if cfg.forcing_amplitude > 0.0
                  else KalmanTuning(encoder_cpr=cfg.encoder_cpr))
        self.kalman = KalmanChainObserver(model, self.h, tuning, initial_angle=theta0)
        self.recursive = RecursiveChainObserver(model, cfg.g_dist, cfg.g_lpf, self.h)
        self.dob = ReflectedTorqueObserver(model.J_m, model.k_t, cfg.g_dist, self.h)
        out = self.out
        out.k_hat, out.B_hat, out.k_t_hat = model.k, model.B, model.k_t
        out.tau_coulomb_hat, out.b_visc_hat = model.tau_coulomb, model.b_visc
        A, G = chain_state_space(model.J_m, model.J, model.k, model.B, model.b_visc)
        self._phi, gam = zoh(A, G[:, :1] * model.k_t, self.h)
        self._gam = gam[:, 0]
        self.theta_hold = theta0
        if cfg.forcing_amplitude > 0.0:
            self.phase = P_FORCING
        else:
            self.control = EstimationController(cfg, model, ControlOptions(encoder_cpr=cfg.encoder_cpr))
            self.phase = P_CONTROL
            self._set_trajectory()

    def _set_trajectory(self) -> None:
        """The Fig. 10 trajectories (``cfg.trajectory`` 1, 2) from the control phase's
        start time and angle; 0 leaves the controller's own smooth move."""
        cfg, t0, th0 = self.cfg, self.t_phase, self.theta_hold
        a = cfg.theta_ref
        T = max(cfg.trajectory_time, 0.5, self.control.min_move_time(a))
        if cfg.trajectory == 1:
            segments = [(t0, T, a), (t0 + T + 1.0, 0.75 * T, -0.5 * a),
                        (t0 + 1.75 * T + 2.0, 0.75 * T, 0.5 * a)]
            self.control.set_trajectory(MultiMove(th0, segments, self.control.r))
        elif cfg.trajectory == 2:
            self.control.set_trajectory(SineTrajectory(th0, a, cfg.trajectory_freq, t0,
                                                       cfg.trajectory_time, self.control.r))

    def _chain_experiment(self, theta_m0: float = 0.0) -> ChainExperiment:
        """Experiment 2 with the configured excitation, from motor angle ``theta_m0``."""
        return ChainExperiment(self.cfg, self.actuator,
                               excitation="multisine" if self.cfg.excitation == 1 else "sine",
                               theta_m0=theta_m0)

    def _finish_identification(self) -> None:
        assert self.exp2 is not None and self.actuator is not None
        self.chain = self.exp2.result()
        model = identify(self.actuator, self.chain, self.cfg)
        out = self.out
        out.k_hat_ci, out.B_hat_ci = self.chain.k_ci, self.chain.B_ci
        out.k_hat_paper = self.chain.k_hat_paper
        if self.cfg.mode == MODE_IDENTIFY:
            self.model = model
            out.k_hat, out.B_hat, out.k_t_hat = model.k, model.B, model.k_t
            out.tau_coulomb_hat, out.b_visc_hat = model.tau_coulomb, model.b_visc
            self.phase = P_IDENTIFIED
        else:
            self._start_observers(model)

    # ------------------------------------------------------------------ per step
    def step(self, i_a: float, omega_m: float) -> ControllerOutputs:
        """One sample with the measurements at ``t_k = k h``; returns the outputs."""
        for name, value in (("i_a", i_a), ("omega_m", omega_m)):
            if not math.isfinite(value):
                raise InputError(name, value)
        t = self.k * self.h
        out = self.out
        out.theta_hat_m = self.angle.step(omega_m, self.h)
        if self.phase == P_EXP1:
            u = self.exp1.step(i_a, omega_m)
            out.theta_hat = [out.theta_hat_m] * self.cfg.n
            if self.exp1.done:
                self.actuator = self.exp1.result()
                out.k_t_hat = self.actuator.k_t
                out.tau_coulomb_hat, out.b_visc_hat = self.actuator.tau_coulomb, self.actuator.b_visc
                self.exp2 = self._chain_experiment(self.exp1.theta_m)
                self.exp1 = None  # its data are in the result; keep the state small
                self.phase = P_EXP2
        elif self.phase == P_EXP2:
            u = self.exp2.step(i_a, omega_m)
            out.theta_hat_rigid = self.exp2.theta_hat_rigid
            out.tau_ref_hat = self.exp2.tau_ref_hat
            out.theta_hat = [out.theta_hat_rigid] * self.cfg.n
            if self.exp2.done:
                self._finish_identification()
                self.exp2 = None
        elif self.phase == P_IDENTIFIED:
            u = 0.0
            out.theta_hat = [out.theta_hat_m] * self.cfg.n
        else:
            u = self._observe_and_control(t, i_a, omega_m)
        out.i_ref = float(u)
        self.u_last = float(u)
        self.k += 1
        return out

    def _observe_and_control(self, t: float, i_a: float, omega_m: float) -> float:
        cfg, out, model = self.cfg, self.out, self.model
        est = self.kalman.step(self.u_last, i_a, omega_m, self._tau_known)
        tau_f = model.tau_coulomb * float(np.sign(omega_m)) + model.b_visc * omega_m
        out.tau_ref_hat = self.dob.step(i_a, omega_m, tau_f)
        rec = self.recursive.step(out.tau_ref_hat, out.theta_hat_m, omega_m)
        out.theta_hat_kalman = [float(v) for v in est.theta[1:]]
        out.theta_hat_recursive = [float(v) for v in rec]
        out.tau_ext_hat = est.tau_ext
        if cfg.observer == OBSERVER_RECURSIVE:
            est = self._recursive_estimates(est, rec)
        out.theta_hat = [float(v) for v in est.theta[1:]]
        if self.phase == P_FORCING:
            return self._forcing(t, omega_m)
        u = self.control.step(t, est)
        self._tau_known = self.control.observer_known_torque()
        out.theta_ref_traj = float(self.control.reference(t)[0][cfg.controlled_mass])
        return u

    def _recursive_estimates(self, est: ChainEstimates, rec: np.ndarray) -> ChainEstimates:
        """The Kalman estimates with the loads replaced by the recursive chain's, and the
        one-step prediction made from those with the identified model."""
        n = self.cfg.n
        theta = np.concatenate(([est.theta[0]], rec))
        w_rec = np.asarray(self.recursive.omega_hat, dtype=float)
        omega = np.concatenate(([est.omega[0]], np.where(np.isfinite(w_rec), w_rec, est.omega[1:])))
        x = np.concatenate((theta, omega))
        x_next = self._phi @ x + self._gam * self.u_last
        return ChainEstimates(theta=theta, omega=omega, tau_ext=est.tau_ext, d_motor=est.d_motor,
                              tau_ref=est.tau_ref, x_next=x_next[: 2 * (n + 1)],
                              theta_count=est.theta_count)

    def _forcing(self, t: float, omega_m: float) -> float:
        """Fig. 7's forcing: Schroeder-phased multi-sine current of peak about
        ``forcing_amplitude`` on :data:`FORCING_LINES`, with a weak collocated motor
        loop (rigid-body bandwidth 2 rad/s) that keeps the drive near where it was."""
        cfg, model = self.cfg, self.model
        tau = t - self.t_phase
        L = len(FORCING_LINES)
        s = sum(math.sin(w * tau - math.pi * i * (i - 1) / L)
                for i, w in enumerate(FORCING_LINES, start=1))
        J_tot = model.J_m + sum(model.J)
        wb = 2.0
        tau_pd = -J_tot * (wb * wb * (self.out.theta_hat_m - self.theta_hold) + 1.4 * wb * omega_m)
        u = cfg.forcing_amplitude * s / math.sqrt(L) + tau_pd / model.k_t
        return min(max(u, -cfg.i_max), cfg.i_max)

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue bit for bit (JSON-able)."""
        st: dict[str, Any] = {
            "k": self.k, "angle": self.angle.get_state(), "u_last": self.u_last,
            "out": asdict(self.out), "t_phase": self.t_phase, "theta_hold": self.theta_hold,
            "tau_known": self._tau_known,
            "actuator": self.actuator.to_dict() if self.actuator else None,
            "chain": self.chain.to_dict() if self.chain else None,
            "model": self.model.to_dict() if self.model else None,
        }
        for name in ("exp1", "exp2", "kalman", "recursive", "dob", "control"):
            block = getattr(self, name)
            st[name] = block.get_state() if block is not None else None
        return st

    def set_state(self, st: dict[str, Any]) -> None:
        """Restore a state from :meth:`get_state` (rebuilding the blocks it had)."""
        cfg = self.cfg
        self.actuator = ActuatorEstimate.from_dict(st["actuator"]) if st["actuator"] else None
        self.chain = ChainEstimate.from_dict(st["chain"]) if st["chain"] else None
        self.k = int(st["k"])
        self.angle.set_state(st["angle"])
        self.exp1 = ActuatorExperiment(cfg) if st["exp1"] is not None else None
        self.exp2 = self._chain_experiment() if st["exp2"] is not None else None
        model = IdentifiedModel.from_dict(st["model"]) if st["model"] else None
        if model is not None and model != self.model and st["kalman"] is not None:
            self._start_observers(model)
        self.model = model
        self.u_last = float(st["u_last"])
        self.t_phase = float(st["t_phase"])
        self.theta_hold = float(st["theta_hold"])
        if self.control is not None and st["control"] is not None and cfg.trajectory != 0:
            # Custom trajectories are not in the controller's state: they follow from
            # the configuration and the control phase's start (restored just above).
            self._set_trajectory()
        for name in ("exp1", "exp2", "kalman", "recursive", "dob", "control"):
            block = getattr(self, name)
            if st[name] is None:
                setattr(self, name, None)
            elif block is not None:
                block.set_state(st[name])
        self._tau_known = float(st["tau_known"])
        o = dict(st["out"])
        self.out = ControllerOutputs(**o)
