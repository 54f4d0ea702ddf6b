"""FMI 2.0 co-simulation facade of the flexible drive (built with PythonFMU).

All physics lives in :mod:`plant_models.flexible_drive_model`; this class maps the
contract's variables (``docs/interface.md``) onto it.  ``n_loads`` is a build
option (``flexdrive build --plant-n N``).

No ``from __future__ import annotations`` here: for a build option PythonFMU 0.7
rewrites this script with ``from typing import Optional`` as its first line, and a
``__future__`` import after it is a SyntaxError (``plant_spec(5)`` failed to build).
"""

from dataclasses import fields
from typing import Any

from pythonfmu import DefaultExperiment, Fmi2Causality

from flexdrive_common.errors import FlexDriveError
from flexdrive_common.fmu_facade import FacadeBase
from plant_models.flexible_drive_model import (DEFAULT_J, LOAD_PARAMETERS, DriveParameters,
                                               FlexibleDriveModel, PlantOutputs)

_P, _IN, _OUT = Fmi2Causality.parameter, Fmi2Causality.input, Fmi2Causality.output


class FlexibleDrive(FacadeBase):
    """DC motor driving a chain of lumped inertias through spring/damper joints."""

    author = "flexdrive-sensorless"
    description = ("Flexible multi-inertia drive: DC motor, n load inertias on identical "
                   "spring/damper joints, current loop, sensor noise, encoder, friction")
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=10.0, step_size=1e-3)

    def __init__(self, n_loads: int = 3, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        n = int(n_loads)
        self.n = n
        d = DriveParameters()
        self.par: dict[str, Any] = {f.name: getattr(d, f.name) for f in fields(d)
                                    if f.name not in ("J", "friction_substeps", *LOAD_PARAMETERS)}
        self.J = [DEFAULT_J[i] if i < len(DEFAULT_J) else DEFAULT_J[-1] for i in range(n)]
        #: per-load parameters, name -> one value per load
        self.loads: dict[str, list[float]] = {name: [0.0] * n for name in LOAD_PARAMETERS}
        self.i_ref = 0.0
        self.tau_ext = 0.0
        self.model: FlexibleDriveModel | None = None
        #: the outputs the getters read: zeros until initialised, then the model's
        self._zeros = PlantOutputs(0.0, 0.0, 0.0, 0.0, (0.0,) * n, (0.0,) * n, 0.0, 0.0, 0)
        self.out = self._zeros

        def par_real(name: str, unit: str, text: str) -> None:
            self.add_real(name, _P, text, unit, lambda: self.par[name],
                          lambda v: self.par.__setitem__(name, float(v)))

        par_real("J_m", "kg.m2", "true rotor inertia (Table 1: 209 g cm^2)")
        for i in range(n):
            self.add_real(f"J[{i + 1}]", _P, f"true inertia of load {i + 1}", "kg.m2",
                          lambda i=i: self.J[i], lambda v, i=i: self.J.__setitem__(i, float(v)))
        par_real("k", "N.m/rad", "true joint stiffness (1.627 kN/m at a 10 mm lever arm)")
        par_real("B", "N.m.s/rad", "true joint damping (0.0882 N s/m at a 10 mm lever arm)")
        par_real("k_t", "N.m/A", "true motor torque constant")
        par_real("tau_coulomb", "N.m", "Coulomb friction torque on the motor")
        par_real("b_visc", "N.m.s/rad", "viscous friction on the motor")
        par_real("current_bandwidth", "rad/s", "current-loop bandwidth; 0 = ideal (i = i_ref)")
        par_real("current_noise", "A", "standard deviation of the current sensor's noise")
        for name, text in (("encoder_cpr", "encoder counts per revolution; 0 = ideal encoder "
                                            "(omega_m = exact mean velocity over the step)"),
                           ("seed", "seed of all noise; same seed, same trace")):
            self.add_integer(name, _P, text, lambda name=name: self.par[name],
                             lambda v, name=name: self.par.__setitem__(name, int(v)))

        self.add_real("i_ref", _IN, "current command to the motor's current amplifier", "A",
                      lambda: self.i_ref, lambda v: setattr(self, "i_ref", float(v)))
        self.add_real("tau_ext", _IN, "external torque on the last load inertia", "N.m",
                      lambda: self.tau_ext, lambda v: setattr(self, "tau_ext", float(v)))

        def out(name: str, unit: str, text: str, attr: str) -> None:
            self.add_real(name, _OUT, text, unit, lambda: getattr(self.out, attr))

        out("i_a", "A", "measured motor current (current sensor, with its noise)", "i_a")
        out("omega_m", "rad/s", "measured motor velocity: encoder count difference over the step",
            "omega_m")
        out("theta_m", "rad", "true motor angle (ground truth)", "theta_m")
        out("omega_m_true", "rad/s", "true motor velocity (ground truth)", "omega_m_true")
        for i in range(n):
            self.add_real(f"theta[{i + 1}]", _OUT, f"true angle of load {i + 1} (ground truth)",
                          "rad", lambda i=i: self.out.thetas[i])
        for i in range(n):
            self.add_real(f"omega[{i + 1}]", _OUT,
                          f"true velocity of load {i + 1} (ground truth)", "rad/s",
                          lambda i=i: self.out.omegas[i])
        out("tau_ref", "N.m", "true reflected torque k(theta_m-theta[1]) + B(omega_m_true-omega[1])",
            "tau_ref")
        out("i_motor", "A", "true motor current (after the current loop)", "i_motor")
        self.add_integer("encoder_count", _OUT, "encoder count (floor of theta_m / (2 pi/cpr))",
                         lambda: self.out.encoder_count)
        # per-load parameters last: the variables above keep their value references
        for name, unit, text in (
                ("tau_coulomb_load", "N.m", "Coulomb friction torque on load {i} (bearing)"),
                ("b_visc_load", "N.m.s/rad", "viscous friction on load {i} (bearing)"),
                ("tau_load", "N.m", "static torque on load {i} from t = 0 (gravity, preload), "
                                    "positive in the +theta direction like tau_ext")):
            for i in range(n):
                self.add_real(f"{name}[{i + 1}]", _P, text.format(i=i + 1), unit,
                              lambda name=name, i=i: self.loads[name][i],
                              lambda v, name=name, i=i: self.loads[name].__setitem__(i, float(v)))

    def parameters(self) -> DriveParameters:
        """The current parameter values as the model's dataclass."""
        return DriveParameters(J=tuple(self.J), **{k: tuple(v) for k, v in self.loads.items()},
                               **self.par)

    def exit_initialization_mode(self) -> None:
        try:
            self.model = FlexibleDriveModel(self.parameters())
            self.out = self.model.outputs
        except FlexDriveError as err:
            self.fail(err, "initialisation")

    def do_step(self, current_time: float, step_size: float) -> bool:
        # A bad input is refused with fmi2Discard and the state left as it was, so
        # the master loses nothing (PythonFMU 0.7 turns exceptions into fmi2Fatal).
        try:
            self.out = self.model.step(self.i_ref, self.tau_ext, step_size)
        except FlexDriveError as err:
            return self.refuse(err, f"do_step at t = {current_time!r}")
        return True

    def _get_fmu_state(self) -> dict[str, Any]:
        return {"par": dict(self.par), "J": list(self.J),
                "loads": {k: list(v) for k, v in self.loads.items()}, "i_ref": self.i_ref,
                "tau_ext": self.tau_ext,
                "model": self.model.get_state() if self.model else None}

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        self.par = dict(state["par"])
        self.J = list(state["J"])
        self.loads = {k: list(v) for k, v in state["loads"].items()}
        self.i_ref, self.tau_ext = state["i_ref"], state["tau_ext"]
        if state["model"] is None:  # taken before initialisation
            self.model = None
            self.out = self._zeros
        else:
            if self.model is None or self.model.p != self.parameters():
                self.model = FlexibleDriveModel(self.parameters())
            self.model.set_state(state["model"])
            self.out = self.model.outputs
