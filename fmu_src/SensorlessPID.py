"""FMI 2.0 co-simulation facade of the sensorless estimation-based controller.

Everything runs in :mod:`fmu_src.sensorless_supervisor` (plain Python, no FMI); this
class maps the contract's variables (``../shared/INTERFACE.md``) onto it, validates the
parameters at initialisation and refuses non-finite inputs.  ``n_loads`` is a build
option (``flexdrive build --controller-n N``).
"""
from dataclasses import fields
from typing import Any

from pythonfmu import DefaultExperiment, Fmi2Causality

from flexdrive_common.errors import FlexDriveError, ParameterError
from flexdrive_common.fmu_facade import FacadeBase
from fmu_src.sensorless_config import NOMINAL_J, ControllerConfig
from fmu_src.sensorless_supervisor import PHASES, SensorlessController

_P, _IN, _OUT = Fmi2Causality.parameter, Fmi2Causality.input, Fmi2Causality.output

#: Parameters: (name, unit, description).  Integers have unit None.
_REALS = (
    ("J_m_nom", "kg.m2", "nominal rotor inertia (data sheet; Table 1: 209 g cm^2)"),
    ("k_t_nom", "N.m/A", "nominal torque constant (data sheet; Table 1: 40.6 mN m/A)"),
    ("g_dist", "rad/s", "disturbance-observer cut-off (Table 1: 100 rad/s)"),
    ("g_lpf", "rad/s", "velocity-filter cut-off (Table 1: 100 rad/s)"),
    ("f_init", "rad/s", "fundamental of the identification excitation (Table 1: 1 rad/s)"),
    ("k_hat_start", "N.m/rad", "joint stiffness to control with in mode 2"),
    ("B_hat_start", "N.m.s/rad", "joint damping to control with in mode 2"),
    ("tau_coulomb_start", "N.m", "motor Coulomb friction to control with in mode 2"),
    ("b_visc_start", "N.m.s/rad", "motor viscous friction to control with in mode 2"),
    ("theta_ref", "rad", "set-point of the controlled load, relative to the start"),
    ("kp", None, "outer-loop proportional gain (scales the designed gain; 1 = as designed)"),
    ("ki", None, "outer-loop integral gain (scales the designed gain; 0 = no integral action)"),
    ("kd", None, "outer-loop derivative/damping gain (scales the designed gain)"),
    ("i_max", "A", "current limit of the command"),
    ("sample_time", "s", "sample time the observers are designed for; must equal the step"),
    ("trajectory_time", "s", "duration of the smooth move to theta_ref (0 = a step), or of "
                             "the sine trajectory's fade-in"),
    ("trajectory_freq", "rad/s", "angular frequency of the sine trajectory (trajectory = 2)"),
    ("forcing_amplitude", "A", "> 0: replace control by the Fig. 7 estimation test, a multi-sine "
                               "current through the resonances of this peak amplitude"),
)
_INTEGERS = (
    ("mode", "0: experiments, identification, then control; 1: experiments and "
             "identification only; 2: control only with k_hat_start, B_hat_start"),
    ("controlled_mass", "which load's estimate is fed back: 1..n"),
    ("observer", "which estimate feeds the controller: 0 Kalman observer, 1 the paper's "
                 "recursive chain (Eq. 16-20)"),
    ("encoder_cpr", "the drive's encoder resolution (counts/rev, data sheet); 0 = ideal"),
    ("trajectory", "reference of the controlled load: 0 smooth move to theta_ref; 1 multi-"
                   "segment trajectory (Fig. 10a); 2 sine of amplitude theta_ref (Fig. 10b)"),
    ("excitation", "experiment 2's input: 0 the paper's sine at f_init, 1 a multi-sine on "
                   "multiples of f_init below the first resonance"),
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
        d = ControllerConfig()
        self.par: dict[str, Any] = {f.name: getattr(d, f.name) for f in fields(d) if f.name != "J"}
        self.J = [NOMINAL_J[i] if i < len(NOMINAL_J) else NOMINAL_J[-1] for i in range(n)]
        if self.par["controlled_mass"] > n:
            self.par["controlled_mass"] = n
        self.i_a = 0.0
        self.omega_m = 0.0
        self.ctrl: SensorlessController | None = None

        for name, unit, text in _REALS:
            self.add_real(name, _P, text, unit, lambda name=name: self.par[name],
                          lambda v, name=name: self.par.__setitem__(name, float(v)))
        for i in range(n):
            self.add_real(f"J[{i + 1}]", _P, f"known inertia of load {i + 1}", "kg.m2",
                          lambda i=i: self.J[i], lambda v, i=i: self.J.__setitem__(i, float(v)))
        for name, text in _INTEGERS:
            self.add_integer(name, _P, text, lambda name=name: self.par[name],
                             lambda v, name=name: self.par.__setitem__(name, int(v)))

        self.add_real("i_a", _IN, "measured motor current", "A",
                      lambda: self.i_a, lambda v: setattr(self, "i_a", float(v)))
        self.add_real("omega_m", _IN, "measured motor velocity (encoder count difference over the "
                      "step)", "rad/s", lambda: self.omega_m, lambda v: setattr(self, "omega_m", float(v)))

        def out(name: str, unit: str | None, text: str, get: Any) -> None:
            self.add_real(name, _OUT, text, unit,
                          lambda: float(get(self.ctrl.out)) if self.ctrl else 0.0)

        out("i_ref", "A", "current command", lambda o: o.i_ref)
        out("theta_hat_m", "rad", "estimated motor angle (exact count angle)", lambda o: o.theta_hat_m)
        for i in range(n):
            out(f"theta_hat[{i + 1}]", "rad", f"estimated angle of load {i + 1} (the selected "
                "observer's)", lambda o, i=i: o.theta_hat[i])
        for i in range(n):
            out(f"theta_hat_kalman[{i + 1}]", "rad", f"Kalman observer's estimate of load {i + 1}",
                lambda o, i=i: o.theta_hat_kalman[i])
        for i in range(n):
            out(f"theta_hat_recursive[{i + 1}]", "rad", f"recursive chain's (Eq. 16-20) estimate "
                f"of load {i + 1}", lambda o, i=i: o.theta_hat_recursive[i])
        out("theta_hat_rigid", "rad", "rigid-motion estimate of the loads (Eq. 10), during "
            "experiment 2", lambda o: o.theta_hat_rigid)
        out("tau_ref_hat", "N.m", "estimated reflected torque (Eq. 8)", lambda o: o.tau_ref_hat)
        out("tau_ext_hat", "N.m", "estimated external torque on the last load", lambda o: o.tau_ext_hat)
        out("k_hat", "N.m/rad", "identified joint stiffness", lambda o: o.k_hat)
        out("B_hat", "N.m.s/rad", "identified joint damping", lambda o: o.B_hat)
        out("k_hat_ci", "N.m/rad", "half-width of the 95 % confidence interval of k_hat",
            lambda o: o.k_hat_ci)
        out("B_hat_ci", "N.m.s/rad", "half-width of the 95 % confidence interval of B_hat",
            lambda o: o.B_hat_ci)
        out("k_hat_paper", "N.m/rad", "stiffness by the paper's regression (Eq. 15), corrected "
            "for n loads", lambda o: o.k_hat_paper)
        out("k_t_hat", "N.m/A", "identified torque constant", lambda o: o.k_t_hat)
        out("tau_coulomb_hat", "N.m", "identified Coulomb friction", lambda o: o.tau_coulomb_hat)
        out("b_visc_hat", "N.m.s/rad", "identified viscous friction", lambda o: o.b_visc_hat)
        out("theta_ref_traj", "rad", "the controlled load's reference now (smooth trajectory)",
            lambda o: o.theta_ref_traj)
        self.add_integer("phase", _OUT, "what the FMU is doing now: " +
                         "; ".join(f"{k} {v}" for k, v in PHASES.items()),
                         lambda: self.ctrl.out.phase if self.ctrl else 0)

    def config(self) -> ControllerConfig:
        """The parameters as the controller's configuration dataclass."""
        return ControllerConfig(J=tuple(self.J), **self.par)

    def exit_initialization_mode(self) -> None:
        try:
            self.ctrl = SensorlessController(self.config())
        except FlexDriveError as err:
            self.fail(err, "initialisation")

    def do_step(self, current_time: float, step_size: float) -> bool:
        h = self.par["sample_time"]
        if abs(step_size - h) > 1e-9 * h:
            return self.refuse(ParameterError(
                "step_size", step_size, f"must equal sample_time = {h!r} s, the sample time "
                "the observers were designed for"), f"do_step at t = {current_time!r}")
        try:
            self.ctrl.step(self.i_a, self.omega_m)
        except FlexDriveError as err:
            return self.refuse(err, f"do_step at t = {current_time!r}")
        return True

    def _get_fmu_state(self) -> dict[str, Any]:
        return {"par": dict(self.par), "J": list(self.J), "i_a": self.i_a,
                "omega_m": self.omega_m,
                "ctrl": self.ctrl.get_state() if self.ctrl else None}

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        self.par = dict(state["par"])
        self.J = list(state["J"])
        self.i_a, self.omega_m = state["i_a"], state["omega_m"]
        if state["ctrl"] is None:  # taken before initialisation
            self.ctrl = None
        else:
            if self.ctrl is None or self.ctrl.cfg != self.config():
                self.ctrl = SensorlessController(self.config())
            self.ctrl.set_state(state["ctrl"])
