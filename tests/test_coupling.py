"""The co-simulation master (harness.coupling): timing against a plain Python loop
(the contract's one-step delay), reuse by reset, start values, failures and logging."""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest

from harness.coupling import CoSimulation, FmuUnit
from harness.errors import CoSimulationError, FmuLoadError, HarnessError, StartValueError
from harness.recording import CsvTraceWriter, MemoryTrace, read_trace_info
from harness_testfmu import build_pd_fmu
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

ROOT = Path(__file__).resolve().parent.parent
PLANT = ROOT / "dist" / "FlexibleDrive.fmu"
H = 1e-3


@pytest.fixture(scope="session")
def fmu_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fmu_cache")


@pytest.fixture(scope="session")
def pd_fmu() -> Path:
    """A contract-following motor PD controller FMU (not ours): tests/harness_testfmu.py."""
    return build_pd_fmu()


@pytest.fixture(scope="module")
def loop(pd_fmu: Path, fmu_cache: Path):
    with CoSimulation(PLANT, pd_fmu, cache_dir=fmu_cache) as sim:
        yield sim


@pytest.fixture(scope="module")
def plant_only(fmu_cache: Path):
    with CoSimulation(PLANT, cache_dir=fmu_cache) as sim:
        yield sim


def run(sim: CoSimulation, duration: float, **kw) -> dict[str, np.ndarray]:
    mem = MemoryTrace()
    sim.run(duration, H, sinks=[mem], progress=False, **kw)
    return mem.arrays()


def python_closed_loop(n: int, kp: float, kd: float, ref: float, params: DriveParameters):
    """INTERFACE.md's plain loop with the same PD: u_next = ctrl(y_k); y = plant.step(u_prev)."""
    plant = FlexibleDriveModel(params)
    y = plant.outputs
    theta_hat, u_prev = 0.0, 0.0
    rows = [(0.0, y.theta_m, y.theta[2], u_prev)]
    for k in range(n):
        theta_hat += y.omega_m * H
        u_next = kp * (ref - theta_hat) - kd * y.omega_m
        y = plant.step(u_prev, 0.0, H)
        u_prev = u_next
        rows.append(((k + 1) * H, y.theta_m, y.theta[2], u_prev))
    return np.array(rows)


def test_closed_loop_timing_equals_the_contract_loop(loop: CoSimulation) -> None:
    # The realistic sensors make the feedback depend on every sample's timing.
    plant = {"encoder_cpr": 8000, "current_noise": 2e-3, "tau_coulomb": 2e-4, "seed": 5}
    gains = {"kp": 0.5, "kd": 0.05, "theta_ref": 1.0}
    tr = run(loop, 2.0, plant_start=plant, controller_start=gains,
             record=["plant.theta_m", "plant.theta[3]", "controller.i_ref"])
    exp = python_closed_loop(2000, 0.5, 0.05, 1.0, DriveParameters(
        encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=5))
    # time from the step counter, exactly
    assert np.array_equal(tr["time"], np.arange(2001) * H)
    assert np.array_equal(tr["plant.theta_m"], exp[:, 1])
    assert np.array_equal(tr["plant.theta[3]"], exp[:, 2])
    # the row of t_k shows the command applied over [t_k, t_{k+1}]
    assert np.array_equal(tr["controller.i_ref"], exp[:, 3])
    assert tr["controller.i_ref"][0] == 0.0 and tr["plant.theta_m"][1] == 0.0
    # and the loop is not trivially at rest: the PD brings the motor to within half of
    # its 1 rad set-point in 2 s
    assert abs(tr["plant.theta_m"][-1] - 1.0) < 0.5


def test_plant_alone_with_external_inputs(plant_only: CoSimulation) -> None:
    def i_ref(t: float) -> float:
        return 0.05 * math.sin(3.0 * t) + 0.01

    def tau(t: float) -> float:
        return 1e-3 if t >= 0.3 else 0.0

    tr = run(plant_only, 0.6, inputs={"i_ref": i_ref, "plant.tau_ext": tau},
             record=["plant.theta[3]", "plant.tau_ext", "plant.i_ref"])
    m = FlexibleDriveModel(DriveParameters())
    th = [0.0] + [m.step(i_ref(k * H), tau(k * H), H).theta[2] for k in range(600)]
    assert np.array_equal(tr["plant.theta[3]"], np.array(th))
    # recorded inputs: the value held over [t_k, t_{k+1}]
    assert np.array_equal(tr["plant.i_ref"], [i_ref(k * H) for k in range(601)])
    assert tr["plant.tau_ext"][299] == 0.0 and tr["plant.tau_ext"][300] == 1e-3


def test_default_signals_are_every_output_prefixed(loop: CoSimulation) -> None:
    names = loop.default_signals()
    assert names[:2] == ["plant.i_a", "plant.omega_m"]
    assert "plant.theta[3]" in names and "plant.encoder_count" in names
    assert names[-2:] == ["controller.i_ref", "controller.theta_hat_m"]


def test_reset_and_rerun_equals_a_fresh_run(loop: CoSimulation, pd_fmu: Path, fmu_cache: Path) -> None:
    other = run(loop, 0.5, plant_start={"k": 0.12, "current_noise": 1e-3, "seed": 9},
                controller_start={"kp": 1.0})
    again = run(loop, 0.5, plant_start={"current_noise": 1e-3, "seed": 2})  # the rest: defaults
    with CoSimulation(PLANT, pd_fmu, cache_dir=fmu_cache) as fresh:
        first = run(fresh, 0.5, plant_start={"current_noise": 1e-3, "seed": 2})
    assert set(first) == set(again)
    for name in first:
        assert np.array_equal(first[name], again[name]), name
    assert not np.array_equal(other["plant.theta[1]"], first["plant.theta[1]"])


def test_start_values_by_name(plant_only: CoSimulation) -> None:
    with pytest.raises(StartValueError, match=r"'kk'.*near names: k"):
        plant_only.run(0.01, plant_start={"kk": 0.1}, progress=False)
    with pytest.raises(StartValueError, match="encoder_cpr is an Integer"):
        plant_only.run(0.01, plant_start={"encoder_cpr": 10.5}, progress=False)
    with pytest.raises(StartValueError, match="theta_m"):   # an output cannot be set
        plant_only.run(0.01, plant_start={"theta_m": 1.0}, progress=False)
    with pytest.raises(StartValueError, match="no controller"):
        plant_only.run(0.01, record=["controller.i_ref"], progress=False)
    with pytest.raises(HarnessError, match="whole number of steps"):
        plant_only.run(0.0105, progress=False)
    # Integer given as an integral float is fine; the instance still works afterwards
    tr = run(plant_only, 0.01, plant_start={"encoder_cpr": 8000.0}, record=["plant.omega_m"])
    assert len(tr["time"]) == 11


def test_closed_loop_refuses_an_input_on_the_command(loop: CoSimulation) -> None:
    with pytest.raises(HarnessError, match="driven by the controller"):
        loop.run(0.01, inputs={"i_ref": lambda t: 0.0}, progress=False)


def test_pair_not_following_the_contract(fmu_cache: Path) -> None:
    with pytest.raises(FmuLoadError, match="controller input i_a"):
        CoSimulation(PLANT, PLANT, cache_dir=fmu_cache)


def test_controller_failure_names_fmu_step_time_message(loop: CoSimulation, tmp_path: Path,
                                                        caplog: pytest.LogCaptureFixture) -> None:
    csv_path = tmp_path / "fail.csv"
    mem = MemoryTrace()
    with caplog.at_level(logging.ERROR, logger="harness.fmu"):
        with pytest.raises(CoSimulationError) as info:
            loop.run(1.0, controller_start={"fail_time": 0.3}, progress=False,
                     sinks=[mem, CsvTraceWriter(csv_path, flush_every=7)])
    err = info.value
    assert (err.role, err.step, err.time, err.status) == ("controller", 300, 0.3, 2)
    assert "refusing the step at t = 0.3" in err.fmu_message
    assert "step 300" in str(err) and "t = 0.3 s" in str(err) and "refusing" in str(err)
    # the FMU's message went to Python logging too
    assert any(r.name == "harness.fmu.controller" and "refusing" in r.getMessage()
               for r in caplog.records)
    # everything before the failing step is kept, marked partial: rows t_0 .. t_300
    assert not csv_path.exists()
    part, partial = read_trace_info(tmp_path / "fail.partial.csv")
    assert len(part["time"]) == 301 and part["time"][-1] == 0.3
    assert partial.startswith("partial trace: stopped at step 300 of 1000 (t = 0.3 s), last row "
                              "t = 0.3 s: controller FMU failed at step 300")
    assert len(mem.rows) == 301
    # the broken instance is replaced on the next run
    tr = run(loop, 0.05)
    assert len(tr["time"]) == 51


def test_nan_command_makes_the_plant_fail_with_its_message(loop: CoSimulation) -> None:
    mem = MemoryTrace()
    with pytest.raises(CoSimulationError) as info:
        loop.run(1.0, controller_start={"nan_time": 0.2}, sinks=[mem], progress=False)
    err = info.value
    # computed at t = 0.2, applied over [0.201, 0.202]: the plant refuses at step 201
    assert (err.role, err.step) == ("plant", 201)
    assert err.time == pytest.approx(0.201, abs=1e-15)
    assert "invalid input i_ref = nan" in err.fmu_message
    assert math.isnan(mem.arrays()["controller.i_ref"][-1])
    assert len(mem.rows) == 202


def test_messages_are_routed_to_the_right_fmu(loop: CoSimulation) -> None:
    # PythonFMU 0.7 hands every message to the callback registered last; the unit
    # routes by instance name, so each FMU's messages are its own. Both FMUs talk here:
    # the controller at every step, the plant when it refuses the NaN command.
    with pytest.raises(CoSimulationError) as info:
        loop.run(1.0, controller_start={"nan_time": 0.01, "chatty": 0.0}, progress=False)
    assert info.value.role == "plant" and info.value.step == 11
    ctrl, plant = list(loop.controller.messages), list(loop.plant.messages)
    # the controller logged its steps 0 .. 10 (the plant, stepped first, failed in step 11)
    assert [m.text for m in ctrl] == [f"HarnessTestPD: step at t = {k * H!r}" for k in range(11)]
    assert all(m.role == "controller" for m in ctrl)
    assert plant and all(m.role == "plant" and "HarnessTestPD" not in m.text for m in plant)
    assert any("invalid input i_ref = nan" in m.text for m in plant)


def test_extraction_is_cached_by_content(fmu_cache: Path) -> None:
    a = FmuUnit(PLANT, "plant", fmu_cache)
    b = FmuUnit(PLANT, "plant", fmu_cache)
    assert a.unzipdir == b.unzipdir and (a.unzipdir / "modelDescription.xml").is_file()


def test_failed_initialisation_is_reported_and_recovered(plant_only: CoSimulation, tmp_path: Path) -> None:
    csv_path = tmp_path / "init.csv"
    with pytest.raises(CoSimulationError) as info:
        plant_only.run(0.1, plant_start={"k": -1.0}, progress=False,
                       sinks=[CsvTraceWriter(csv_path)], record=["plant.theta_m"])
    err = info.value
    assert err.step is None and err.role == "plant" and "during initialisation" in str(err)
    assert "invalid parameter k = -1.0" in err.fmu_message and "\n" not in str(err)
    assert not csv_path.exists()      # header only, no stale rows, marked partial
    lines = (tmp_path / "init.partial.csv").read_text().split("\n")
    assert lines[0].startswith("# versions: ")  # the packages the trace was made with
    assert lines[1] == '"time","plant.theta_m"' and lines[3] == ""
    assert lines[2].startswith("# partial trace: stopped during initialisation")
    assert len(run(plant_only, 0.1, record=["plant.theta_m"])["time"]) == 101


def test_same_script_name_of_another_build_does_not_leak(n1_fmus: Path, fmu_cache: Path) -> None:
    """PythonFMU FMUs share this interpreter's sys.modules and bake build options into
    their script: a plant built for n = 1 loaded first must not turn the n = 3 plant
    into an n = 1 one.  (The n = 1 plant is the session's, conftest.py's ``n1_fmus``:
    ``flexdrive build --plant-n 1 ...``.)"""
    with CoSimulation(n1_fmus / "FlexibleDrive_n_loads1.fmu", cache_dir=fmu_cache) as one:
        tr1 = run(one, 0.05, plant_start={"seed": 3}, inputs={"i_ref": lambda t: 0.1})
        assert "plant.theta[1]" in tr1 and "plant.theta[2]" not in tr1
        with CoSimulation(PLANT, cache_dir=fmu_cache) as three:
            tr3 = run(three, 0.05, plant_start={"current_noise": 1e-3, "seed": 2},
                      inputs={"i_ref": lambda t: 0.1})
            tr1b = run(one, 0.05, plant_start={"seed": 3}, inputs={"i_ref": lambda t: 0.1})
    m = FlexibleDriveModel(DriveParameters(current_noise=1e-3, seed=2))
    th = [0.0] + [m.step(0.1, 0.0, H).theta[2] for _ in range(50)]
    assert np.array_equal(tr3["plant.theta[3]"], th)
    assert np.array_equal(tr1["plant.theta[1]"], tr1b["plant.theta[1]"])


@pytest.mark.skipif(not (ROOT / "dist" / "SensorlessPID.fmu").exists(), reason="controller not built")
def test_runs_the_projects_controller(fmu_cache: Path) -> None:
    with CoSimulation(PLANT, ROOT / "dist" / "SensorlessPID.fmu", cache_dir=fmu_cache) as sim:
        names = sim.default_signals()
        for n in ("controller.i_ref", "controller.theta_hat[3]", "controller.phase",
                  "controller.k_hat", "controller.tau_ext_hat"):
            assert n in names
        tr = run(sim, 0.3, controller_start={"mode": 2, "k_hat_start": 0.1627,
                                             "B_hat_start": 8.82e-6, "theta_ref": 0.5},
                 record=["plant.theta[3]", "controller.theta_hat[3]", "controller.phase"])
    assert len(tr["time"]) == 301 and np.all(np.isfinite(tr["controller.theta_hat[3]"]))
    assert set(np.unique(tr["controller.phase"])) <= {0.0, 4.0}


class _Watcher:
    """An observer that notes what the master tells it."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def setup(self, sim) -> None:
        self.calls.append(("setup",))

    def bind(self, n_steps: int) -> None:
        self.calls.append(("bind", n_steps))

    def observe(self, k: int, t: float) -> None:
        self.calls.append(("observe", k, t))

    def end(self, stop) -> None:
        self.calls.append(("end", stop))


def test_observers_see_every_step_and_how_the_run_ended(loop: CoSimulation) -> None:
    ok = _Watcher()
    loop.run(0.01, observers=[ok], progress=False, record=["plant.theta_m"])
    assert ok.calls == ([("setup",), ("bind", 10)] + [("observe", k, k * H) for k in range(11)]
                        + [("end", None)])
    bad = _Watcher()
    with pytest.raises(CoSimulationError):
        loop.run(1.0, observers=[bad], controller_start={"fail_time": 0.005}, progress=False)
    stop = bad.calls[-1][1]
    assert [c[1] for c in bad.calls if c[0] == "observe"] == list(range(6))   # t_0 .. t_5
    assert (stop.step, stop.time, stop.n_steps) == (5, 0.005, 1000)
    assert "controller FMU failed at step 5" in stop.reason and "refusing the step" in stop.reason
