"""dist/ClosedLoop.fmu (issue 23): the closed loop as one FMU, built by
fmu-manipulation-toolbox's container from dist/'s two FMUs.

- it validates (fmpy), exposes what docs/closed_loop_fmu.md says under those names and
  is what the build makes of dist/'s FMUs now, bit for bit (reproducible);
- a run of it in fmpy equals the harness's master on the two FMUs, bit for bit on every
  exposed output, for a scenario's start values and with a plant and a controller
  parameter set on it (which change the run);
- the C host (tests/closed_loop_host.c, one FMU, no Python in the process) runs it and
  gives the same numbers.

Every run is in a fresh process (:func:`in_child`): a PythonFMU FMU shares the host's
``sys.modules``.
"""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description

from test_hosts import (HOST_COMPILE, clean_env, extract, parse_rows, python3_wrapper,
                        python_dir, run_host)

ROOT = Path(__file__).resolve().parent.parent
DIST = ROOT / "dist"
CLOSED_LOOP = DIST / "ClosedLoop.fmu"
H = 1e-3
STEPS = 3000
#: the exposed outputs, and where each comes from in the harness's names
OUTPUTS = {**{f"theta[{i}]": f"plant.theta[{i}]" for i in (1, 2, 3)},
           **{f"theta_hat[{i}]": f"controller.theta_hat[{i}]" for i in (1, 2, 3)},
           **{n: f"controller.{n}" for n in ("i_ref", "phase", "fault", "k_hat", "B_hat",
                                             "tau_ext_hat")}}
#: a parameter of each FMU set on the container: a stiffer plant, control only (mode 2)
CHANGED = {"plant": {"k": 0.2}, "controller": {"mode": 2}}


def in_child(job: dict, out: Path) -> np.ndarray:
    """``job`` (:func:`_child`) in a fresh Python process; its rows, columns as OUTPUTS."""
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), json.dumps({**job, "out": str(out)})],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and out.exists(), proc.stderr[-3000:]
    return np.array(json.loads(out.read_text()), dtype=float)


def scenario_starts(name: str) -> dict[str, dict]:
    """A scenario's plant and controller start values as the harness gives them (its
    seed to the plant)."""
    from harness.coupling import CoSimulation
    from harness.runner import start_values
    from harness.scenarios import load_scenario

    with CoSimulation(DIST / "FlexibleDrive.fmu", DIST / "SensorlessPID.fmu") as sim:
        plant, controller = start_values(sim, load_scenario(name))
    return {"plant": plant, "controller": controller}


def container_sets(starts: dict[str, dict]) -> dict[str, object]:
    return {**{f"FlexibleDrive.{k}": v for k, v in starts["plant"].items()},
            **{f"SensorlessPID.{k}": v for k, v in starts["controller"].items()}}


def _child(job: dict) -> list[list[float]]:
    if job["kind"] == "container":
        from fmpy.fmi2 import FMU2Slave

        unzipdir = job["unzipdir"]
        md = read_model_description(unzipdir)
        vs = {v.name: v for v in md.modelVariables}
        s = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="loop")
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        for name, value in job["sets"].items():
            v = vs[name]
            if v.type == "Integer":
                s.setInteger([v.valueReference], [int(value)])
            else:
                s.setReal([v.valueReference], [float(value)])
        s.enterInitializationMode()
        s.exitInitializationMode()
        getters = {"Integer": s.getInteger, "Boolean": s.getBoolean, "Real": s.getReal}
        rows = []
        for k in range(job["steps"] + 1):
            rows.append([float(getters[vs[n].type]([vs[n].valueReference])[0]) for n in OUTPUTS])
            if k == job["steps"]:
                break
            s.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
        s.terminate()
        s.freeInstance()
        return rows
    from harness.coupling import CoSimulation
    from harness.recording import MemoryTrace

    trace = MemoryTrace()
    with CoSimulation(DIST / "FlexibleDrive.fmu", DIST / "SensorlessPID.fmu") as sim:
        sim.run(job["steps"] * H, plant_start=job["plant"], controller_start=job["controller"],
                record=list(OUTPUTS.values()), sinks=[trace], progress=False)
    arrays = trace.arrays()
    return np.column_stack([np.asarray(arrays[s], dtype=float) for s in OUTPUTS.values()]).tolist()


if __name__ == "__main__":  # the child of in_child (run as a script: the tree's packages first)
    sys.path.insert(0, str(ROOT))
    _job = json.loads(sys.argv[1])
    Path(_job["out"]).write_text(json.dumps(_child(_job)))


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("closed_loop")


@pytest.fixture(scope="module")
def unzipped(work: Path) -> Path:
    return extract(CLOSED_LOOP, work / "ClosedLoop")


@pytest.fixture(scope="module")
def runs(work: Path, unzipped: Path) -> dict[str, np.ndarray]:
    """The scenario setpoint_load3 (mode 0, realistic sensors) for 3 s and the same with
    CHANGED, each through the container and through the harness."""
    base = scenario_starts("setpoint_load3")
    changed = {role: {**base[role], **CHANGED[role]} for role in base}
    out = {}
    for label, starts in (("base", base), ("changed", changed)):
        out[f"container_{label}"] = in_child({"kind": "container", "unzipdir": str(unzipped),
                                              "sets": container_sets(starts), "steps": STEPS},
                                             work / f"container_{label}.json")
        out[f"harness_{label}"] = in_child({"kind": "harness", **starts, "steps": STEPS},
                                           work / f"harness_{label}.json")
    return out


# ---------------------------------------------------------------- what it is
def test_validates() -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(CLOSED_LOOP)) == []


def test_exposes_the_documented_variables() -> None:
    """Every parameter of both FMUs under ``<FMU>.<name>`` with its unit and default,
    ``tau_ext`` as the one input, the plotted outputs under their own names."""
    loop = {v.name: v for v in read_model_description(str(CLOSED_LOOP)).modelVariables}
    expected_params = {}
    for fmu in ("FlexibleDrive", "SensorlessPID"):
        for v in read_model_description(str(DIST / f"{fmu}.fmu")).modelVariables:
            if v.causality == "parameter":
                expected_params[f"{fmu}.{v.name}"] = v
    params = {n: v for n, v in loop.items() if v.causality == "parameter"}
    assert sorted(params) == sorted(expected_params)
    for name, v in expected_params.items():
        assert (params[name].type, params[name].unit, params[name].start) == (v.type, v.unit, v.start), name
    assert "FlexibleDrive.k" in params and "SensorlessPID.mode" in params
    assert [n for n, v in loop.items() if v.causality == "input"] == ["tau_ext"]
    assert sorted(n for n, v in loop.items() if v.causality == "output") == sorted(OUTPUTS)
    assert loop["theta[3]"].unit == "rad" and loop["fault"].type == "Boolean"


def test_is_what_the_build_makes_of_dist_now(tmp_path: Path) -> None:
    """Rebuilt from dist/'s FMUs, twice: the same bytes as the committed file."""
    from harness.build import write_fmu
    from harness.closed_loop_fmu import closed_loop_members

    builds = []
    for k in range(2):
        path = tmp_path / f"{k}" / "ClosedLoop.fmu"
        write_fmu(closed_loop_members(DIST / "FlexibleDrive.fmu", DIST / "SensorlessPID.fmu"), path)
        builds.append(path.read_bytes())
    assert builds[0] == builds[1], "two builds differ"
    assert builds[0] == CLOSED_LOOP.read_bytes(), "dist/ClosedLoop.fmu is stale: run `flexdrive build`"
    with zipfile.ZipFile(CLOSED_LOOP) as zf:
        names = zf.namelist()
        page = zf.read("documentation/index.html").decode()
        md = zf.read("modelDescription.xml").decode()
    assert "documentation/index.html" in names and "binaries/linux64/ClosedLoop.so" in names
    assert "FlexibleDrive.k" in page and "SensorlessPID.mode" in page and "theta_hat[3]" in page
    assert "generationDateAndTime" not in md


# ---------------------------------------------------------------- its runs
def test_run_equals_the_harness_bit_for_bit(runs: dict[str, np.ndarray]) -> None:
    a, b = runs["container_base"], runs["harness_base"]
    assert a.shape == b.shape == (STEPS + 1, len(OUTPUTS))
    for j, name in enumerate(OUTPUTS):
        np.testing.assert_array_equal(a[:, j], b[:, j], err_msg=name)
    theta3 = a[:, list(OUTPUTS).index("theta[3]")]
    assert np.ptp(theta3) > 0.1  # experiment 1 turned the loads


def test_parameters_set_on_it_change_the_run_as_in_the_harness(runs: dict[str, np.ndarray]) -> None:
    a, b = runs["container_changed"], runs["harness_changed"]
    for j, name in enumerate(OUTPUTS):
        np.testing.assert_array_equal(a[:, j], b[:, j], err_msg=name)
    phase = list(OUTPUTS).index("phase")
    assert set(runs["container_base"][1:, phase]) == {1}   # mode 0: experiment 1
    assert set(a[1:, phase]) == {4}                         # mode 2: control
    # the loads move otherwise
    assert not np.array_equal(a[:, 0], runs["container_base"][:, 0])


def test_c_host_runs_it_like_fmpy(work: Path, unzipped: Path, runs: dict[str, np.ndarray]) -> None:
    """tests/closed_loop_host.c with the one FMU (no Python in the process: the embedded
    FMUs' loaders start one, python3 from PATH), the changed run: the same numbers."""
    build = work / "host_build"
    (build / "tests").mkdir(parents=True)
    (build / "tests" / "closed_loop_host.c").write_text((ROOT / "tests" / "closed_loop_host.c").read_text())
    bin_dir = python3_wrapper(build / "bin")
    proc = subprocess.run(["bash", "-c", HOST_COMPILE + " -Wall -Wextra -Werror"], cwd=build,
                          env={**clean_env([str(bin_dir), "/usr/bin", "/bin"])}, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    host = build / "closed_loop_host"
    vs = {v.name: v for v in read_model_description(str(unzipped)).modelVariables}
    starts = scenario_starts("setpoint_load3")
    sets = container_sets({role: {**starts[role], **CHANGED[role]} for role in starts})
    args = [str(STEPS), repr(H), str(unzipped), "ClosedLoop", read_model_description(str(unzipped)).guid, "-"]
    for name, value in sets.items():
        kind = "i" if vs[name].type == "Integer" else "r"
        args.append(f"set:a:{kind}:{vs[name].valueReference}:{value!r}")
    shown = ["theta[3]", "theta_hat[3]", "i_ref", "phase"]
    for name in shown:
        args.append(f"out:a:{'i' if vs[name].type == 'Integer' else 'r'}:{vs[name].valueReference}")
    proc = run_host(host, args, clean_env([python_dir(), "/usr/bin", "/bin"]), log=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "FlexibleDrive.fmu: Python: " in proc.stderr, proc.stderr[-2000:]
    rows = parse_rows(proc.stdout)
    expected = runs["container_changed"][:, [list(OUTPUTS).index(n) for n in shown]]
    np.testing.assert_array_equal(rows[:, 0], np.arange(STEPS + 1) * H)
    np.testing.assert_array_equal(rows[:, 1:], expected)


#: the README's command for the closed-loop FMU (its stop time left out: run shorter here)
README_COMMAND = "fmpy simulate dist/ClosedLoop.fmu --output-interval 1e-2"


def test_readme_fmpy_command_steps_it_on_10_ms(work: Path, unzipped: Path) -> None:
    """The README's fmpy command (10 ms steps, 2 s): the container steps its FMUs on 1 ms
    inside, so every 10th row of a 1 ms run, as fmpy prints it."""
    import csv

    from test_hosts import FMPY_SCRIPT, _readme_hosts_section

    assert README_COMMAND in _readme_hosts_section()
    out = work / "readme_closed_loop.csv"
    cmd = README_COMMAND.split()[1:] + ["--stop-time", "2", "--output-file", str(out)]
    proc = subprocess.run([sys.executable, "-c", FMPY_SCRIPT, *cmd], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    fine = in_child({"kind": "container", "unzipdir": str(unzipped), "sets": {}, "steps": 2000},
                    work / "container_default.json")
    assert len(rows) == 201
    for name in ("theta[3]", "i_ref", "theta_hat[3]"):
        got = np.array([float(r[name]) for r in rows])
        np.testing.assert_allclose(got[1:], fine[10::10, list(OUTPUTS).index(name)], rtol=1e-15,
                                   atol=0, err_msg=name)
    assert np.ptp([float(r["theta[3]"]) for r in rows]) > 0.1
