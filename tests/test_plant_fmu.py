"""The committed plant FMU, dist/FlexibleDrive.fmu, run through FMPy: it equals the plain
model bit for bit, passes FMPy's validation, declares its units, refuses invalid
parameters and inputs with a logged reason, and restores its state exactly."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmu_instance import FmuInstance
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

ROOT = Path(__file__).resolve().parent.parent
H = 1e-3
FMI_OK, FMI_DISCARD, FMI_ERROR = 0, 2, 3
REALISTIC = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, b_visc=1e-6,
                 current_bandwidth=2000.0, seed=42)
PAPER_J = (5.15299e-4, 5.15299e-4, 6.192707e-4)
#: bearing friction on loads 1 and 3 and a static torque on load 3 (FMI names, 1-based)
LOAD_FRICTION = {"tau_coulomb_load[1]": 1e-4, "tau_coulomb_load[3]": 3e-4,
                 "b_visc_load[1]": 1e-6, "b_visc_load[3]": 2e-6, "tau_load[3]": 2e-4}
LOAD_FRICTION_PARAMS = dict(tau_coulomb_load=(1e-4, 0.0, 3e-4), b_visc_load=(1e-6, 0.0, 2e-6),
                            tau_load=(0.0, 0.0, 2e-4))


def excitation(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Multi-sine current that reverses the motor, then none after 1.2 s; a torque
    pulse on the last load."""
    t = np.arange(N) * H
    i_ref = 0.2 * np.sin(6.0 * t) + 0.05 * np.sin(17.0 * t + 0.3) + 0.03 * np.sin(95.0 * t)
    i_ref[t > 1.2] = 0.0
    tau = np.where((t > 0.4) & (t < 0.45), 0.01, 0.0)
    return i_ref, tau


class Plant(FmuInstance):
    """An initialised FMU instance with name -> value-reference lookup."""

    OUTPUTS_REAL = ("i_a", "omega_m", "theta_m", "omega_m_true", "tau_ref", "i_motor")

    def __init__(self, make_slave, unzipdir: Path, name: str = "plant",  # noqa: ANN001
                 params: dict | None = None) -> None:
        super().__init__(make_slave, unzipdir, name, params)
        self.n = sum(1 for v in self.vars if v.startswith("theta["))
        self.real_out = (list(self.OUTPUTS_REAL) + [f"theta[{i}]" for i in range(1, self.n + 1)]
                         + [f"omega[{i}]" for i in range(1, self.n + 1)])
        self._vr_out = [self.vars[v].valueReference for v in self.real_out]
        self._vr_in = [self.vars["i_ref"].valueReference, self.vars["tau_ext"].valueReference]
        self._vr_count = [self.vars["encoder_count"].valueReference]

    def init(self) -> None:
        self.slave.exitInitializationMode()

    def outputs(self) -> np.ndarray:
        return np.array(self.slave.getReal(self._vr_out)
                        + [float(self.slave.getInteger(self._vr_count)[0])])

    def step(self, k: int, i_ref: float, tau_ext: float) -> np.ndarray:
        self.slave.setReal(self._vr_in, [float(i_ref), float(tau_ext)])
        self.slave.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
        return self.outputs()

    def run(self, k0: int, i_ref: np.ndarray, tau: np.ndarray) -> np.ndarray:
        return np.array([self.step(k0 + j, u, d) for j, (u, d) in enumerate(zip(i_ref, tau))])


def model_outputs(o) -> np.ndarray:  # noqa: ANN001
    return np.array([o.i_a, o.omega_m, o.theta_m, o.omega_m_true, o.tau_ref, o.i_motor,
                     *o.theta, *o.omega, float(o.encoder_count)])


def run_model(p: DriveParameters, i_ref: np.ndarray, tau: np.ndarray) -> np.ndarray:
    m = FlexibleDriveModel(p)
    return np.array([model_outputs(m.step(float(u), float(d), H)) for u, d in zip(i_ref, tau)])


# ---------------------------------------------------------------- equivalence
def test_fmu_equals_plain_model_bit_for_bit(make_slave, plant_fmu_dir: Path) -> None:
    N = 2000
    u, d = excitation(N)
    plant = Plant(make_slave, plant_fmu_dir, params=REALISTIC)
    plant.init()
    fmu = plant.run(0, u, d)
    ref = run_model(DriveParameters(**REALISTIC), u, d)
    np.testing.assert_array_equal(fmu, ref)
    # the scenario exercises what it claims: noise, quantisation, motor reversals
    # through zero speed (the chain's ringing swings it back, so it does not stick)
    assert np.any(fmu[:, 0] != fmu[:, 5]) and len(np.unique(fmu[:, 1])) > 5
    assert np.sum(np.diff(np.sign(fmu[:, 3])) != 0) > 10
    assert not plant.log.messages(FMI_ERROR)


def test_fmu_with_load_friction_equals_plain_model_bit_for_bit(make_slave,
                                                               plant_fmu_dir: Path) -> None:
    N = 2000
    u, d = excitation(N)
    plant = Plant(make_slave, plant_fmu_dir, name="loads", params={**REALISTIC, **LOAD_FRICTION})
    plant.init()
    fmu = plant.run(0, u, d)
    np.testing.assert_array_equal(fmu, run_model(DriveParameters(**REALISTIC,
                                                                 **LOAD_FRICTION_PARAMS), u, d))
    # the parameters arrived: load 3 sticks (its speed exactly 0) for a while; load 2,
    # without friction, only at the start, while load 1's friction holds it back
    omega = fmu[:, 6 + 3:6 + 6]
    assert np.sum(omega[:, 2] == 0.0) > 50 and np.sum(omega[:, 1] == 0.0) < 10


def test_validate_fmu_finds_nothing() -> None:
    assert validate_fmu(str(ROOT / "dist" / "FlexibleDrive.fmu")) == []


# ---------------------------------------------------------------- declarations
CONTRACT = {  # INTERFACE.md: name -> (causality, unit); None = Integer
    "i_ref": ("input", "A"), "tau_ext": ("input", "N.m"),
    "i_a": ("output", "A"), "omega_m": ("output", "rad/s"), "theta_m": ("output", "rad"),
    "omega_m_true": ("output", "rad/s"), "tau_ref": ("output", "N.m"),
    "J_m": ("parameter", "kg.m2"), "k": ("parameter", "N.m/rad"),
    "B": ("parameter", "N.m.s/rad"), "k_t": ("parameter", "N.m/A"),
    "tau_coulomb": ("parameter", "N.m"), "b_visc": ("parameter", "N.m.s/rad"),
    "current_bandwidth": ("parameter", "rad/s"), "current_noise": ("parameter", "A"),
    "encoder_cpr": ("parameter", None), "seed": ("parameter", None),
    **{f"theta[{i}]": ("output", "rad") for i in (1, 2, 3)},
    **{f"omega[{i}]": ("output", "rad/s") for i in (1, 2, 3)},
    **{f"J[{i}]": ("parameter", "kg.m2") for i in (1, 2, 3)},
    # beyond the contract: bearing friction and static torque per load (plant readme)
    **{f"tau_coulomb_load[{i}]": ("parameter", "N.m") for i in (1, 2, 3)},
    **{f"b_visc_load[{i}]": ("parameter", "N.m.s/rad") for i in (1, 2, 3)},
    **{f"tau_load[{i}]": ("parameter", "N.m") for i in (1, 2, 3)},
}


def test_units_descriptions_and_contract(plant_fmu_dir: Path) -> None:
    md = read_model_description(str(plant_fmu_dir))
    units = {u.name for u in md.unitDefinitions}
    variables = {v.name: v for v in md.modelVariables}
    for v in md.modelVariables:
        assert v.description, f"{v.name} has no description"
        if v.type == "Real":
            assert v.unit in units, f"{v.name}: unit {v.unit!r} not in UnitDefinitions"
    for name, (causality, unit) in CONTRACT.items():
        assert name in variables, f"contract variable {name} missing"
        v = variables[name]
        assert v.causality == causality, name
        assert (v.type, v.unit) == (("Integer", None) if unit is None else ("Real", unit)), name
    # base units of the SI definitions
    base = {u.name: u.baseUnit for u in md.unitDefinitions}
    assert (base["N.m"].kg, base["N.m"].m, base["N.m"].s) == (1, 2, -2)
    assert (base["rad/s"].rad, base["rad/s"].s) == (1, -1)
    # no direct feedthrough: every output depends on no input
    assert md.outputs and all(o.dependencies == [] for o in md.outputs)
    # defaults are the paper's rig
    start = {n: float(v.start) for n, v in variables.items() if v.causality == "parameter"}
    assert (start["J_m"], start["k"], start["B"], start["k_t"]) == (2.09e-5, 0.1627, 8.82e-6, 0.0406)
    assert tuple(start[f"J[{i}]"] for i in (1, 2, 3)) == PAPER_J
    assert all(start[f"{name}[{i}]"] == 0.0 for i in (1, 2, 3)
               for name in ("tau_coulomb_load", "b_visc_load", "tau_load"))


# ---------------------------------------------------------------- refusals
INVALID = [("J_m", 0.0), ("J_m", -2.09e-5), ("J[1]", 0.0), ("J[2]", -1e-4), ("J[3]", 0.0),
           ("k", 0.0), ("k", -0.1), ("k_t", 0.0), ("k_t", -0.04), ("B", -1e-6),
           ("tau_coulomb", -1e-4), ("b_visc", -1e-6), ("current_bandwidth", -10.0),
           ("current_noise", -1e-3), ("encoder_cpr", -1), ("J_m", math.inf), ("k", math.nan),
           ("tau_coulomb_load[2]", -1e-4), ("b_visc_load[3]", -1e-6), ("tau_load[1]", math.nan),
           ("tau_load[3]", -math.inf)]


@pytest.mark.parametrize("name, value", INVALID, ids=[f"{n}={v}" for n, v in INVALID])
def test_invalid_parameter_refused_at_initialisation(make_slave, plant_fmu_dir: Path,
                                                      name: str, value: float) -> None:
    plant = Plant(make_slave, plant_fmu_dir, name="bad")
    plant.set(name, value)
    with pytest.raises(FMICallException) as err:
        plant.init()
    assert err.value.status >= FMI_ERROR
    shown = repr(int(value)) if name == "encoder_cpr" else repr(float(value))
    hits = [m for m in plant.log.messages(FMI_ERROR) if f"{name} = {shown}" in m]
    assert hits, f"no error log naming {name} = {shown}: {plant.log.records}"


def test_host_survives_freeing_refused_instances(make_slave, plant_fmu_dir: Path) -> None:
    """PythonFMU 0.7 released its references twice when a refused instance was freed,
    and the next refused instance crashed the process; the facade balances them."""
    for j in range(3):
        bad = Plant(make_slave, plant_fmu_dir, name=f"refused{j}")
        bad.set("k", -1.0)
        with pytest.raises(FMICallException):
            bad.init()
        make_slave.free(bad.slave)
    good = Plant(make_slave, plant_fmu_dir, name="after")
    good.init()
    u, d = excitation(50)
    np.testing.assert_array_equal(good.run(0, u, d), run_model(DriveParameters(), u, d))


@pytest.mark.parametrize("which, value", [("i_ref", math.nan), ("tau_ext", math.nan),
                                          ("i_ref", math.inf)])
def test_bad_input_is_discarded_and_state_kept(make_slave, plant_fmu_dir: Path,
                                               which: str, value: float) -> None:
    N, k_bad = 600, 300
    u, d = excitation(N)
    plant = Plant(make_slave, plant_fmu_dir, name="nan", params=REALISTIC)
    plant.init()
    before = plant.run(0, u[:k_bad], d[:k_bad])
    bad_in = {"i_ref": u[k_bad], "tau_ext": d[k_bad], which: value}
    plant.slave.setReal(plant._vr_in, [bad_in["i_ref"], bad_in["tau_ext"]])
    with pytest.raises(FMICallException) as err:
        plant.slave.doStep(currentCommunicationPoint=k_bad * H, communicationStepSize=H)
    assert err.value.status == FMI_DISCARD
    assert any(which in m and repr(value) in m for m in plant.log.messages(FMI_ERROR)), \
        plant.log.records
    np.testing.assert_array_equal(plant.outputs(), before[-1])  # nothing moved
    after = plant.run(k_bad, u[k_bad:], d[k_bad:])  # retry the same step with finite input
    ref = run_model(DriveParameters(**REALISTIC), u, d)
    np.testing.assert_array_equal(np.vstack([before, after]), ref)


# ---------------------------------------------------------------- FMU state
def test_get_set_fmu_state_bit_for_bit(make_slave, plant_fmu_dir: Path) -> None:
    N, k_save = 1000, 400
    u, d = excitation(N)
    params = {**REALISTIC, **LOAD_FRICTION}  # every body's stick/slip state restored too
    plant = Plant(make_slave, plant_fmu_dir, name="state", params=params)
    plant.init()
    plant.run(0, u[:k_save], d[:k_save])
    state = plant.slave.getFMUstate()
    blob = plant.slave.serializeFMUstate(state)
    first = plant.run(k_save, u[k_save:], d[k_save:])
    plant.slave.setFMUstate(state)
    again = plant.run(k_save, u[k_save:], d[k_save:])
    np.testing.assert_array_equal(first, again)
    # the serialised copy too, in a second instance
    other = Plant(make_slave, plant_fmu_dir, name="state2", params=params)
    other.init()
    other.slave.setFMUstate(other.slave.deSerializeFMUstate(blob))
    np.testing.assert_array_equal(other.run(k_save, u[k_save:], d[k_save:]), first)
    # and into an instance with the default parameters: the state brings its own
    fresh = Plant(make_slave, plant_fmu_dir, name="state3")
    fresh.init()
    fresh.slave.setFMUstate(fresh.slave.deSerializeFMUstate(blob))
    np.testing.assert_array_equal(fresh.run(k_save, u[k_save:], d[k_save:]), first)
    plant.slave.freeFMUstate(state)
    assert np.any(first[:, 0] != first[:, 5]), "noise should be on (the generator is restored)"


# ---------------------------------------------------------------- another n
def test_other_n_builds_and_runs(make_slave, extract_fmu, tmp_path: Path) -> None:
    from harness.build import fmu_members, plant_spec, write_fmu

    path = tmp_path / plant_spec(5).filename()
    write_fmu(fmu_members(plant_spec(5)), path)
    unzipdir = extract_fmu(path)
    assert validate_fmu(str(path)) == []
    plant = Plant(make_slave, unzipdir, name="n5", params=REALISTIC)
    assert plant.n == 5
    J5 = (5.15299e-4, 5.15299e-4, 6.192707e-4, 4e-4, 3e-4)
    plant.set("J[4]", J5[3])
    plant.set("J[5]", J5[4])
    plant.init()
    u, d = excitation(800)
    np.testing.assert_array_equal(plant.run(0, u, d),
                                  run_model(DriveParameters(J=J5, **REALISTIC), u, d))


# ---------------------------------------------------------------- determinism
FMU_TRACE_SCRIPT = """
import hashlib, sys
import numpy as np
from fmpy import simulate_fmu
params = {"encoder_cpr": 8000, "current_noise": 2e-3, "tau_coulomb": 2e-4, "b_visc": 1e-6,
          "current_bandwidth": 2000.0, "seed": 42, "tau_coulomb_load[1]": 1e-4,
          "tau_coulomb_load[3]": 3e-4, "b_visc_load[3]": 2e-6, "tau_load[3]": 2e-4}
t = np.arange(3001) * 1e-3
u = 0.2 * np.sin(6.0 * t) + 0.05 * np.sin(17.0 * t) + 0.03 * np.sin(95.0 * t)
inputs = np.array(list(zip(t, u * (t < 2.0), 0.01 * ((t > 0.4) & (t < 0.45)))),
                  dtype=[("time", float), ("i_ref", float), ("tau_ext", float)])
res = simulate_fmu(sys.argv[1], start_values=params, input=inputs, stop_time=3.0,
                   step_size=1e-3, output_interval=1e-3)
print(hashlib.sha256(res.tobytes()).hexdigest(), len(res), len(res.dtype.names))
"""


def test_fmu_trace_bit_identical_under_openblas_kernels() -> None:
    """dist/FlexibleDrive.fmu through FMPy, in subprocesses under three OpenBLAS kernels
    (pre-AVX, AVX, AVX-512): every Real output of every step has the same bits.  (The
    plain model under all five kernels of this OpenBLAS: tests/test_plant_model.py.)"""
    import os
    import subprocess
    import sys

    digests = {}
    for core in ("Prescott", "Sandybridge", "SkylakeX"):
        env = dict(os.environ, OPENBLAS_CORETYPE=core)
        res = subprocess.run([sys.executable, "-c", FMU_TRACE_SCRIPT,
                              str(ROOT / "dist" / "FlexibleDrive.fmu")], env=env,
                             capture_output=True, text=True, timeout=300)
        assert res.stdout.strip(), f"{core}: {res.stderr[-500:]}"
        digest, rows, columns = res.stdout.split()[-3:]
        assert int(rows) == 3001 and int(columns) > 10  # every step, every output
        digests[core] = digest
    assert len(set(digests.values())) == 1, digests
