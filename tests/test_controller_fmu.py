"""The committed controller FMU, dist/SensorlessPID.fmu, run through FMPy: FMI behaviour
and consistency only (the control law is still being tuned; no accuracy is asserted).

It passes FMPy's validation, declares the contract's variables with their units and a
long enough DefaultExperiment, refuses invalid parameters, step sizes and inputs with a
logged reason (and goes on afterwards as if nothing had happened), restores its FMU
state bit for bit in every phase, and equals the plain :class:`SensorlessController`
bit for bit in the same closed loop.

The closed loop is the plain plant model with the briefing's one-step delay::

    u_prev = 0; y = plant.outputs
    for k: u_next = ctrl.step(y.i_a, y.omega_m); y = plant.step(u_prev, 0, h); u_prev = u_next

Note: a PythonFMU FMU runs in the host's interpreter and shares ``sys.modules``: in this
process the FMU's facade imports the ``sensorless`` modules this file imported.  The
equality tests therefore check the facade and the FMI layer (variable mapping, input
and state handling); that the bundled sources are today's is test_dist_fresh's job.
"""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from fmpy import read_model_description
from fmu_instance import FmuInstance
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from sensorless.config import ControllerConfig
from sensorless.estimates import ActuatorEstimate
from sensorless.experiments import ActuatorExperiment, ChainExperiment
from sensorless.supervisor import SensorlessController
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

ROOT = Path(__file__).resolve().parent.parent
CTRL_FMU = ROOT / "dist" / "SensorlessPID.fmu"
H = 1e-3
FMI_OK, FMI_DISCARD, FMI_ERROR, FMI_FATAL = 0, 2, 3, 4
#: The briefing's realistic plant (encoder, current noise, Coulomb friction), seeded.
REALISTIC = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=11)
P_EXP1, P_EXP2, P_CONTROL = 1, 2, 4


@pytest.fixture(scope="module")
def ctrl_dir(extract_fmu: Callable[[Path], Path]) -> Path:
    if not CTRL_FMU.exists():
        pytest.fail(f"{CTRL_FMU} is missing: run `flexdrive build`")
    return extract_fmu(CTRL_FMU)


def experiments_steps(cfg: ControllerConfig) -> int:
    """Steps of experiment 1 plus experiment 2 (mode 0's identification) for ``cfg``."""
    act = ActuatorEstimate.nominal(cfg.drive)
    T = (ActuatorExperiment(cfg.drive).duration
         + ChainExperiment(cfg.drive, cfg.identification, act).duration)
    return int(round(T / cfg.h))


def config(**par: Any) -> ControllerConfig:
    """The controller's configuration from flat FMU parameter names."""
    return ControllerConfig.from_parameters(par)


# ---------------------------------------------------------------- instances and loops
class Controller(FmuInstance):
    """An FMU instance in initialisation mode with name lookup; ``init()`` leaves it."""

    def __init__(self, make_slave, unzipdir: Path, name: str = "ctrl",  # noqa: ANN001
                 params: dict[str, float | int] | None = None) -> None:
        super().__init__(make_slave, unzipdir, name, params)
        self.out_real = [v.name for v in self.md.modelVariables
                         if v.causality == "output" and v.type == "Real"]
        self.out_names = self.out_real + ["phase"]
        self._vr_real = [self.vars[n].valueReference for n in self.out_real]
        self._vr_phase = [self.vars["phase"].valueReference]
        self._vr_in = [self.vars["i_a"].valueReference, self.vars["omega_m"].valueReference]
        self.i_ref_col = self.out_names.index("i_ref")

    def init(self) -> "Controller":
        self.slave.exitInitializationMode()
        return self

    def outputs(self) -> list[float]:
        return self.slave.getReal(self._vr_real) + [float(self.slave.getInteger(self._vr_phase)[0])]

    def step(self, k: int, i_a: float, omega_m: float) -> list[float]:
        self.slave.setReal(self._vr_in, [i_a, omega_m])
        self.slave.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
        return self.outputs()


def plain_row(out: Any, names: list[str]) -> list[float]:
    """The plain controller's outputs in the FMU's order: ``x[i]`` is ``out.x[i-1]``."""
    row = []
    for n in names:
        base, _, idx = n.partition("[")
        v = getattr(out, base)
        row.append(float(v[int(idx[:-1]) - 1]) if idx else float(v))
    return row


class Loop:
    """The plain plant model closed by a controller with the one-step delay."""

    def __init__(self, params: DriveParameters) -> None:
        self.plant = FlexibleDriveModel(params)
        self.y = (0.0, 0.0)
        self.u_prev = 0.0
        self.k = 0

    def run(self, ctrl_step: Callable[[int, float, float], list[float]], n_steps: int,
            i_ref_col: int, checkpoint: Callable[[int], None] | None = None,
            at: tuple[int, ...] = ()) -> np.ndarray:
        """``n_steps`` steps; ``checkpoint(k)`` is called before step ``k`` for ``k`` in ``at``."""
        rows = []
        for _ in range(n_steps):
            if self.k in at and checkpoint is not None:
                checkpoint(self.k)
            row = ctrl_step(self.k, *self.y)
            o = self.plant.step(self.u_prev, 0.0, H)
            self.y = (o.i_a, o.omega_m)
            self.u_prev = row[i_ref_col]
            self.k += 1
            rows.append(row)
        return np.array(rows)

    def get_state(self) -> str:
        return json.dumps({"plant": self.plant.get_state(), "y": self.y, "u": self.u_prev,
                           "k": self.k})

    def set_state(self, s: str) -> None:
        d = json.loads(s)
        self.plant.set_state(d["plant"])
        self.y, self.u_prev, self.k = tuple(d["y"]), d["u"], d["k"]


def fmu_loop(ctrl: Controller, n_steps: int, plant: DriveParameters) -> np.ndarray:
    return Loop(plant).run(ctrl.step, n_steps, ctrl.i_ref_col)


def plain_loop(cfg: ControllerConfig, names: list[str], n_steps: int,
               plant: DriveParameters) -> np.ndarray:
    c = SensorlessController(cfg)
    return Loop(plant).run(lambda k, i, w: plain_row(c.step(i, w), names), n_steps,
                           names.index("i_ref"))


def assert_same(a: np.ndarray, b: np.ndarray, names: list[str], what: str) -> None:
    """Bit-for-bit equality, reporting the first differing step and variables."""
    assert a.shape == b.shape, (what, a.shape, b.shape)
    diff = ~((a == b) | (np.isnan(a) & np.isnan(b)))
    if diff.any():
        k = int(np.argwhere(diff.any(axis=1))[0, 0])
        bad = [f"{names[j]}: {a[k, j]!r} vs {b[k, j]!r}" for j in np.flatnonzero(diff[k])]
        pytest.fail(f"{what}: first difference at row {k}: " + "; ".join(bad[:6]))


# ---------------------------------------------------------------- declarations
def test_validate_fmu_finds_nothing() -> None:
    assert validate_fmu(str(CTRL_FMU)) == []


CONTRACT = {  # INTERFACE.md, Controller table: name -> (causality, unit); None = Integer
    "i_a": ("input", "A"), "omega_m": ("input", "rad/s"), "i_ref": ("output", "A"),
    "theta_hat_m": ("output", "rad"), "tau_ref_hat": ("output", "N.m"),
    "tau_ext_hat": ("output", "N.m"), "k_hat": ("output", "N.m/rad"),
    "B_hat": ("output", "N.m.s/rad"), "phase": ("output", None), "mode": ("parameter", None),
    "k_hat_start": ("parameter", "N.m/rad"), "B_hat_start": ("parameter", "N.m.s/rad"),
    "J_m_nom": ("parameter", "kg.m2"), "k_t_nom": ("parameter", "N.m/A"),
    "g_dist": ("parameter", "rad/s"), "g_lpf": ("parameter", "rad/s"),
    "f_init": ("parameter", "rad/s"), "theta_ref": ("parameter", "rad"),
    "kp": ("parameter", "A/rad"), "ki": ("parameter", "A/(rad.s)"),
    "kd": ("parameter", "A.s/rad"), "controlled_mass": ("parameter", None),
    "control_law": ("parameter", None), "fault": ("output", "Boolean"),
    **{f"theta_hat[{i}]": ("output", "rad") for i in (1, 2, 3)},
    **{f"J[{i}]": ("parameter", "kg.m2") for i in (1, 2, 3)},
}
#: Reals without a physical unit: amplitudes in encoder counts (kp, ki, kd are gains in
#: A/rad, A/(rad s), A s/rad).
DIMENSIONLESS: set[str] = {"dither", "dither_trigger"}


def test_units_descriptions_and_contract(ctrl_dir: Path) -> None:
    md = read_model_description(str(ctrl_dir))
    units = {u.name for u in md.unitDefinitions}
    variables = {v.name: v for v in md.modelVariables}
    for v in md.modelVariables:
        assert v.description, f"{v.name} has no description"
        if v.type == "Real" and v.name not in DIMENSIONLESS:
            assert v.unit in units, f"{v.name}: unit {v.unit!r} not in UnitDefinitions"
    for name, (causality, unit) in CONTRACT.items():
        assert name in variables, f"contract variable {name} missing"
        v = variables[name]
        assert v.causality == causality, (name, v.causality)
        if unit is None:
            assert v.type == "Integer", (name, v.type)
        elif unit == "Boolean":
            assert v.type == "Boolean", (name, v.type)
        else:
            assert v.type == "Real", (name, v.type)
            assert (v.unit or "") == unit, (name, v.unit)
    assert "theta_hat[4]" not in variables  # n = 3 in dist/
    # the phase output documents its values (INTERFACE.md: "its documentation lists them")
    for value in (0, 1, 2, 3, 4, 5, 9):
        assert f"{value} " in variables["phase"].description
    # no direct feedthrough declared for any output
    assert md.outputs and all(o.dependencies == [] for o in md.outputs)
    base = {u.name: u.baseUnit for u in md.unitDefinitions}
    assert (base["N.m/A"].kg, base["N.m/A"].m, base["N.m/A"].s, base["N.m/A"].A) == (1, 2, -2, -1)


def test_default_experiment_covers_identification_and_control(ctrl_dir: Path) -> None:
    md = read_model_description(str(ctrl_dir))
    de = md.defaultExperiment
    variables = {v.name: v for v in md.modelVariables}
    start = {n: v.start for n, v in variables.items() if v.causality == "parameter"}
    cfg = ControllerConfig()
    h = float(start["sample_time"])
    assert float(de.stepSize) == h == cfg.h
    assert int(start["mode"]) == 0
    # mode 0 must identify (both experiments), move (trajectory_time) and then hold for a
    # few seconds, with either excitation
    worst = max(experiments_steps(config(excitation=e)) for e in (0, 1)) * h
    need = worst + float(start["trajectory_time"]) + 5.0
    assert float(de.startTime) == 0.0
    assert float(de.stopTime) >= need, (de.stopTime, need)


# ---------------------------------------------------------------- refusals
INVALID: list[tuple[str, float | int, dict[str, float | int]]] = [
    ("J_m_nom", 0.0, {}), ("J_m_nom", -2.09e-5, {}), ("k_t_nom", 0.0, {}),
    ("k_t_nom", -0.04, {}), ("J[1]", 0.0, {}), ("J[2]", -5e-4, {}), ("J[3]", 0.0, {}),
    ("g_dist", 0.0, {}), ("g_dist", -100.0, {}), ("g_lpf", 0.0, {}), ("g_lpf", -1.0, {}),
    ("f_init", 0.0, {}), ("f_init", -2.0, {}), ("i_max", 0.0, {}), ("i_max", -2.0, {}),
    ("sample_time", 0.0, {}), ("sample_time", -1e-3, {}), ("controlled_mass", 0, {}),
    ("controlled_mass", 4, {}), ("mode", 3, {}), ("mode", -1, {}), ("observer", 2, {}),
    ("excitation", 5, {}), ("kp", -1.0, {}), ("ki", -0.5, {}), ("kd", -1.0, {}),
    ("B_hat_start", -1e-6, {}), ("k_hat_start", 0.0, {"mode": 2}),
    ("k_hat_start", -0.1, {"mode": 2}), ("g_dist", 1500.0, {}),
    ("g_dist", 600.0, {"sample_time": 2e-3}), ("J_m_nom", math.nan, {}),
    ("theta_ref", math.inf, {}), ("control_law", 2, {}), ("k_source", 3, {}),
    ("kp", 0.0, {"control_law": 1}), ("trajectory", 3, {}),
]


@pytest.mark.parametrize("name, value, other", INVALID,
                         ids=[f"{n}={v}" + "".join(f",{k}={x}" for k, x in o.items())
                              for n, v, o in INVALID])
def test_invalid_parameter_refused_at_initialisation(make_slave, ctrl_dir: Path, name: str,
                                                     value: float | int,
                                                     other: dict[str, float | int]) -> None:
    ctrl = Controller(make_slave, ctrl_dir, name="bad", params=other)
    ctrl.set(name, value)
    with pytest.raises(FMICallException) as err:
        ctrl.init()
    assert err.value.status >= FMI_ERROR
    shown = repr(int(value)) if ctrl.vars[name].type == "Integer" else repr(float(value))
    hits = [m for m in ctrl.log.messages(FMI_ERROR) if f"{name} = {shown}" in m]
    assert hits, f"no error log naming {name} = {shown}: {ctrl.log.records}"
    make_slave.free(ctrl.slave)


def test_valid_edge_parameters_accepted(make_slave, ctrl_dir: Path) -> None:
    """The limits themselves are valid: zero gains, zero damping, g_dist h = 1,
    a non-positive k_hat_start outside mode 2 (it is not used there)."""
    for params in ({"kp": 0.0, "ki": 0.0, "kd": 0.0, "B_hat_start": 0.0},
                   {"g_dist": 1000.0}, {"k_hat_start": 0.0, "mode": 1},
                   {"controlled_mass": 1, "observer": 1, "excitation": 0}):
        ctrl = Controller(make_slave, ctrl_dir, name="edge", params=params).init()
        assert not ctrl.log.messages(FMI_ERROR), (params, ctrl.log.records)
        make_slave.free(ctrl.slave)


def test_host_survives_freeing_refused_instances(make_slave, ctrl_dir: Path) -> None:
    """Refused instances freed one after the other (PythonFMU 0.7 released references
    twice and crashed the second time; the shared facade balances them)."""
    for j, (name, value) in enumerate((("k_t_nom", -1.0), ("mode", 7), ("J[2]", 0.0),
                                       ("g_dist", 5000.0))):
        bad = Controller(make_slave, ctrl_dir, name=f"refused{j}")
        bad.set(name, value)
        with pytest.raises(FMICallException):
            bad.init()
        make_slave.free(bad.slave)
    good = Controller(make_slave, ctrl_dir, name="after", params={"mode": 2}).init()
    plant = DriveParameters(**REALISTIC)
    assert_same(fmu_loop(good, 300, plant),
                plain_loop(config(mode=2), good.out_names, 300, plant),
                good.out_names, "after refused instances")


# ---------------------------------------------------------------- refused steps
def _interrupted_run(ctrl: Controller, n_steps: int, k_bad: int,
                     refuse: Callable[[Controller, int, tuple[float, float]], None]) -> np.ndarray:
    """The closed loop with one refused call ``refuse(ctrl, k_bad, y)`` before step
    ``k_bad``, which is then taken normally."""
    loop = Loop(DriveParameters(**REALISTIC))
    first = loop.run(ctrl.step, k_bad, ctrl.i_ref_col)
    before = ctrl.outputs()
    refuse(ctrl, k_bad, loop.y)
    np.testing.assert_array_equal(ctrl.outputs(), before)  # nothing moved
    rest = loop.run(ctrl.step, n_steps - k_bad, ctrl.i_ref_col)
    return np.vstack([first, rest])


STEP_CASES = [(0, 2e-3), (0, 5e-4), (0, 1.001e-3), (2, 2e-3), (0, 0.032)]


@pytest.mark.parametrize("mode, bad_h", STEP_CASES, ids=[f"mode{m}-h={h}" for m, h in STEP_CASES])
def test_wrong_step_size_ends_the_simulation_naming_the_step(make_slave, ctrl_dir: Path, mode: int,
                                                             bad_h: float) -> None:
    """A step other than sample_time is not a normal end (fmpy takes fmi2Discard for
    one): fmi2Fatal, the only error status PythonFMU 0.7 has, with a message naming the
    step, its time and the sample time; the outputs stay those of the last good step."""
    N, k_bad = 300, 250
    ctrl = Controller(make_slave, ctrl_dir, name="h", params={"mode": mode}).init()
    loop = Loop(DriveParameters(**REALISTIC))
    loop.run(ctrl.step, k_bad, ctrl.i_ref_col)
    before = ctrl.outputs()
    ctrl.slave.setReal(ctrl._vr_in, list(loop.y))
    with pytest.raises(FMICallException) as err:
        ctrl.slave.doStep(currentCommunicationPoint=k_bad * H, communicationStepSize=bad_h)
    assert err.value.status == FMI_FATAL
    msgs = ctrl.log.messages(FMI_ERROR)
    assert any("step_size" in m and repr(bad_h) in m and f"sample_time = {H!r}" in m
               and f"t = {k_bad * H!r}" in m for m in msgs), ctrl.log.records
    np.testing.assert_array_equal(ctrl.outputs(), before)


BAD_INPUTS = [(0, "i_a", math.nan), (0, "omega_m", math.nan), (0, "omega_m", math.inf),
              (0, "i_a", -math.inf), (2, "i_a", math.nan), (2, "omega_m", -math.inf)]


@pytest.mark.parametrize("mode, which, value", BAD_INPUTS,
                         ids=[f"mode{m}-{w}={v}" for m, w, v in BAD_INPUTS])
def test_non_finite_input_refused_state_kept(make_slave, ctrl_dir: Path, mode: int,
                                             which: str, value: float) -> None:
    N, k_bad = 500, 250
    ref_ctrl = Controller(make_slave, ctrl_dir, name="ref", params={"mode": mode}).init()
    ref = fmu_loop(ref_ctrl, N, DriveParameters(**REALISTIC))

    def refuse(ctrl: Controller, k: int, y: tuple[float, float]) -> None:
        bad = dict(zip(("i_a", "omega_m"), y))
        bad[which] = value
        ctrl.slave.setReal(ctrl._vr_in, [bad["i_a"], bad["omega_m"]])
        with pytest.raises(FMICallException) as err:
            ctrl.slave.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
        assert err.value.status == FMI_DISCARD
        assert any(f"{which} = {value!r}" in m for m in ctrl.log.messages(FMI_ERROR)), \
            ctrl.log.records

    ctrl = Controller(make_slave, ctrl_dir, name="nan", params={"mode": mode}).init()
    assert_same(_interrupted_run(ctrl, N, k_bad, refuse), ref, ctrl.out_names,
                f"mode {mode} after a refused {which} = {value}")


# ---------------------------------------------------------------- FMU state and equality
def _mode0_session(make_slave, ctrl_dir: Path) -> dict[str, Any]:  # noqa: ANN001
    cfg = ControllerConfig()
    K_id = experiments_steps(cfg)
    # experiment 1, experiment 2, 0.4 s before control, in control
    at = (3000, 15000, K_id - 400, K_id + 600)
    N = K_id + 1200
    ctrl = Controller(make_slave, ctrl_dir, name="mode0").init()
    loop = Loop(DriveParameters(**REALISTIC))
    saved: dict[int, tuple[Any, str]] = {}

    def checkpoint(k: int) -> None:
        saved[k] = (ctrl.slave.getFMUstate(), loop.get_state())

    ref = loop.run(ctrl.step, N, ctrl.i_ref_col, checkpoint, at)
    return {"ctrl": ctrl, "ref": ref, "saved": saved, "at": at, "K_id": K_id, "N": N}


_MODE0: dict[str, Any] = {}


def test_fmu_state_restores_bit_for_bit_in_every_phase_of_mode_0(make_slave, ctrl_dir: Path) -> None:
    """getFMUstate at step k, run on, setFMUstate, rerun: the same outputs bit for bit,
    in experiment 1, in experiment 2 and across identification -> control; the
    serialised state too, in a second instance."""
    s = _mode0_session(make_slave, ctrl_dir)
    _MODE0.update(s)  # reused by the equality test below (same closed loop)
    ctrl, ref, saved, names = s["ctrl"], s["ref"], s["saved"], s["ctrl"].out_names
    phase = ref[:, -1]
    k1, k2, k3, k4 = s["at"]
    assert phase[k1] == P_EXP1 and phase[k2] == P_EXP2 and phase[k3] == P_EXP2
    assert phase[k4] == P_CONTROL
    # the step that ends experiment 2 (step K_id - 1, 0-based) identifies and controls
    assert phase[s["K_id"] - 2] == P_EXP2
    assert np.all(phase[s["K_id"] - 1:] == P_CONTROL)
    # the rerun crosses the transition (identification) and runs 0.8 s of control
    for k, length in ((k1, 1000), (k2, 1000), (k3, s["N"] - k3), (k4, s["N"] - k4)):
        state, loop_state = saved[k]
        ctrl.slave.setFMUstate(state)
        loop = Loop(DriveParameters(**REALISTIC))
        loop.set_state(loop_state)
        again = loop.run(ctrl.step, length, ctrl.i_ref_col)
        assert_same(again, ref[k:k + length], names, f"rerun from step {k} (phase {phase[k]:.0f})")
    # serialised and deserialised into a fresh instance (in experiment 1), across the
    # transition and in control (the identified model is rebuilt from the state)
    for k in (k3, k4):
        blob = ctrl.slave.serializeFMUstate(saved[k][0])
        other = Controller(make_slave, ctrl_dir, name=f"mode0_{k}").init()
        other.slave.setFMUstate(other.slave.deSerializeFMUstate(blob))
        loop = Loop(DriveParameters(**REALISTIC))
        loop.set_state(saved[k][1])
        assert_same(loop.run(other.step, s["N"] - k, other.i_ref_col), ref[k:], names,
                    f"deserialised state of step {k} in a fresh instance")
        make_slave.free(other.slave)
    for state, _ in saved.values():
        ctrl.slave.freeFMUstate(state)


def test_fmu_equals_plain_controller_in_mode_0(make_slave, ctrl_dir: Path) -> None:
    """The whole identification and the start of control: FMU == plain controller."""
    if not _MODE0:
        _MODE0.update(_mode0_session(make_slave, ctrl_dir))
    names = _MODE0["ctrl"].out_names
    plain = plain_loop(config(), names, _MODE0["N"], DriveParameters(**REALISTIC))
    assert_same(_MODE0["ref"], plain, names, "mode 0: FMU vs plain controller")
    # the run exercised identification: k_hat changed from its pre-identification value
    col = names.index("k_hat")
    assert _MODE0["ref"][-1, col] > 0.0 and _MODE0["ref"][0, col] == 0.0


def test_fmu_state_and_equality_in_mode_2(make_slave, ctrl_dir: Path) -> None:
    N, k_save = 2500, 1200
    params = {"mode": 2, "observer": 0}
    ctrl = Controller(make_slave, ctrl_dir, name="mode2", params=params).init()
    loop = Loop(DriveParameters(**REALISTIC))
    saved = {}
    ref = loop.run(ctrl.step, N, ctrl.i_ref_col,
                   lambda k: saved.update(s=ctrl.slave.getFMUstate(), loop=loop.get_state()),
                   (k_save,))
    assert np.all(ref[:, -1] == P_CONTROL)
    names = ctrl.out_names
    assert_same(ref, plain_loop(config(mode=2), names, N, DriveParameters(**REALISTIC)),
                names, "mode 2: FMU vs plain controller")
    ctrl.slave.setFMUstate(saved["s"])
    loop = Loop(DriveParameters(**REALISTIC))
    loop.set_state(saved["loop"])
    assert_same(loop.run(ctrl.step, N - k_save, ctrl.i_ref_col), ref[k_save:], names,
                "mode 2 rerun")
    blob = ctrl.slave.serializeFMUstate(saved["s"])
    # into an instance with other parameters (defaults: mode 0): the state carries them
    other = Controller(make_slave, ctrl_dir, name="mode2b").init()
    other.slave.setFMUstate(other.slave.deSerializeFMUstate(blob))
    loop.set_state(saved["loop"])
    assert_same(loop.run(other.step, N - k_save, other.i_ref_col), ref[k_save:], names,
                "mode 2 deserialised")
    # the recursive observer's path (observer = 1) too, against the plain controller
    rec = Controller(make_slave, ctrl_dir, name="mode2r", params={"mode": 2, "observer": 1}).init()
    assert_same(fmu_loop(rec, 800, DriveParameters(**REALISTIC)),
                plain_loop(config(mode=2, observer=1), names, 800,
                           DriveParameters(**REALISTIC)),
                names, "mode 2, recursive observer: FMU vs plain controller")


def test_reset_gives_a_fresh_instance(make_slave, ctrl_dir: Path) -> None:
    """fmi2Reset (the harness reuses instances across runs) brings back the start
    values and a fresh controller: the next run equals a new instance's."""
    plant = DriveParameters(**REALISTIC)
    fresh = fmu_loop(Controller(make_slave, ctrl_dir, name="fresh").init(), 400, plant)
    ctrl = Controller(make_slave, ctrl_dir, name="reused", params={"mode": 2, "kp": 0.5}).init()
    fmu_loop(ctrl, 300, plant)
    ctrl.slave.terminate()
    ctrl.slave.reset()
    assert ctrl.slave.getInteger([ctrl.vars["mode"].valueReference]) == [0]
    assert ctrl.slave.getReal([ctrl.vars["kp"].valueReference]) == [0.0]  # the default
    ctrl.slave.setupExperiment(startTime=0.0)
    ctrl.slave.enterInitializationMode()
    ctrl.init()
    assert_same(fmu_loop(ctrl, 400, plant), fresh, ctrl.out_names, "after fmi2Reset")


def test_same_configuration_same_trace(make_slave, ctrl_dir: Path) -> None:
    """Two instances with the same parameters (and the same seeded plant) give the same
    trace bit for bit (the controller draws no random numbers: it has no ``seed``)."""
    a = Controller(make_slave, ctrl_dir, name="a", params={"mode": 1}).init()
    b = Controller(make_slave, ctrl_dir, name="b", params={"mode": 1}).init()
    plant = DriveParameters(**REALISTIC)
    assert_same(fmu_loop(a, 1500, plant), fmu_loop(b, 1500, plant), a.out_names, "same seed")


# ---------------------------------------------------------------- another n
def test_other_n_builds_validates_and_runs(make_slave, extract_fmu, tmp_path: Path) -> None:
    from harness.build import controller_spec, fmu_members, plant_spec, write_fmu
    from harness.coupling import CoSimulation
    from harness.recording import MemoryTrace

    paths = {}
    for spec in (controller_spec(2), plant_spec(2)):
        paths[spec.name] = tmp_path / spec.filename()
        write_fmu(fmu_members(spec), paths[spec.name])
        assert validate_fmu(str(paths[spec.name])) == [], spec.filename()
    assert paths["SensorlessPID"].name == "SensorlessPID_n_loads2.fmu"
    cdir = extract_fmu(paths["SensorlessPID"])
    ctrl = Controller(make_slave, cdir, name="n2", params={"mode": 2})
    assert {"theta_hat[1]", "theta_hat[2]", "J[2]"} <= set(ctrl.vars)
    assert "theta_hat[3]" not in ctrl.vars and "J[3]" not in ctrl.vars
    assert int(ctrl.vars["controlled_mass"].start) == 2  # clipped to n
    ctrl.init()
    J2 = (5.15299e-4, 5.15299e-4)
    cfg = config(mode=2, J=J2, controlled_mass=2)
    plant = DriveParameters(J=J2, **REALISTIC)
    N = 600
    fmu = fmu_loop(ctrl, N, plant)
    assert_same(fmu, plain_loop(cfg, ctrl.out_names, N, plant), ctrl.out_names, "n = 2")
    assert np.all(fmu[:, -1] == P_CONTROL) and np.all(np.isfinite(fmu))
    # and the pair of n = 2 FMUs through the harness's master
    trace = MemoryTrace()
    with CoSimulation(paths["FlexibleDrive"], paths["SensorlessPID"]) as sim:
        sim.run(N * H, plant_start=REALISTIC, controller_start={"mode": 2},
                record=["plant.theta[2]", "controller.i_ref", "controller.theta_hat[2]"],
                sinks=[trace], progress=False)
    data = trace.arrays()
    # the master's row k holds the controller's output before its step k: fmu[k-1]
    np.testing.assert_array_equal(data["controller.i_ref"][1:], fmu[:, ctrl.i_ref_col])
    np.testing.assert_array_equal(data["controller.theta_hat[2]"][1:],
                                  fmu[:, ctrl.out_names.index("theta_hat[2]")])


# ---------------------------------------------------------------- the paper's law (Eq. 22)
#: A rigid-body bandwidth of 4 rad/s at damping 0.7 for the rig's total inertia (the
#: paper's step 6: gains chosen for the transient response), integral at a tenth.
_J_TOTAL = 2.09e-5 + 2 * 5.15299e-4 + 6.192707e-4
PAPER_GAINS = {"kp": _J_TOTAL * 16.0 / 0.0406, "kd": 2 * 0.7 * 4.0 * _J_TOTAL / 0.0406}
PAPER_GAINS["ki"] = PAPER_GAINS["kp"] * 0.4


def test_control_law_1_is_eq_22_on_the_fmus_own_estimate(make_slave, ctrl_dir: Path) -> None:
    """With control_law = 1 the FMU's command is Eq. 22 on its own outputs: regressing
    i_ref on e = theta_ref_traj - theta_hat[1], its integral (rectangle rule, h) and its
    derivative (difference quotient through g_lpf/(s + g_lpf), exact) returns kp, ki, kd
    within 3 %, over the samples before the command first saturates."""
    params = {"mode": 2, "control_law": 1, "controlled_mass": 1, "observer": 1, "fail_safe": 0,
              **PAPER_GAINS}
    ctrl = Controller(make_slave, ctrl_dir, name="eq22", params=params).init()
    rows = fmu_loop(ctrl, 4000, DriveParameters(**REALISTIC))
    col = ctrl.out_names.index
    u = rows[:, col("i_ref")]
    e = rows[:, col("theta_ref_traj")] - rows[:, col("theta_hat[1]")]
    a = math.exp(-100.0 * H)  # g_lpf = 100 rad/s
    d = np.zeros_like(e)
    for k in range(1, len(e)):
        d[k] = a * d[k - 1] + (1 - a) * (e[k] - e[k - 1]) / H
    xi = np.cumsum(e) * H
    sat = np.flatnonzero(np.abs(u) >= 2.0 - 1e-12)
    n = sat[0] if len(sat) else len(u)
    assert n > 1000, f"saturated after {n} samples: not enough to regress"
    A = np.column_stack([e[:n], xi[:n], d[:n]])
    got, *_ = np.linalg.lstsq(A, u[:n], rcond=None)
    for name, value in zip(("kp", "ki", "kd"), got):
        assert value == pytest.approx(PAPER_GAINS[name], rel=0.03), (name, value, PAPER_GAINS[name])
    kp_used = ctrl.slave.getReal([ctrl.vars["kp_used"].valueReference])[0]
    assert kp_used == PAPER_GAINS["kp"]
