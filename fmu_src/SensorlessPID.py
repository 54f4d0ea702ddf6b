"""FMI 2.0 co-simulation facade of the sensorless estimation-based controller.

Everything runs in the plain-Python package :mod:`sensorless` (no FMI); this class maps
the contract's variables (``docs/interface.md``) onto it: the parameters onto
:class:`sensorless.config.ControllerConfig` (validated at initialisation), the inputs
onto :meth:`SensorlessController.step`, its outputs and its log messages back.
``n_loads`` is a build option (``flexdrive build --controller-n N``).
"""
from typing import Any

from pythonfmu import Boolean, DefaultExperiment, Fmi2Causality, Fmi2Variability
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from flexdrive_common.errors import FlexDriveError, ParameterError
from flexdrive_common.fmu_facade import FacadeBase
from sensorless.config import NOMINAL_J, ControllerConfig
from sensorless.supervisor import PHASES, SensorlessController

_P, _IN, _OUT = Fmi2Causality.parameter, Fmi2Causality.input, Fmi2Causality.output

#: What starts a note in the log (status OK: what the experiments need, a band moved).
NOTE = "note: "

#: Real parameters: (name, unit, description).
_REALS = (
    ("J_m_nom", "kg.m2", "nominal rotor inertia (data sheet; Table 1: 209 g cm^2)"),
    ("k_t_nom", "N.m/A", "nominal torque constant (data sheet; Table 1: 40.6 mN m/A)"),
    ("g_dist", "rad/s", "disturbance-observer cut-off (Table 1: 100 rad/s)"),
    ("g_lpf", "rad/s", "velocity-filter cut-off (Table 1: 100 rad/s); Eq. 22's derivative filter"),
    ("f_init", "rad/s", "fundamental of the identification excitation (Table 1: 1 rad/s); -1 "
                        "(default): placed by the chain, experiment 2 running again on the "
                        "third-octave band whose top line sits at 0.3 of the identified first "
                        "mode (1 rad/s on the paper's rig)"),
    ("travel_limit", "rad", "the farthest the motor's reference may turn from its start in the "
                            "experiments; 0 (default): it turns freely; within a limit both "
                            "oscillate about the start (the motor passes it by its loop's lag, "
                            "up to 4 %); a limit they cannot fit is refused at instantiation, "
                            "naming the travel needed (the log names what each needs)"),
    ("k_hat_start", "N.m/rad", "joint stiffness to control with in mode 2"),
    ("B_hat_start", "N.m.s/rad", "joint damping to control with in mode 2"),
    ("tau_coulomb_start", "N.m", "motor Coulomb friction to control with in mode 2"),
    ("b_visc_start", "N.m.s/rad", "motor viscous friction to control with in mode 2"),
    ("current_bandwidth_start", "rad/s", "current-loop bandwidth to control with in mode 2 "
                                         "(current_bandwidth_hat of an earlier run); 0 ideal"),
    ("theta_ref", "rad", "set-point of the controlled load, relative to the start"),
    ("kp", "A/rad", "PID proportional gain on the estimated error theta_ref - theta_hat[i] "
                    "(Eq. 22); kp = ki = kd = 0 in law 0: the product's own tuning"),
    ("ki", "A/(rad.s)", "PID integral gain on the estimated error (Eq. 22)"),
    ("kd", "A.s/rad", "PID derivative gain on the estimated error (Eq. 22)"),
    ("i_max", "A", "current limit of the command"),
    ("sample_time", "s", "sample time every block is designed for; the step must equal it"),
    ("trajectory_time", "s", "duration of the smooth move to theta_ref, or of the sine "
                             "trajectory's fade-in"),
    ("trajectory_freq", "rad/s", "angular frequency of the sine trajectory (trajectory = 2)"),
    ("forcing_amplitude", "A", "> 0: replace control by the Fig. 7 estimation test, a multi-sine "
                               "current through the resonances of this peak amplitude"),
    ("dither", None, "law 0, once at rest (dither_trigger): the motor's amplitude (encoder "
                    "counts) of a sinusoidal dither the feedback does not see, so the motor "
                    "slides instead of sticking and slipping; 0 off (and off with an ideal "
                    "encoder); -1 (default): 2 counts below 1415 counts/rev, 1.5 from there to "
                    "2000, 2 at 4000, 1.5 from 8000 on, linear between; against a high "
                    "friction raised until its torque is 3x the identified Coulomb "
                    "friction (at least 2 counts); at most 0.8 i_max. A dither that makes "
                    "the command clip at the current limit in two periods in a row is "
                    "halved, below half a count stopped (each step in the log)"),
    ("dither_freq", "Hz", "the dither's frequency, above twice the chain's highest mode; the "
                          "period is rounded to whole samples; -1 (default): 3.5 times the "
                          "identified highest mode (50 Hz on the paper's rig), at most a "
                          "quarter of the sample rate, none where that is not above twice "
                          "the highest mode"),
    ("dither_trigger", None, "the dither starts once the motor, 1 s after arriving, spans more "
                             "than this many counts in three of the last six 0.25 s windows (it "
                             "hunts); 0: from the moment of rest; -1 (default): from rest "
                             "from 1415 to 5656 and from 11314 counts/rev on, 1.5 elsewhere"),
    ("integral_hold", "s", "law 0: the integrator holds its value from this long after arriving "
                           "(the integral and the motor's friction make a stick-slip limit "
                           "cycle at rest), and integrates again for 3 s when the torque the "
                           "observer holds moves by 0.3 mN m (both on the paper's rig); 0: it "
                           "always integrates; -1 (default): 2 s on the rig, in the time of "
                           "the identified first mode elsewhere"),
    ("fault_hold_time", "s", "fault_reaction 1: the hold of the motor after a fault releases "
                             "(i_ref 0) this long after the fault; 0 (default): never"),
    ("tau_load_start", "N.m", "static load-side torque to control with in mode 2 (tau_load_hat "
                              "of an earlier run; positive in +theta, like tau_ext)"),
)
#: Integer parameters: (name, description).
_INTEGERS = (
    ("mode", "0: experiments, identification, then control; 1: experiments and "
             "identification only; 2: control only with k_hat_start, B_hat_start"),
    ("controlled_mass", "which load's estimate is fed back: 1..n"),
    ("observer", "which estimate feeds the controller: 0 Kalman observer, 1 the paper's "
                 "recursive chain (Eq. 16-20)"),
    ("observers", "which observers run: 0 only the one fed back (theta_hat_recursive[i] NaN "
                  "when that is the Kalman observer; faster), 1 both (default)"),
    ("model_current", "what drives the Kalman observer's model: 0 the controller's own command, "
                      "1 the measured current i_a (default: the identified current loop's "
                      "response to the commands, corrected by i_a's slow deviation from it, so "
                      "the loop's lag and the limit are in and the sensor's noise is not)"),
    ("control_law", "0: the product's law (PID on the estimate, active damping of every mode, "
                    "feed-forward); 1: Eq. 22 exactly as printed"),
    ("k_source", "stiffness used: 0 the impedance fit; 1 Eq. 15 corrected for n loads; "
                 "2 Eq. 15 as printed"),
    ("encoder_cpr", "the drive's encoder resolution (counts/rev, data sheet); 0 = ideal"),
    ("trajectory", "reference of the controlled load: 0 a move to theta_ref (law 0 smooth, law 1 "
                   "a step); 1 multi-segment trajectory (Fig. 10a); 2 sine of amplitude "
                   "theta_ref (Fig. 10b)"),
    ("excitation", "experiment 2's input: 0 the paper's sine at f_init, 1 a multi-sine on "
                   "multiples of f_init below the first resonance"),
    ("fail_safe", "1: the controller checks that its model fits the plant and stops itself "
                  "(fault, fault_reaction) where it does not; 0: never (to measure a law as it "
                  "is)"),
    ("fault_reaction", "on a fault: 1 (default) a hold of the motor, from the next step, at "
                       "its angle at the fault (a collocated loop on the motor's count, the "
                       "static torque fed forward), released after fault_hold_time or when "
                       "the command sits 0.5 s at its limit; 0 release (i_ref 0 at once)"),
)
#: Real outputs beyond the per-load arrays: (name, unit, description).
_OUTPUTS = (
    ("i_ref", "A", "current command"),
    ("theta_hat_m", "rad", "estimated motor angle (exact count angle)"),
    ("theta_hat_rigid", "rad", "rigid-motion estimate of the loads (Eq. 10), during experiment 2"),
    ("tau_ref_hat", "N.m", "estimated reflected torque (Eq. 8)"),
    ("tau_ext_hat", "N.m", "estimated external torque on the last load (while the dither at rest "
                           "runs, its mean over the dither's period: the dither ripples it)"),
    ("k_hat", "N.m/rad", "identified joint stiffness (the one used: see k_source)"),
    ("B_hat", "N.m.s/rad", "identified joint damping (the fit's estimate, clipped at 0)"),
    ("B_design", "N.m.s/rad", "joint damping the observers and the law are designed for: the "
                              "lower end of B_hat's 95 % interval (never more damping than sure)"),
    ("tau_load_hat", "N.m", "identified constant torque on the load side (experiment 1; positive "
                            "in +theta, like tau_ext)"),
    ("k_hat_ci", "N.m/rad", "half-width of the 95 % confidence interval of the impedance fit's k"),
    ("B_hat_ci", "N.m.s/rad", "half-width of the 95 % confidence interval of B_hat"),
    ("k_hat_paper", "N.m/rad", "stiffness by the paper's regression (Eq. 15), corrected for n loads"),
    ("k_t_hat", "N.m/A", "identified torque constant"),
    ("tau_coulomb_hat", "N.m", "identified Coulomb friction"),
    ("current_bandwidth_hat", "rad/s", "identified current-loop bandwidth (experiment 1); 0 ideal "
                                       "(faster than the fit resolves)"),
    ("current_noise_hat", "A", "identified current-sensor noise (standard deviation, experiment 1)"),
    ("b_visc_hat", "N.m.s/rad", "identified viscous friction"),
    ("theta_ref_traj", "rad", "the controlled load's reference now (step, move or trajectory)"),
    ("kp_used", "A/rad", "proportional gain in use on the controlled load's estimated error"),
    ("ki_used", "A/(rad.s)", "integral gain in use"),
    ("kd_used", "A.s/rad", "derivative gain in use"),
)
_PER_LOAD = (
    ("theta_hat", "estimated angle of load {i} (the selected observer's)"),
    ("theta_hat_kalman", "Kalman observer's estimate of load {i}"),
    ("theta_hat_recursive", "recursive chain's (Eq. 16-20) estimate of load {i}"),
)


class SensorlessPID(FacadeBase):
    """Sensorless wave-based estimator chain and estimation-based PID (only i_a, omega_m in)."""

    author = "flexdrive-sensorless"
    description = ("Sensorless estimation-based PID for a flexible drive: disturbance observer, "
                   "off-line identification, flexible-motion observers, vibration-damped control. "
                   "phase: " + "; ".join(f"{k} {v}" for k, v in PHASES.items()))
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=60.0, step_size=1e-3)

    def __init__(self, n_loads: int = 3, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        n = int(n_loads)
        self.n = n
        self.par: dict[str, Any] = ControllerConfig().parameters()
        self.par["J"] = [NOMINAL_J[min(i, len(NOMINAL_J) - 1)] for i in range(n)]
        self.par["controlled_mass"] = min(self.par["controlled_mass"], n)
        self.i_a = 0.0
        self.omega_m = 0.0
        self.ctrl: SensorlessController | None = None

        for name, unit, text in _REALS:
            self.add_real(name, _P, text, unit, lambda name=name: self.par[name],
                          lambda v, name=name: self.par.__setitem__(name, float(v)))
        for i in range(n):
            self.add_real(f"J[{i + 1}]", _P, f"known inertia of load {i + 1}", "kg.m2",
                          lambda i=i: self.par["J"][i],
                          lambda v, i=i: self.par["J"].__setitem__(i, float(v)))
        for name, text in _INTEGERS:
            self.add_integer(name, _P, text, lambda name=name: self.par[name],
                             lambda v, name=name: self.par.__setitem__(name, int(v)))
        self.add_real("i_a", _IN, "measured motor current", "A",
                      lambda: self.i_a, lambda v: setattr(self, "i_a", float(v)))
        self.add_real("omega_m", _IN, "measured motor velocity (encoder count difference over the "
                      "step)", "rad/s", lambda: self.omega_m, lambda v: setattr(self, "omega_m", float(v)))
        for name, unit, text in _OUTPUTS:
            self.add_real(name, _OUT, text, unit, lambda name=name: self._out(name))
        for name, text in _PER_LOAD:
            for i in range(n):
                self.add_real(f"{name}[{i + 1}]", _OUT, text.format(i=i + 1), "rad",
                              lambda name=name, i=i: self._out(name, i))
        self.add_integer("phase", _OUT, "what the FMU is doing now: " +
                         "; ".join(f"{k} {v}" for k, v in PHASES.items()),
                         lambda: self.ctrl.out.phase if self.ctrl else 0)
        self.register_variable(Boolean(
            "fault", causality=_OUT, variability=Fmi2Variability.discrete, initial=Fmi2Initial.exact,
            description="true once the controller has stopped itself because its model does not "
                        "fit the plant (then the motor is held at its angle, or released with "
                        "fault_reaction 0; the log names the check and the reaction)",
            getter=lambda: bool(self.ctrl.out.fault) if self.ctrl else False))

    def _out(self, name: str, i: int | None = None) -> float:
        if self.ctrl is None:
            return 0.0
        v = getattr(self.ctrl.out, name)
        return float(v if i is None else v[i])

    def config(self) -> ControllerConfig:
        """The parameters as the controller's configuration."""
        return ControllerConfig.from_parameters(self.par)

    def exit_initialization_mode(self) -> None:
        try:
            self.ctrl = SensorlessController(self.config())
        except FlexDriveError as err:
            self.fail(err, "initialisation")
        self._log_notes()

    def _log_notes(self) -> None:
        """The controller's notes (what the experiments need, ...) at status OK."""
        for msg in self.ctrl.notes:
            self.log(f"{self.instance_name}: {NOTE}{msg}", Fmi2Status.ok)
        self.ctrl.notes.clear()

    def do_step(self, current_time: float, step_size: float) -> bool:
        h = self.par["sample_time"]
        if abs(step_size - h) > 1e-9 * h:
            # A host must not take this for a normal end (fmpy does with fmi2Discard):
            # PythonFMU 0.7 has no fmi2Error, so the step ends the simulation (fmi2Fatal).
            self.fail(ParameterError(
                "step_size", step_size, f"the communication step at t = {current_time!r} s is "
                f"{step_size!r} s; the controller runs only at its sample_time = {h!r} s (set "
                "the host's step size, e.g. fmpy's output_interval, to it)"),
                f"do_step at t = {current_time!r}")
        try:
            self.ctrl.step(self.i_a, self.omega_m)
        except FlexDriveError as err:
            return self.refuse(err, f"do_step at t = {current_time!r}")
        finally:
            for msg in self.ctrl.messages:
                self.log(f"{self.instance_name}: {msg}", Fmi2Status.warning)
            self.ctrl.messages.clear()
            self._log_notes()
        return True

    def _get_fmu_state(self) -> dict[str, Any]:
        return {"par": {**self.par, "J": list(self.par["J"])}, "i_a": self.i_a,
                "omega_m": self.omega_m, "ctrl": self.ctrl.get_state() if self.ctrl else None}

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        self.par = {**state["par"], "J": list(state["par"]["J"])}
        self.i_a, self.omega_m = state["i_a"], state["omega_m"]
        if state["ctrl"] is None:  # taken before initialisation
            self.ctrl = None
        else:
            if self.ctrl is None or self.ctrl.cfg != self.config():
                self.ctrl = SensorlessController(self.config())
            self.ctrl.set_state(state["ctrl"])
