"""Plain Python closed loops of the controller's blocks with the plant model (no FMI).

Shared by the benchmarks (``benchmarks/control_accuracy.py``,
``benchmarks/identification_accuracy.py``), which put this directory on ``sys.path``.

Coupling as in INTERFACE.md: at step k the blocks get the plant's outputs ``y_k``; the
command they compute then is applied by the plant over the NEXT step (one-step delay),
so the plant is stepped with the previous command.

* :func:`control_loop`: plant + :class:`~sensorless.measurement.Measurement` +
  :class:`~sensorless.kalman.KalmanChainObserver` + law 0
  (:class:`~sensorless.damped_pid.DampedPid`), the blocks the supervisor runs in control;
  optionally an open-loop current first (or throughout: an observer-only run).
* :func:`identify_plant`: experiment 1, its fit, experiment 2 and its fits, set up as the
  supervisor sets them up.
* :func:`supervised_rest`: the whole controller (identification, then control) on a rig,
  as benchmarks/random_rigs.py runs it, and the loads over the last second.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from sensorless.config import DriveData, ControllerConfig, IdentificationConfig
from sensorless.damped_pid import ControlOptions, DampedPid
from sensorless.estimates import ActuatorEstimate, ChainEstimate, identify
from sensorless.experiments import ActuatorExperiment, ChainExperiment
from sensorless.fits import fit_actuator, fit_chain
from sensorless.kalman import KalmanChainObserver, KalmanTuning
from sensorless.laws import ControlStart
from sensorless.measurement import Measurement, Sample
from sensorless.model import DiscreteModel, IdentifiedModel
from sensorless.supervisor import SensorlessController
from sensorless.trajectories import Trajectory
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

#: Communication step (s) of every loop here.
H = 1e-3
#: Disturbance-observer cut-off (rad/s) of the identification (Table 1).
G_DIST = 100.0
#: Excitation of experiment 2 (IdentificationConfig.excitation).
SINE, MULTISINE = 0, 1


def _zero(_: float) -> float:
    return 0.0


def perturbed_model(p: DriveParameters) -> IdentifiedModel:
    """The controller's knowledge of plant ``p`` after a realistic identification:
    nominal ``J_m``, ``k`` +0.5 %, ``k_t`` -0.5 %, ``B`` unknown (0), Coulomb friction
    20 % low, viscous friction 20 % high."""
    return IdentifiedModel(J_m=2.09e-5, J=p.J, k=p.k * 1.005, B=0.0, k_t=p.k_t * 0.995,
                           tau_coulomb=0.8 * p.tau_coulomb, b_visc=1.2 * p.b_visc)


@dataclass
class ControlRun:
    """What :func:`control_loop` recorded, one row per step k (SI units).

    Attributes:
        theta: true angles after step k, i.e. at ``t_{k+1}``, motor first (rad).
        theta_sampled: true angles the blocks sampled at ``t_k`` (rad).
        theta_hat: the observer's filtered angles at ``t_k`` (rad).
        u: command computed at step k (A), applied over ``[t_{k+1}, t_{k+2}]``.
        tau_ext_hat: the observer's external-torque estimate (N m).
        law: the control law (None if control never started).
        cost: mean CPU time per step of measurement + observer + law (s).
    """

    theta: np.ndarray
    theta_sampled: np.ndarray
    theta_hat: np.ndarray
    u: np.ndarray
    tau_ext_hat: np.ndarray
    law: DampedPid | None
    cost: float


def control_loop(p: DriveParameters, model: IdentifiedModel, cfg: ControllerConfig, T: float,
                 tau_ext: Callable[[float], float] = _zero, t_start: float = 0.0,
                 pre_current: Callable[[float], float] = _zero,
                 pre_known_torque: Callable[[Sample], float] | None = None,
                 trajectory: Trajectory | None = None, options: ControlOptions | None = None,
                 tuning: KalmanTuning | None = None) -> ControlRun:
    """Run plant ``p`` for ``T`` s with the controller's control blocks on ``model``.

    Before ``t_start`` (s) the command is the open-loop current ``pre_current(t)`` (A)
    for the step at ``t`` it is applied from, and the observer is told the known motor
    torque ``pre_known_torque(sample)`` (N m) for the coming step (None: 0); from
    ``t_start`` law 0 starts from the estimate (``ControlStart`` at that sample), with
    ``trajectory`` instead of its own reference if given.  ``tau_ext(t)`` (N m) acts on
    the last load; ``tuning`` defaults to the closed loop's for the plant's encoder.
    """
    plant = FlexibleDriveModel(p)
    tuning = tuning if tuning is not None else KalmanTuning(encoder_cpr=p.encoder_cpr)
    dm = DiscreteModel(model, H, tuning.t_leak)
    obs = KalmanChainObserver(dm, tuning)
    meas = Measurement(cfg.measurement.g_dist, H)
    law: DampedPid | None = None
    y = plant.outputs
    u_prev, fr_prev = 0.0, 0.0  # command and known torque over the coming step
    k0 = int(round(t_start / H)) if math.isfinite(t_start) else math.inf
    n = int(round(T / H))
    th, th_s, th_hat, us, te = [], [], [], [], []
    busy = 0.0
    for k in range(n):
        th_s.append(np.r_[y.theta_m, y.theta])
        c0 = time.perf_counter()
        s = meas.step(y.i_a, y.omega_m)
        t = s.t
        if k < k0:
            if pre_known_torque is not None:
                fr_prev = pre_known_torque(s)
            est = obs.step(s, u_prev, fr_prev)
            u, fr = pre_current(t + H), 0.0
        else:
            est = obs.step(s, u_prev, fr_prev)
            if law is None:
                rigid = float(model.masses @ est.theta / model.masses.sum())
                law = DampedPid(cfg, dm, ControlStart(t, t, s.theta_m, rigid), options)
                if trajectory is not None:
                    law.traj = trajectory
            u = law.step(t, est, s)
            fr = law.known_torque()
        busy += time.perf_counter() - c0
        y = plant.step(u_prev, tau_ext(t), H)
        u_prev, fr_prev = u, fr
        th.append(np.r_[y.theta_m, y.theta])
        th_hat.append(est.theta)
        us.append(u)
        te.append(est.tau_ext)
    return ControlRun(np.array(th), np.array(th_s), np.array(th_hat), np.array(us),
                      np.array(te), law, busy / max(1, n))


def run_experiment(exp: ActuatorExperiment | ChainExperiment, plant: FlexibleDriveModel,
                   meas: Measurement, h: float = H) -> float:
    """Drive ``exp`` to completion on ``plant`` through ``meas`` (one-step delay), the
    plant stepped by ``h`` (s, the experiment's sample time); returns the mean CPU time
    per step of measurement + experiment (s)."""
    u_prev = 0.0
    y = plant.outputs
    busy, n = 0.0, 0
    while not exp.done:
        t0 = time.perf_counter()
        u = exp.step(meas.step(y.i_a, y.omega_m))
        busy += time.perf_counter() - t0
        n += 1
        y = plant.step(u_prev, 0.0, h)
        u_prev = u
    return busy / max(n, 1)


def chain_experiment(drive: DriveData, act: ActuatorEstimate, excitation: int = MULTISINE,
                     theta_m0: float = 0.0, **kw) -> tuple[ChainExperiment, Measurement]:
    """Experiment 2 and the measurement block set up as the supervisor sets them up:
    the count angle continues from ``theta_m0`` (rad), the disturbance observer runs on
    experiment 1's ``k_t`` and friction."""
    meas = Measurement(G_DIST, H)
    meas.angle.theta = theta_m0
    meas.set_actuator(drive.J_m_nom, act.k_t, *act.friction_coefficients)
    exp = ChainExperiment(drive, IdentificationConfig(excitation=excitation), act,
                          theta_m0=theta_m0, **kw)
    return exp, meas


@dataclass
class IdentificationRun:
    """Result of :func:`identify_plant`.

    Attributes:
        actuator, chain, model: experiment 1's and 2's estimates, the identified model.
        exp1, exp2: the experiments (records, durations, windows).
        end1, end2: the plant's outputs at the end of each experiment.
        cost1, cost2: mean CPU time per step of each experiment incl. measurement (s).
        t_fit: CPU time of experiment 2's fits (s).
    """

    actuator: ActuatorEstimate
    chain: ChainEstimate
    model: IdentifiedModel
    exp1: ActuatorExperiment
    exp2: ChainExperiment
    end1: object
    end2: object
    cost1: float
    cost2: float
    t_fit: float


def identify_plant(p: DriveParameters, J: tuple[float, ...],
                   excitation: int = MULTISINE) -> IdentificationRun:
    """Both experiments on a fresh plant ``p``; the controller is told the load
    inertias ``J`` (kg m^2) and otherwise the data sheet's defaults."""
    drive = DriveData(J=tuple(J))
    plant = FlexibleDriveModel(p)
    e1, m1 = ActuatorExperiment(drive), Measurement(G_DIST, H)
    c1 = run_experiment(e1, plant, m1)
    act = fit_actuator(e1.records(), e1.plateaus, e1.J_total)
    end1 = plant.outputs
    e2, m2 = chain_experiment(drive, act, excitation, theta_m0=m1.angle.value)
    c2 = run_experiment(e2, plant, m2)
    t0 = time.perf_counter()
    chain = fit_chain(e2.records(), e2.windows, e2.lines_w, drive, act, G_DIST, e2.multisine)
    t_fit = time.perf_counter() - t0
    return IdentificationRun(act, chain, identify(act, chain, drive), e1, e2, end1,
                             plant.outputs, c1, c2, t_fit)


def supervised_rest(rig: dict, par: dict, seconds: float = 10.0,
                    t_max: float = 80.0) -> tuple[float, float, SensorlessController]:
    """Identify and control the plant ``rig`` (DriveParameters' fields) with the controller
    ``par`` (its FMU parameters), as benchmarks/random_rigs.py judges a rig: the loads'
    p-p (deg, the worst load) and the controlled load's error from its set-point (deg)
    over the last second of ``seconds`` of control (or of a fault), on the plant's true
    angles, and the controller.  Ends at ``t_max`` (s) if control never starts.  The
    plant steps at the controller's sample time."""
    ctrl = SensorlessController(ControllerConfig.from_parameters(par))
    plant = FlexibleDriveModel(DriveParameters(**rig))
    h = ctrl.cfg.h
    y, u, k, t_ctrl, th = plant.outputs, 0.0, 0, None, []
    while True:
        o = ctrl.step(y.i_a, y.omega_m)
        t = k * h
        if t_ctrl is None and o.phase in (4, 9):  # control, or a fault
            t_ctrl = t
        y = plant.step(u, 0.0, h)
        u = o.i_ref
        th.append(y.theta)
        k += 1
        if (t_ctrl is not None and t >= t_ctrl + seconds) or t > t_max:
            break
    return (*rest_figures(th, ctrl), ctrl)


def rest_figures(th: list, ctrl: SensorlessController) -> tuple[float, float]:
    """What :func:`supervised_rest` judges, from the loads' true angles ``th`` (rad, one
    sequence per sample) of a run ending now: the loads' p-p (deg, the worst load) and the
    controlled load's error from its set-point (deg) over the last second."""
    last = np.array(th[-int(round(1.0 / ctrl.cfg.h)):])
    j = ctrl.cfg.control.controlled_mass
    err = math.degrees(float(last[:, j - 1].mean()) - ctrl.cfg.control.theta_ref)
    return math.degrees(float(np.ptp(last, axis=0).max())), err
