"""The controller's phase machine: which block runs, and what each phase hands on.

:class:`SensorlessController` is everything the controller FMU does, in plain Python.
One call of :meth:`SensorlessController.step` per sample with the two measurements of
the step just ended (``i_a`` in A, ``omega_m`` in rad/s); the command it leaves in
``out.i_ref`` is applied by the plant one step later (the coupling of docs/interface.md).  The
blocks, in the order a sample passes them: :mod:`~sensorless.measurement` (count
angle, reflected torque) -> the running experiment (:mod:`~sensorless.experiments`,
fitted by :mod:`~sensorless.fits`) or the observers (:mod:`~sensorless.observers`) ->
the control law (:mod:`~sensorless.laws`).

Phases (the FMU's ``phase`` output, :data:`PHASES`): mode 0 runs 1 -> 2 -> 4 (or 5),
mode 1 runs 1 -> 2 -> 3, mode 2 starts in 4 (or 5) with the start values.  Phase 9:
the controller has stopped itself (``out.fault``, the reason in
:attr:`SensorlessController.messages`); the command then holds the motor at its angle
(``fault_reaction`` 1, :mod:`~sensorless.fault_reaction`) or is 0 (``fault_reaction`` 0).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from flexdrive_common.chain import modal_frequencies
from flexdrive_common.errors import FlexDriveError, ParameterError
from sensorless.config import MODE_CONTROL, MODE_IDENTIFY, LAW_PAPER, LAW_PRODUCT, ControllerConfig
from sensorless.damped_pid import DampedPid, law_gains
from sensorless.dither import PeriodMean, dither_counts
from sensorless.estimates import ActuatorEstimate, ChainEstimate, identify
from sensorless.experiments import (BAND_RUNS, BAND_TOLERANCE_OCTAVES, EXP1_RUNS,
                                    EXP1_SLOWDOWN_STEP, F_INIT_RIG, PERIODS_FACTOR_MAX,
                                    SATURATION_SHARE_MAX,
                                    ActuatorExperiment, ChainExperiment, band_for, band_stands,
                                    highest_band)
from sensorless.fault_reaction import REACTION_HOLD, FaultHold
from sensorless.fits import fit_actuator, fit_chain
from sensorless.kalman import KalmanTuning, innovation_sigma, kalman_gain
from sensorless.laws import ControlLaw, ControlStart, ForcingTest, PaperPid
from sensorless.measurement import Measurement, Sample
from sensorless.model import DiscreteModel, IdentifiedModel
from sensorless.monitor import FaultDetected, Monitor, MonitorConfig, check_identification
from sensorless.observers import ObserverBank
from sensorless.plan import ExperimentNeeds, actuator_needs, chain_needs, check_travel, experiment_needs
from sensorless.robustness import (COUNT_NOISE_COMMAND_SHARE, MOTOR_DAMPING_MARGIN, command_noise,
                                   quiet_tuning, robust_tuning)
from sensorless.scales import RIG, DriveScales

PHASES: dict[int, str] = {
    0: "initialising",
    1: "experiment 1 (actuator: friction, torque constant)",
    2: "experiment 2 (chain: stiffness, damping)",
    3: "identified, motor released (mode 1 ends here)",
    4: "control",
    5: "estimation test: forcing through the resonances (Fig. 7)",
    9: "fault: the controller stopped itself (the motor held at its angle, or released with "
       "fault_reaction 0; the log says which check failed)",
}
P_INIT, P_EXP1, P_EXP2, P_IDENTIFIED, P_CONTROL, P_FORCING = range(6)
P_FAULT = 9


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
    tau_load_hat: float = 0.0
    current_bandwidth_hat: float = 0.0
    current_noise_hat: float = 0.0
    B_design: float = 0.0
    theta_ref_traj: float = 0.0
    kp_used: float = 0.0
    ki_used: float = 0.0
    kd_used: float = 0.0
    phase: int = P_INIT
    fault: bool = False

    def __post_init__(self) -> None:
        for name in ("theta_hat", "theta_hat_kalman", "theta_hat_recursive"):
            if not getattr(self, name):
                setattr(self, name, [0.0] * self.n)


class SensorlessController:
    """The whole controller (module docstring)."""

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self.h = cfg.h
        self.scales = DriveScales.of(cfg.drive)
        self.measure = Measurement(cfg.measurement.g_dist, self.h)
        self.out = ControllerOutputs(n=cfg.n, k_t_hat=cfg.drive.k_t_nom)
        self.exp: ActuatorExperiment | ChainExperiment | None = None
        #: experiment 2's fundamental (rad/s; None until it starts) and its runs so far
        self.f_init: float | None = None
        self.band_runs = 1
        self.k_est: float | None = None  # the last run's stiffness (N m/rad), for the next
        #: each experiment's motor loop (MotorLoop's slowdown: a rerun's, after a run
        #: that oscillated; experiment 2 starts from experiment 1's) and the runs of
        #: experiment 1 so far
        self.exp1_slowdown = self.loop_slowdown = 1.0
        #: experiment 1's times per the drive's: more where the chain is slower than the rig's
        self.exp1_time = 1.0
        self.exp1_runs = 1
        self.periods_factor = 1  # experiment 2's analysis periods per its rule's
        #: the best earlier run of experiment 2 the identification check accepts, and
        #: its top line (rad/s): used where the last run's interval is too wide
        self.best_chain: ChainEstimate | None = None
        self.best_top = 0.0
        self.actuator: ActuatorEstimate | None = None
        self.chain: ChainEstimate | None = None
        self.model: IdentifiedModel | None = None
        self.observers: ObserverBank | None = None
        self.law: ControlLaw | None = None
        self.monitor: Monitor | None = None
        self.start: ControlStart | None = None
        self.t_now = 0.0  # time of the sample being processed (s): t = k h
        self.t_phase = 0.0  # when the phase began (s)
        self.theta_hold = 0.0  # the count angle then (rad)
        self.u_last = 0.0  # the command the plant applies over the coming step (A)
        self.tau_known = 0.0  # the motor torque the observer is told of (N m)
        self.ext_mean: PeriodMean | None = None  # tau_ext_hat's reading while the dither runs
        self.reaction: FaultHold | None = None  # the hold after a fault (fault_reaction 1)
        #: what the controller has to say (the FMU logs and clears it after each step):
        #: warnings and faults, and notes (what the experiments need, ...)
        self.messages: list[str] = []
        self.notes: list[str] = []
        self._handlers: dict[int, Callable[[Sample], float]] = {
            P_EXP1: self._step_actuator, P_EXP2: self._step_chain,
            P_CONTROL: self._step_control, P_FORCING: self._step_control,
            P_FAULT: self._step_fault}
        if cfg.mode == MODE_CONTROL:
            s = cfg.start
            self._enter_control(IdentifiedModel(
                J_m=cfg.drive.J_m_nom, J=tuple(cfg.drive.J), k=s.k_hat_start, B=s.B_hat_start,
                k_t=cfg.drive.k_t_nom, tau_coulomb=s.tau_coulomb_start, b_visc=s.b_visc_start,
                current_bandwidth=s.current_bandwidth_start,
                tau_load=cfg.control.tau_load_start))
        else:
            self._start_actuator_experiment(0.0)
            for needs in experiment_needs(cfg, self.exp):
                self._plan(needs)
            self._set_phase(P_EXP1)

    @property
    def phase(self) -> int:
        """The ``phase`` output (:data:`PHASES`)."""
        return self.out.phase

    def _set_phase(self, value: int) -> None:
        self.out.phase = value
        self.t_phase = self.t_now
        self.theta_hold = self.measure.angle.value

    # ------------------------------------------------------------------ transitions
    def _start_chain_experiment(self, actuator: ActuatorEstimate, theta_m0: float) -> None:
        self.actuator = actuator
        self.measure.set_actuator(self.cfg.drive.J_m_nom, actuator.k_t,
                                  *actuator.friction_coefficients)
        self.exp = ChainExperiment(self.cfg.drive, self.cfg.identification, actuator,
                                   f_init=self.f_init, k_est=self.k_est, theta_m0=theta_m0,
                                   slowdown=self.loop_slowdown,
                                   periods_factor=self.periods_factor)
        if self.f_init is not None:  # a band of its own: what it needs, before it starts
            self._plan(chain_needs(self.cfg, self.exp))
        self.f_init = self.exp.f_init

    def _actuator_again(self, exp: ActuatorExperiment, theta_m: float) -> bool:
        """Whether experiment 1's command sat at the current limit for more than
        :data:`~sensorless.experiments.SATURATION_SHARE_MAX` of its samples (its loop
        oscillated) and its fit is not the drive's (no fit, or ``k_t`` beyond the
        identification check's torque-scale range of ``k_t_nom``); if so, it runs again once from
        where the motor is, its loop twice slower (:class:`~sensorless.excitation.MotorLoop`)."""
        share = exp.saturated_share
        if share <= SATURATION_SHARE_MAX or self.exp1_runs >= EXP1_RUNS:
            return False
        rec = exp.records()
        lo, hi = MonitorConfig().scale_range
        try:  # a run whose fit is the drive's (k_t within the check's range) is kept
            k_t = fit_actuator(rec, exp.plateaus, exp.J_total).k_t
            if lo <= k_t / self.cfg.drive.k_t_nom <= hi:
                return False
        except FlexDriveError:
            pass
        return self._rerun_slower(1, f"experiment 1's command sat at the current limit in "
                                  f"{100 * share:.1f} % of its samples (its motor loop "
                                  f"oscillated) and did not fit:", theta_m)

    def _rerun_slower(self, which: int, why: str, theta_m: float) -> bool:
        """Run experiment ``which`` (1 or 2) again from ``theta_m`` (rad) with its motor
        loop twice slower (experiment 1 after its first rerun: ``EXP1_SLOWDOWN_STEP``
        times), if it has runs left (``EXP1_RUNS``; ``BAND_RUNS`` for experiment 2), and
        say ``why``; False if none is left."""
        if which == 1:
            if self.exp1_runs >= EXP1_RUNS:
                return False
            self.exp1_runs += 1
            self.exp1_slowdown *= 2.0 if self.exp1_slowdown == 1.0 else EXP1_SLOWDOWN_STEP
            slow = self.exp1_slowdown
        else:
            if self.band_runs >= BAND_RUNS:
                return False
            self.band_runs += 1
            self.loop_slowdown *= 2.0
            slow = self.loop_slowdown
        self.notes.append(f"{why} again with the loop {slow:g}x slower")
        if which == 1:
            self._start_actuator_experiment(theta_m)
        else:
            self._start_chain_experiment(self.actuator, theta_m)
        return True

    def _stop_oscillating_run(self, which: int, exp: ActuatorExperiment | ChainExperiment,
                              theta_m: float) -> None:
        """Stop experiment ``which`` (1 or 2) now: its command sat at the current limit
        for more than :data:`~sensorless.experiments.DUTY_MAX` of the last ``t_watch`` s.
        It runs again from where the motor is with its loop twice slower while runs are
        left (experiment 1: ``EXP1_RUNS``, experiment 2: ``BAND_RUNS``); else the
        controller stops itself (:class:`~sensorless.monitor.FaultDetected`)."""
        what = (f"experiment {which}'s command sat at the current limit for "
                f"{100 * exp.duty:.0f} % of the last {exp.t_watch:.3g} s (its motor loop "
                f"oscillates)")
        if not self._rerun_slower(which, f"{what}: stopped,", theta_m):
            raise FaultDetected("current limit", f"{what}, also slowed: this drive's chain "
                                "lies beyond what the motor loop can damp at this sample time")

    def _plan(self, needs: ExperimentNeeds, prefix: str = "") -> None:
        """An experiment about to run: refused if it needs more travel than
        ``travel_limit``, else what it needs noted (``prefix`` first)."""
        check_travel(self.cfg, needs)
        self.notes.append(prefix + needs.line(self.cfg.drive.i_max))

    def _start_actuator_experiment(self, theta_m0: float) -> None:
        self.exp = ActuatorExperiment(self.cfg.drive, slowdown=self.exp1_slowdown, theta_m0=theta_m0,
                                      travel_limit=self.cfg.identification.travel_limit,
                                      time_factor=self.exp1_time)

    def _loop_slows(self, chain: ChainEstimate) -> bool:
        """Whether the run's command sat at the current limit for more than
        :data:`~sensorless.experiments.SATURATION_SHARE_MAX` of its samples and its fit
        ``chain`` is not determined (k's interval or the torque scale beyond the
        identification check's bounds); if so, experiment 2 runs again on the same band
        with its motor loop twice slower, from where the motor is (within ``BAND_RUNS``
        runs in all).  A run
        whose lines still determine k is kept, saturated or not (count noise through the
        loop's damping clips a few samples of a coarse encoder's run)."""
        share = self.exp.saturated_share
        if share <= SATURATION_SHARE_MAX or self.band_runs >= BAND_RUNS:
            return False
        mc = MonitorConfig()
        lo, hi = mc.scale_range
        if (math.isfinite(chain.k_hat) and chain.k_hat > 0.0
                and chain.k_ci <= mc.k_ci_max * chain.k_hat and lo <= chain.torque_scale <= hi):
            return False
        return self._rerun_slower(2, f"experiment 2's command sat at the current limit in "
                                  f"{100 * share:.1f} % of its samples (its motor loop "
                                  f"oscillated) and did not fit:", self.measure.angle.value)

    @property
    def _checked_band(self) -> bool:
        """Experiment 2 is the product's to repeat and choose among: the band placed by
        the chain (``f_init`` -1) and the fail-safe's check on (``fail_safe`` 1).  A band
        the user gave, or a run measured as it is, stays one run."""
        return bool(self.cfg.identification.auto_band and self.cfg.control.fail_safe)

    def _accepted(self, chain: ChainEstimate, top_line: float) -> bool:
        """Whether the identification check (:func:`~sensorless.monitor.check_identification`)
        accepts the run's fit ``chain`` on a band whose top line is ``top_line`` (rad/s)."""
        d = self.cfg.drive
        try:
            check_identification(chain, identify(self.actuator, chain, d,
                                                 self.cfg.identification.k_source), top_line)
        except (FaultDetected, FlexDriveError):
            return False
        return True

    def _keep_if_best(self, chain: ChainEstimate, top_line: float, accepted: bool) -> None:
        """Keep ``chain`` as the best run so far if the check ``accepted`` it
        (:meth:`_accepted`) and its relative interval on k is the narrowest yet."""
        if not accepted:
            return
        best = self.best_chain
        if best is None or chain.k_ci / chain.k_hat < best.k_ci / best.k_hat:
            self.best_chain, self.best_top = chain, float(top_line)

    def _more_periods(self, chain: ChainEstimate) -> bool:
        """Whether the run, on a band that stands, left k's interval wider than the
        identification check accepts (``k_ci_max``); if so, experiment 2 runs again on
        the same band with as many more analysis periods as bring the interval, falling
        as one over the root of the data, to 0.8 of the bound (at most
        :data:`~sensorless.experiments.PERIODS_FACTOR_MAX` times the rule's; within
        ``BAND_RUNS`` runs in all)."""
        bound = MonitorConfig().k_ci_max
        if not self._checked_band:
            return False
        if not (math.isfinite(chain.k_hat) and chain.k_hat > 0.0 and math.isfinite(chain.k_ci)):
            return False
        rel = chain.k_ci / chain.k_hat
        if (rel <= bound or self.band_runs >= BAND_RUNS
                or self.periods_factor >= PERIODS_FACTOR_MAX):
            return False
        ratio = rel / (0.8 * bound)
        want = math.ceil(self.periods_factor * ratio * ratio)
        self.periods_factor = min(PERIODS_FACTOR_MAX, max(self.periods_factor + 1, want))
        self.notes.append(f"experiment 2 left k's interval at {100 * rel:.1f} % (more than "
                          f"{100 * bound:g} %): again on the same band with "
                          f"{self.periods_factor}x the analysis periods")
        self.band_runs += 1
        self.k_est = chain.k_hat
        self._start_chain_experiment(self.actuator, self.measure.angle.value)
        return True

    def _band_moves(self, k_hat: float, k_ci: float) -> bool:
        """With ``f_init`` -1: whether the first mode of the chain of stiffness
        ``k_hat + k_ci`` (N m/rad: the upper end of the impedance fit's interval, so a
        run whose lines sat too low to see the chain moves up as far as its data allow)
        and the told inertias asks for another band
        (:func:`~sensorless.experiments.band_for`); if so, experiment 2 runs again on it
        from where the motor is (at most ``BAND_RUNS`` runs in all)."""
        if not self.cfg.identification.auto_band or self.band_runs >= BAND_RUNS:
            return False
        d, k_up = self.cfg.drive, k_hat + k_ci
        w1 = (float(modal_frequencies(d.J_m_nom, d.J, k_up)[0])
              if math.isfinite(k_up) and k_up > 0.0 else math.nan)
        if math.isfinite(w1) and band_stands(self.f_init, w1):
            return False
        # at most two octaves up a run (a run whose lines saw nothing of the chain has an
        # unbounded interval), and no higher than the sample time allows the top line
        f_new = band_for(w1)
        if not math.isfinite(f_new) or f_new > 4.0 * self.f_init:
            f_new = 4.0 * self.f_init
        f_new = min(f_new, highest_band(self.cfg.identification.top_line(1.0), self.h))
        if f_new == self.f_init:
            return False
        self.notes.append(f"experiment 2 at f_init = {self.f_init:.4g} rad/s saw a first mode of "
                             f"{w1:.4g} rad/s: again at f_init = {f_new:.4g} rad/s")
        self.band_runs += 1
        self.f_init = f_new
        self.k_est = k_hat if math.isfinite(k_hat) and k_hat > 0.0 else None
        t_band = F_INIT_RIG / f_new / DriveScales.for_experiments(d).factor(time=1)
        if t_band > self.exp1_time * 2.0 ** BAND_TOLERANCE_OCTAVES:
            # experiment 1's momentum balance between its plateaus takes the chain as
            # rigid: on a chain this much slower its loads still swing from the ramps
            # within the windows (k_t 33 % off, a phantom Coulomb friction, on joints 10x
            # softer); again in the chain's time, then experiment 2 on the new band
            self.exp1_time = t_band
            self._start_actuator_experiment(self.measure.angle.value)
            assert isinstance(self.exp, ActuatorExperiment)
            self._plan(actuator_needs(self.cfg, self.exp),
                       f"experiment 1 again in the chain's time ({t_band:.3g}x): ")
            self._set_phase(P_EXP1)
            return True
        self._start_chain_experiment(self.actuator, self.measure.angle.value)
        return True

    def _show_model(self, model: IdentifiedModel) -> None:
        """The model's values as outputs; ``B_hat`` is the fit's estimate (clipped at 0),
        ``B_design`` the damping the observers and the law count on (its interval's
        lower end)."""
        out = self.out
        out.k_hat, out.B_design, out.k_t_hat = model.k, model.B, model.k_t
        out.B_hat = max(0.0, self.chain.B_hat) if self.chain is not None else model.B
        out.tau_coulomb_hat, out.b_visc_hat = model.tau_coulomb, model.b_visc
        out.tau_load_hat = model.tau_load
        out.current_bandwidth_hat = model.current_bandwidth

    def _enter_control(self, model: IdentifiedModel) -> None:
        """Enter control (or the estimation test) on ``model``."""
        self.model = model
        self._show_model(model)
        self._set_phase(P_FORCING if self.cfg.test.forcing_amplitude > 0.0 else P_CONTROL)
        self._build_observers(model, self.theta_hold)

    def _build_observers(self, model: IdentifiedModel, theta0: float,
                         restoring: bool = False) -> None:
        """The discretised model, the reflected torque on it and both observers, every
        body at rest at ``theta0`` (rad); ``restoring``: from a saved state (its notes
        were kept with it)."""
        cfg = self.cfg
        testing = cfg.test.forcing_amplitude > 0.0
        # The closed-loop tuning trades estimation accuracy for a quiet command; the
        # estimation test has no loop to disturb and uses the estimation preset.
        cpr = cfg.drive.encoder_cpr
        scales = self.control_scales(model)
        tuning = (KalmanTuning.for_estimation(cpr) if testing
                  else KalmanTuning(encoder_cpr=cpr)).scaled(scales)
        self.dm = DiscreteModel(model, self.h, tuning.t_leak)
        innovation_scale = 1.0
        gains = None
        if cfg.control.control_law == LAW_PRODUCT and not testing:
            try:
                gains = law_gains(cfg, self.dm, scales)
            except ParameterError:  # given gains the law refuses: its fault comes with it
                pass
        if gains is not None:
            # the loop must tolerate a motor damping the model lacks (sensorless.robustness)
            K_pid, K, _ = gains
            default = tuning
            j = cfg.control.controlled_mass
            tuning, doublings = robust_tuning(self.dm, tuning, K, K_pid, j, scales, cfg.drive.count)
            # and the count's noise must leave the command room (sensorless.robustness)
            tuning, halvings = quiet_tuning(self.dm, tuning, K, K_pid, j, scales, cfg.drive.count)
            if doublings or halvings:  # never below the validated default's bound
                innovation_scale = max(1.0, innovation_sigma(self.dm, tuning) / innovation_sigma(self.dm, default))
            if doublings and not restoring:
                self.notes.append(
                    f"the observer's motor torque noise {2 ** doublings:g}x the default: the "
                    f"loop tolerates a motor damping of {MOTOR_DAMPING_MARGIN:g} inertia/time "
                    f"the model lacks, or its friction cycle is within a count (the "
                    f"innovation bound x{innovation_scale:.3g})")
            if halvings and not restoring:
                rms = command_noise(self.dm, kalman_gain(self.dm, tuning), K, K_pid, j,
                                    cfg.drive.count) / cfg.drive.i_max
                self.notes.append(
                    f"the observer's disturbance random walks {0.5 ** halvings:g}x the default: "
                    f"the count's noise makes {rms:.3g} i_max rms of command (the rule's bound "
                    f"{COUNT_NOISE_COMMAND_SHARE:.3g}; the innovation bound x{innovation_scale:.3g})")
        self.measure.set_actuator(model.J_m, model.k_t, model.tau_coulomb, model.b_visc)
        self.observers = ObserverBank(cfg, self.dm, tuning, theta0)
        dither = (dither_counts(cfg, self.dm) * cfg.drive.count
                  if cfg.control.control_law == LAW_PRODUCT and not testing else 0.0)
        self.monitor = (Monitor(model, cfg.drive.i_max, self.h, cfg.drive.count,
                                MonitorConfig().scaled(self.scales),
                                at_rest_checks=not testing, dither=dither,
                                observer=self.observers.kalman, innovation_scale=innovation_scale)
                        if cfg.control.fail_safe else None)

    def control_scales(self, model: IdentifiedModel) -> DriveScales:
        """The scales the observers and the law are carried to the drive by.  Where the
        rig's band stands for the identified first mode
        (:func:`~sensorless.experiments.band_stands`: the validated range), the drive's
        own with the rig's time, exactly the rig's on the rig.  Beyond it, the rig as if
        scaled in time to this chain: the time of its first mode on the band's
        third-octave grid (:func:`~sensorless.experiments.band_for`) and the torque that
        time gives the drive's inertia, ``inertia / time^2``: the rig's tuning was made
        against the rig's modes (the alternatives: docs/design.md, section 3.10)."""
        w1 = float(modal_frequencies(model.J_m, model.J, model.k)[0])
        if band_stands(F_INIT_RIG, w1):
            return self.scales.with_time(RIG.time)
        t_c = RIG.time * F_INIT_RIG / band_for(w1)
        return DriveScales(torque=self.scales.inertia / (t_c * t_c), current=self.scales.current,
                           inertia=self.scales.inertia, time_override=t_c)

    def _make_law(self, start: ControlStart) -> ControlLaw:
        cfg = self.cfg
        if self.phase == P_FORCING:
            return ForcingTest(cfg, self.model, start, self.control_scales(self.model))
        if cfg.control.control_law == LAW_PAPER:
            return PaperPid(cfg, self.model, start)
        return DampedPid(cfg, self.dm, start, scales=self.control_scales(self.model))

    def _finish_identification(self) -> None:
        assert isinstance(self.exp, ChainExperiment) and self.actuator is not None
        cfg, exp = self.cfg, self.exp
        self.chain = fit_chain(exp.records(), exp.windows, exp.lines_w, cfg.drive, self.actuator,
                               cfg.measurement.g_dist, exp.multisine)
        top = exp.top_line
        if self._loop_slows(self.chain):
            return
        accepted = self._checked_band and self._accepted(self.chain, top)
        self._keep_if_best(self.chain, top, accepted)
        if self._band_moves(self.chain.k_hat, self.chain.k_ci):
            return
        if self._more_periods(self.chain):
            return
        if self._checked_band and self.best_chain is not None and not accepted:
            self.notes.append(f"the last run of experiment 2 left k's interval at "
                              f"{100 * self.chain.k_ci / self.chain.k_hat:.3g} %: the identification "
                              f"takes an earlier run's ({100 * self.best_chain.k_ci / self.best_chain.k_hat:.3g} %)")
            self.chain, top = self.best_chain, self.best_top
        model = identify(self.actuator, self.chain, cfg.drive, cfg.identification.k_source)
        if cfg.control.fail_safe:
            try:
                check_identification(self.chain, model, top)
            except FaultDetected as err:
                if not exp.oscillates:
                    raise
                raise FaultDetected(err.check, (
                    f"{err.detail} (travel_limit = {cfg.identification.travel_limit:g} rad: experiment 2 "
                    f"oscillated about the start at {exp.amplitude_factor:.2g} of its free amplitude, "
                    "its Coulomb friction flipping on the lines; a larger travel_limit, or 0, "
                    "lets it drift)")) from err
        out = self.out
        out.k_hat_ci, out.B_hat_ci = self.chain.k_ci, self.chain.B_ci
        out.k_hat_paper = self.chain.k_hat_paper
        self.exp = None
        if cfg.mode == MODE_IDENTIFY:
            self.model = model
            self._show_model(model)
            self._set_phase(P_IDENTIFIED)
        else:
            self._enter_control(model)

    def fault(self, check: str, detail: str) -> None:
        """Stop: phase 9, ``out.fault``, the reaction (``fault_reaction``: hold or
        release); says which check failed and what the reaction does."""
        if self.cfg.control.fault_reaction == REACTION_HOLD:
            self.reaction = self._fault_hold()
            what = (f"it holds the motor at its angle {self.reaction.theta0:.6g} rad, "
                    f"{-self.reaction.tau_static:+.4g} N m fed forward (fault_reaction 1)")
        else:
            what = "i_ref = 0 from now on (fault_reaction 0)"
        self.messages.append(f"fault at t = {self.t_now:.3f} s: {check}: {detail}; "
                             f"the controller has stopped itself: {what}")
        self.exp = self.observers = self.law = self.monitor = None
        self.out.fault = True
        self._set_phase(P_FAULT)

    def _fault_hold(self) -> FaultHold:
        """The hold of the motor where it is now, on what the controller knows: the
        static torque the loop held in control (the command's mean over the monitor's
        window: on a chain that swings, the observer's disturbance estimates at one
        instant are off by several times it) or, before control, the identified load
        torque; the torque constant of the model, else of experiment 1 and the data
        sheet."""
        cfg, model, act = self.cfg, self.model, self.actuator
        k_t = model.k_t if model else (act.k_t if act else cfg.drive.k_t_nom)
        if self.monitor is not None and self.monitor.k > 0:
            tau_static = -k_t * self.monitor.u_mean
        else:
            tau_static = model.tau_load if model else (act.tau_load if act else 0.0)
        bw = model.current_bandwidth if model else (act.current_bandwidth if act else 0.0)
        # during the experiments, the loop they last ran (slowed where one oscillated)
        slow = (self.exp1_slowdown if self.phase == P_EXP1 else
                self.loop_slowdown if self.phase == P_EXP2 else 1.0)
        return FaultHold(cfg.drive, k_t, self.t_now, self.measure.angle.value,
                         tau_static, cfg.control.fault_hold_time,
                         MonitorConfig().scaled(self.scales).t_limit, bw, slow)

    def _step_fault(self, s: Sample) -> float:
        if self.reaction is None:
            return 0.0
        u, msg = self.reaction.step(s.t, s.theta_m, s.omega_m)
        if msg is not None:
            self.messages.append(msg)
        return u

    # ------------------------------------------------------------------ per step
    def step(self, i_a: float, omega_m: float) -> ControllerOutputs:
        """One sample with the measurements at ``t_k = k h``; returns the outputs.
        A non-finite input raises :class:`~flexdrive_common.errors.InputError` and
        changes nothing."""
        s = self.measure.step(i_a, omega_m)
        self.t_now = s.t
        out = self.out
        out.theta_hat_m = s.theta_m
        handler = self._handlers.get(self.phase)
        try:
            u = handler(s) if handler is not None else 0.0
        except FaultDetected as err:
            self.fault(err.check, err.detail)
            u = self._step_fault(s)
        except (FlexDriveError, np.linalg.LinAlgError, ValueError) as err:
            # an identification outside physical sense, or a model no law can be
            # designed for (the Riccati equations have no solution)
            self.fault("identification" if self.phase in (P_EXP1, P_EXP2) else "control design",
                       str(err))
            u = self._step_fault(s)
        if self.phase in (P_IDENTIFIED, P_FAULT):
            out.theta_hat = [s.theta_m] * self.cfg.n
        out.i_ref = float(u)
        self.u_last = float(u)
        return out

    def _step_actuator(self, s: Sample) -> float:
        exp = self.exp
        assert isinstance(exp, ActuatorExperiment)
        u = exp.step(s)
        self.out.theta_hat = [s.theta_m] * self.cfg.n
        if exp.oscillating:
            self._stop_oscillating_run(1, exp, s.theta_m)
            return 0.0
        if exp.done:
            if self._actuator_again(exp, s.theta_m):
                return u
            act = fit_actuator(exp.records(), exp.plateaus, exp.J_total)
            out = self.out
            out.k_t_hat = act.k_t
            out.tau_coulomb_hat, out.b_visc_hat = act.tau_coulomb, act.b_visc
            out.tau_load_hat = act.tau_load
            out.current_bandwidth_hat, out.current_noise_hat = act.current_bandwidth, act.current_noise
            # experiment 2's loop starts as experiment 1's ended (slowed only where a
            # saturated run did not fit)
            self.loop_slowdown = self.exp1_slowdown
            self._start_chain_experiment(act, s.theta_m)
            self._set_phase(P_EXP2)
        return u

    def _step_chain(self, s: Sample) -> float:
        exp = self.exp
        assert isinstance(exp, ChainExperiment)
        u = exp.step(s)
        if exp.oscillating:
            self._stop_oscillating_run(2, exp, s.theta_m)
            return 0.0
        out = self.out
        out.theta_hat_rigid = exp.theta_hat_rigid
        out.tau_ref_hat = s.tau_ref_hat
        out.theta_hat = [exp.theta_hat_rigid] * self.cfg.n
        if exp.done:
            self._finish_identification()
        return u

    def _step_control(self, s: Sample) -> float:
        out, obs = self.out, self.observers
        est = obs.step(s, self.u_last, self.tau_known)
        out.tau_ref_hat = s.tau_ref_hat
        out.theta_hat_kalman = obs.kalman_est.theta_list[1:]
        out.theta_hat_recursive = (obs.recursive_est.theta_list[1:] if obs.run_recursive
                                   else [math.nan] * self.cfg.n)  # not run: observers = 0
        out.tau_ext_hat = self._tau_ext_reading(obs.kalman_est.tau_ext)
        out.theta_hat = est.theta_list[1:]
        if self.law is None:
            masses = self.model.masses.tolist()
            # the mean angle, correctly rounded (a BLAS dot product is not the same on every CPU)
            rigid = math.fsum(J * th for J, th in zip(masses, est.theta_list)) / math.fsum(masses)
            self.start = ControlStart(self.t_phase, s.t, self.theta_hold, rigid)
            self.law = self._make_law(self.start)
            out.kp_used, out.ki_used, out.kd_used = self.law.gains
        u = self.law.step(s.t, est, s)
        events = getattr(self.law, "events", None)
        if events:
            self.notes.extend(f"t = {s.t:.3f} s: {e}" for e in events)
            events.clear()
        self.tau_known = self.law.known_torque()
        out.theta_ref_traj = self.law.theta_ref_now
        if self.monitor is not None:
            self.monitor.step(s.t, u, s.theta_m, self.law.theta_ref_now, self.law.t_rest,
                              obs.kalman.innovation)
        return u

    def _tau_ext_reading(self, tau_ext: float) -> float:
        """The ``tau_ext_hat`` output (N m): the observer's estimate, or, while the
        dither at rest runs, its mean over the dither's last period
        (:class:`~sensorless.dither.PeriodMean`: the dither leaves a ripple on it)."""
        dither = getattr(self.law, "dither", None)
        if dither is None or not getattr(self.law, "dithering", False):
            self.ext_mean = None
            return tau_ext
        if self.ext_mean is None:
            self.ext_mean = PeriodMean(dither.period)
        return self.ext_mean.add(tau_ext)

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue bit for bit (JSON-able): ``{block: state}``."""
        return {
            "out": asdict(self.out), "f_init": self.f_init, "band_runs": self.band_runs,
            "k_est": self.k_est, "loop_slowdown": self.loop_slowdown,
            "exp1_runs": self.exp1_runs, "exp1_slowdown": self.exp1_slowdown,
            "exp1_time": self.exp1_time,
            "periods_factor": self.periods_factor, "best_top": self.best_top,
            "best_chain": self.best_chain.to_dict() if self.best_chain else None,
            "t_now": self.t_now, "t_phase": self.t_phase, "theta_hold": self.theta_hold,
            "u_last": self.u_last, "tau_known": self.tau_known,
            "measure": self.measure.get_state(),
            "actuator": self.actuator.to_dict() if self.actuator else None,
            "chain": self.chain.to_dict() if self.chain else None,
            "model": self.model.to_dict() if self.model else None,
            "start": asdict(self.start) if self.start else None,
            "exp": self.exp.get_state() if self.exp else None,
            "observers": self.observers.get_state() if self.observers else None,
            "law": self.law.get_state() if self.law else None,
            "monitor": self.monitor.get_state() if self.monitor else None,
            "ext_mean": self.ext_mean.get_state() if self.ext_mean else None,
            "reaction": self.reaction.get_state() if self.reaction else None,
        }

    def set_state(self, st: dict[str, Any]) -> None:
        """Restore :meth:`get_state`'s dict: the blocks follow from the phase and the
        results it holds (no rebuilding order), then each block takes its own state."""
        cfg = self.cfg
        self.out = ControllerOutputs(**st["out"])
        self.actuator = ActuatorEstimate.from_dict(st["actuator"]) if st["actuator"] else None
        self.chain = ChainEstimate.from_dict(st["chain"]) if st["chain"] else None
        self.model = IdentifiedModel.from_dict(st["model"]) if st["model"] else None
        self.measure = Measurement(cfg.measurement.g_dist, self.h)
        self.exp = self.observers = self.law = self.start = self.monitor = None
        self.f_init, self.band_runs, self.k_est = st["f_init"], int(st["band_runs"]), st["k_est"]
        self.loop_slowdown = float(st["loop_slowdown"])
        self.exp1_runs, self.exp1_slowdown = int(st["exp1_runs"]), float(st["exp1_slowdown"])
        self.exp1_time = float(st["exp1_time"])
        self.periods_factor = int(st["periods_factor"])
        self.best_chain = ChainEstimate.from_dict(st["best_chain"]) if st["best_chain"] else None
        self.best_top = float(st["best_top"])
        if self.phase == P_EXP1:
            self._start_actuator_experiment(0.0)  # its state holds theta_m0
        elif self.phase == P_EXP2:
            self._start_chain_experiment(self.actuator, 0.0)
        elif self.phase in (P_CONTROL, P_FORCING):
            self._build_observers(self.model, float(st["theta_hold"]), restoring=True)
            if st["start"] is not None:
                self.start = ControlStart(**st["start"])
                self.law = self._make_law(self.start)
        if st["monitor"] is None:
            self.monitor = None
        for block, key in ((self.exp, "exp"), (self.observers, "observers"), (self.law, "law"),
                           (self.monitor, "monitor")):
            if block is not None:
                block.set_state(st[key])
        self.measure.set_state(st["measure"])
        self.t_now, self.t_phase = float(st["t_now"]), float(st["t_phase"])
        self.theta_hold = float(st["theta_hold"])
        self.u_last, self.tau_known = float(st["u_last"]), float(st["tau_known"])
        self.ext_mean = None
        if st.get("ext_mean") is not None:
            self.ext_mean = PeriodMean(len(st["ext_mean"]["buf"]))
            self.ext_mean.set_state(st["ext_mean"])
        self.reaction = (FaultHold.from_state(cfg.drive, st["reaction"])
                         if st.get("reaction") is not None else None)
        self.messages = []
        self.notes = []
