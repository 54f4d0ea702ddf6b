"""dist/ClosedLoop.ssp: its SystemStructure.ssd follows the contract and points at
today's dist/ FMUs, and an importer nobody here wrote (libcosim, through libcosimpy)
runs it as it is, giving the same closed loop as the project's own master.

libcosim notes (measured with libcosimpy 0.0.6):

- it takes the step size from the SSD's OSP ``FixedStepAlgorithm`` annotation (no step
  argument given here);
- it keeps time as integer nanoseconds and hands ``fmi2DoStep`` the step
  ``t_{k+1} - t_k`` of the two times converted to seconds (``ns / 1e9``), so the step
  size wanders by a few ulps around 1e-3 (0.0009999999999999974 ...
  0.0010000000000000009); the plant integrates over the step it is given, the
  controller refuses only steps off by more than 1e-9 relative;
- its fixed-step algorithm is Jacobi like ``harness.coupling``: both FMUs step from t_k
  on the values exchanged at t_k, so the command reaches the plant one step later;
- libcosimpy's ``time_series_real_samples`` trims its answer by counting step numbers
  equal to 0, so read from step 0 it drops the last sample (and the step-0 sample
  alone comes back empty): read step 0 with ``sample_count=2``, the rest from step 1;
- libcosim calls the FMUs from its own worker thread: the PythonFMU binary takes the
  GIL per call and ctypes releases it while ``cosim_execution_step`` runs, so the
  Python FMUs run in a Python host's process; here that process is a child (see
  :func:`run_libcosim`).
"""
from __future__ import annotations

import io
import json
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest
from fmpy import read_model_description

from sensorless.config import ControllerConfig
from sensorless.supervisor import SensorlessController
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

ROOT = Path(__file__).resolve().parent.parent
DIST = ROOT / "dist"
SSP = DIST / "ClosedLoop.ssp"
NS = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
      "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
      "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations"}
CONTRACT_CONNECTIONS = {("FlexibleDrive", "i_a", "SensorlessPID", "i_a"),
                        ("FlexibleDrive", "omega_m", "SensorlessPID", "omega_m"),
                        ("SensorlessPID", "i_ref", "FlexibleDrive", "i_ref")}
H = 1e-3
REALISTIC = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=11)
CONTROLLER = {"mode": 2}
SIGNALS = ("FlexibleDrive.theta[3]", "SensorlessPID.i_ref", "SensorlessPID.theta_hat[3]",
           "FlexibleDrive.i_a", "FlexibleDrive.omega_m")


@pytest.fixture(scope="module")
def ssp() -> dict[str, bytes]:
    assert SSP.exists(), f"{SSP} is missing: run `flexdrive build`"
    with zipfile.ZipFile(SSP) as zf:
        return {i.filename: zf.read(i) for i in zf.infolist() if not i.is_dir()}


@pytest.fixture(scope="module")
def ssd(ssp: dict[str, bytes]) -> ET.Element:
    return ET.fromstring(ssp["SystemStructure.ssd"])


# ---------------------------------------------------------------- the SSD itself
def test_ssd_references_todays_fmus(ssp: dict[str, bytes], ssd: ET.Element) -> None:
    assert ssd.tag == f"{{{NS['ssd']}}}SystemStructureDescription"
    assert ssd.get("version") == "1.0"
    comps = ssd.findall("ssd:System/ssd:Elements/ssd:Component", NS)
    sources = {c.get("name"): c.get("source") for c in comps}
    assert sources == {"FlexibleDrive": "resources/FlexibleDrive.fmu",
                       "SensorlessPID": "resources/SensorlessPID.fmu"}
    assert all(c.get("type") == "application/x-fmu-sharedlibrary" for c in comps)
    for name, src in sources.items():
        assert ssp[src] == (DIST / f"{name}.fmu").read_bytes(), \
            f"{src} in ClosedLoop.ssp is stale against dist/{name}.fmu: run `flexdrive build`"
    assert set(ssp) == {"SystemStructure.ssd", *sources.values()}
    # and the SSD is what the build writes for these FMUs now
    from harness.build import ssp_members

    assert ssp_members(DIST / "FlexibleDrive.fmu", DIST / "SensorlessPID.fmu") == ssp


def test_ssd_connections_step_size_and_units(ssp: dict[str, bytes], ssd: ET.Element) -> None:
    conns = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"),
              c.get("endConnector"))
             for c in ssd.findall("ssd:System/ssd:Connections/ssd:Connection", NS)}
    assert conns == CONTRACT_CONNECTIONS
    algo = ssd.findall("ssd:DefaultExperiment/ssd:Annotations/ssc:Annotation"
                       "[@type='com.opensimulationplatform']/osp:Algorithm/"
                       "osp:FixedStepAlgorithm", NS)
    assert len(algo) == 1 and float(algo[0].get("baseStepSize")) == 0.001
    exp = ssd.find("ssd:DefaultExperiment", NS)
    assert float(exp.get("startTime")) == 0.0 and float(exp.get("stopTime")) > 0.0

    defined = {}
    for u in ssd.findall("ssd:Units/ssc:Unit", NS):
        (base,) = u.findall("ssc:BaseUnit", NS)
        defined[u.get("name")] = {k: int(v) for k, v in base.attrib.items()}
    connectors: dict[tuple[str, str], tuple[str, str, str | None]] = {}
    for comp in ssd.findall("ssd:System/ssd:Elements/ssd:Component", NS):
        name = comp.get("name")
        md = read_model_description(io.BytesIO(ssp[comp.get("source")]))
        fmu_vars = {v.name: v for v in md.modelVariables}
        fmu_units = {u.name: u.baseUnit for u in md.unitDefinitions}
        for c in comp.findall("ssd:Connectors/ssd:Connector", NS):
            (typ,) = list(c)
            unit = typ.get("unit")
            kind = typ.tag.split("}")[1]
            connectors[(name, c.get("name"))] = (c.get("kind"), kind, unit)
            v = fmu_vars.get(c.get("name"))
            assert v is not None, f"connector {name}.{c.get('name')} is no FMU variable"
            assert (v.causality, v.type, v.unit) == (c.get("kind"), kind, unit), c.get("name")
            if unit is not None:
                assert unit in defined, f"unit {unit} of {name}.{c.get('name')} undefined"
                b = fmu_units[unit]
                fmu_exp = {k: getattr(b, k) for k in ("kg", "m", "s", "A", "K", "mol", "cd", "rad")
                           if getattr(b, k)}
                assert defined[unit] == fmu_exp, unit
        # every input, output and parameter of the FMU is a connector
        assert {n for n, v in fmu_vars.items() if v.causality in ("input", "output", "parameter")} \
            == {c for (e, c) in connectors if e == name}
    for a, va, b, vb in CONTRACT_CONNECTIONS:
        assert connectors[(a, va)][:2] == ("output", "Real"), (a, va)
        assert connectors[(b, vb)][:2] == ("input", "Real"), (b, vb)
        assert connectors[(a, va)][2] == connectors[(b, vb)][2], (va, vb)  # same unit
    assert set(defined) == {u for (_, _, u) in connectors.values() if u is not None}


# ---------------------------------------------------------------- a second importer
def libcosim_step_sizes(n: int, h_ns: int = 1_000_000) -> list[float]:
    """The steps libcosim hands fmi2DoStep: the difference of the integer-nanosecond
    times converted to seconds (``std::chrono::duration<double>``: ns / 1e9)."""
    return [((k + 1) * h_ns) / 1e9 - (k * h_ns) / 1e9 for k in range(n)]


def run_libcosim(plant_start: dict[str, float | int], n_steps: int) -> dict[str, np.ndarray]:
    """ClosedLoop.ssp run by libcosim for ``n_steps``, plant start values
    ``plant_start``, controller :data:`CONTROLLER`.  Returns the signals at
    t_0 .. t_N (row k: the sample after step k).

    Runs in a child process (this file as a script), so that the second importer's
    run does not depend on what this process did before.

    Known problem: when libcosim stepped the two FMUs in parallel on its worker
    threads, now and then the process died of heap corruption (glibc "corrupted
    double-linked list", SIGABRT inside ``cosim_execution_step``): seen in 2 of 6
    in-process runs after the FMPy tests and in 2 of about 16 child runs during a
    loaded full run.  The SSP now asks for one worker thread (``numWorkerThreads="1"``
    in its OSP annotation; no crash in 16 loaded child runs since), but the root cause
    in the PythonFMU wrapper is not proven: a child killed by a signal is still retried
    (at most twice) with a warning that carries its stderr; any other failure fails the
    test at once."""
    import warnings

    pytest.importorskip("libcosimpy", reason="pip install libcosimpy (test extra)")
    job_plant = dict(plant_start)
    for attempt in range(3):
        with tempfile.TemporaryDirectory(prefix="flexdrive_libcosim_") as tmp:
            out = Path(tmp) / "trace.json"
            job = {"plant": job_plant, "n_steps": n_steps, "out": str(out)}
            proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), json.dumps(job)],
                                  cwd=ROOT, capture_output=True, text=True, timeout=300)
            if proc.returncode == 0 and out.exists():
                data = json.loads(out.read_text())
                return {sig: np.array(v, dtype=float) for sig, v in data.items()}
        tail = "\n".join(line for line in proc.stderr.splitlines()
                         if "[debug]" not in line)[-2000:]
        if proc.returncode >= 0 or attempt == 2:
            pytest.fail(f"libcosim child failed (exit {proc.returncode}, attempt {attempt + 1}):"
                        f"\n{tail}")
        warnings.warn(f"libcosim child killed by signal {-proc.returncode} (attempt "
                      f"{attempt + 1}; known intermittent crash, see run_libcosim): {tail[-500:]}")
    raise AssertionError("unreachable")


def _libcosim_child(plant_start: dict[str, float | int], n_steps: int) -> dict[str, list[float]]:
    """The libcosim run itself (in the child process)."""
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.WARNING)
    ex = CosimExecution.from_ssp_file(str(SSP))  # step size from the OSP annotation
    index = {s.name.decode(): s.index for s in ex.slave_infos()}
    assert set(index) == {"FlexibleDrive", "SensorlessPID"}
    refs = {name: {v.name.decode(): v.reference for v in ex.slave_variables(i)}
            for name, i in index.items()}
    md = {name: {v.name: v for v in read_model_description(str(DIST / f"{name}.fmu")).modelVariables}
          for name in index}
    for comp, values in (("FlexibleDrive", plant_start), ("SensorlessPID", CONTROLLER)):
        for var, value in values.items():
            assert refs[comp][var] == md[comp][var].valueReference
            if md[comp][var].type == "Integer":
                assert ex.integer_initial_value(index[comp], refs[comp][var], int(value))
            else:
                assert ex.real_initial_value(index[comp], refs[comp][var], float(value))
    obs = CosimObserver.create_time_series()
    ex.add_observer(obs)
    where = {}
    for sig in SIGNALS:
        comp, var = sig.split(".", 1)
        where[sig] = (index[comp], refs[comp][var])
        assert obs.start_time_series(*where[sig], CosimVariableType.REAL)
    phase_at = (index["SensorlessPID"], refs["SensorlessPID"]["phase"])
    assert obs.start_time_series(*phase_at, CosimVariableType.INTEGER)
    assert ex.step(n_steps)
    assert ex.status().current_time == n_steps * 1_000_000  # ns: the annotation's 1 ms step
    out = {}
    for sig, (s, r) in {**where, "SensorlessPID.phase": phase_at}.items():
        read = obs.time_series_integer_samples if sig.endswith("phase") else obs.time_series_real_samples
        _, steps0, v0 = read(s, r, from_step=0, sample_count=2)  # only step 0 survives
        _, steps, v = read(s, r, from_step=1, sample_count=n_steps)
        assert list(steps0) + list(steps) == list(range(n_steps + 1)), sig
        out[sig] = [float(x) for x in list(v0) + list(v)]
    return out


@pytest.fixture(scope="module")
def libcosim_run() -> dict[str, np.ndarray]:
    """3 s of the realistic plant (8000-count encoder, current noise, Coulomb friction)."""
    return run_libcosim(REALISTIC, 3000)


def plain_loop(n_steps: int, step_sizes: list[float],
               plant_start: dict[str, float | int] = REALISTIC) -> dict[str, np.ndarray]:
    """The same closed loop with the plain models (Jacobi, one-step delay)."""
    plant = FlexibleDriveModel(DriveParameters(**plant_start))
    ctrl = SensorlessController(ControllerConfig.from_parameters(CONTROLLER))
    y, o = plant.outputs, ctrl.out  # t_0: nothing has stepped yet
    rows = [[y.theta[2], o.i_ref, o.theta_hat[2], y.i_a, y.omega_m, o.phase]]
    u = 0.0
    for k in range(n_steps):
        o = ctrl.step(y.i_a, y.omega_m)
        u_next = o.i_ref
        y = plant.step(u, 0.0, step_sizes[k])
        u = u_next
        rows.append([y.theta[2], o.i_ref, o.theta_hat[2], y.i_a, y.omega_m, o.phase])
    a = np.array(rows)
    return {sig: a[:, j] for j, sig in enumerate(SIGNALS + ("SensorlessPID.phase",))}


def harness_run(plant_start: dict[str, float | int], n_steps: int) -> dict[str, np.ndarray]:
    """The project's own master on the same pair and start values (exactly h = 1e-3)."""
    from harness.coupling import CoSimulation
    from harness.recording import MemoryTrace

    names = {sig: ("plant." if sig.startswith("Flex") else "controller.") + sig.split(".", 1)[1]
             for sig in SIGNALS + ("SensorlessPID.phase",)}
    trace = MemoryTrace()
    with CoSimulation(DIST / "FlexibleDrive.fmu", DIST / "SensorlessPID.fmu") as sim:
        sim.run(n_steps * H, plant_start=plant_start, controller_start=CONTROLLER,
                record=list(names.values()), sinks=[trace], progress=False)
    arrays = trace.arrays()
    return {sig: np.asarray(arrays[name], dtype=float) for sig, name in names.items()}


def test_libcosim_runs_the_ssp_like_the_plain_loop(libcosim_run: dict[str, np.ndarray]) -> None:
    """Bit for bit, once the plant is given libcosim's own step sizes: the coupling
    order (Jacobi, one-step delay, initial exchange) is the same."""
    N = len(libcosim_run["SensorlessPID.i_ref"]) - 1
    ref = plain_loop(N, libcosim_step_sizes(N))
    for sig, values in ref.items():
        np.testing.assert_array_equal(libcosim_run[sig], values, err_msg=sig)
    assert np.all(libcosim_run["SensorlessPID.phase"] == 4)  # control (mode 2) throughout
    # the run is not trivial: the loads moved towards the set-point
    assert np.max(np.abs(libcosim_run["FlexibleDrive.theta[3]"])) > 0.5


def test_libcosim_vs_harness_master_realistic(libcosim_run: dict[str, np.ndarray]) -> None:
    """The harness's master gives every step exactly h = 1e-3 and equals the plain loop
    with those steps bit for bit; libcosim equals the plain loop with its own steps
    (above).  The traces are identical up to the first step whose size differs; the
    true states then differ by ~1e-28 rad, but the motor starts exactly on an encoder
    count edge, so a count flips a few steps later and from there on the two runs are
    two realisations of a quantised closed loop (measured over 3 s, with the control
    tuning of the day: i_ref about 0.1 A, theta_hat[3] about 0.02 rad, the true
    theta[3] about 1e-3 rad apart; printed with -s): no tolerance bounds that, the
    explanation does, and it is asserted: identical, then < 1e-9 until the first
    count difference."""
    N = len(libcosim_run["SensorlessPID.i_ref"]) - 1
    ours = harness_run(REALISTIC, N)
    exact = plain_loop(N, [H] * N)
    for sig in exact:
        np.testing.assert_array_equal(ours[sig], exact[sig], err_msg=f"harness vs plain: {sig}")
    hs = libcosim_step_sizes(N)
    first_off = next(k for k, h in enumerate(hs) if h != H)
    count_diff = libcosim_run["FlexibleDrive.omega_m"] != ours["FlexibleDrive.omega_m"]
    first_count = int(np.argmax(count_diff)) if count_diff.any() else N + 1
    worst = {}
    for sig in SIGNALS:
        a, b = libcosim_run[sig], ours[sig]
        assert a.shape == b.shape == (N + 1,)
        # identical rows up to and including the step that first ran on another size
        np.testing.assert_array_equal(a[:first_off + 1], b[:first_off + 1], err_msg=sig)
        # then rounding-level only, until the encoder reports another count
        assert np.max(np.abs(a[:first_count] - b[:first_count]), initial=0.0) < 1e-9, sig
        worst[sig] = float(np.max(np.abs(a - b)))
    print(f"libcosim vs harness (realistic plant, {N} steps): identical to step {first_off}, "
          f"first count difference at step {first_count}, max |difference|:", worst)


def test_libcosim_vs_harness_master_ideal_encoder() -> None:
    """Without quantisation (ideal encoder; current noise and Coulomb friction kept) the
    step-size jitter (<= 4 ulp of 1e-3, 1e-15 relative) stays at rounding level:
    measured < 1e-11 over 2 s; bounded here by 1e-9 (rad, rad/s, A)."""
    plant = {**REALISTIC, "encoder_cpr": 0}
    N = 2000
    lib = run_libcosim(plant, N)
    np.testing.assert_array_equal(lib["SensorlessPID.i_ref"],
                                  plain_loop(N, libcosim_step_sizes(N), plant)["SensorlessPID.i_ref"])
    ours = harness_run(plant, N)
    worst = {sig: float(np.max(np.abs(lib[sig] - ours[sig]))) for sig in SIGNALS}
    print(f"libcosim vs harness (ideal encoder, {N} steps), max |difference|:", worst)
    assert all(w < 1e-9 for w in worst.values()), worst
    assert any(w > 0.0 for w in worst.values())  # the jitter is real, the test not a no-op


if __name__ == "__main__":  # the libcosim child of run_libcosim
    _job = json.loads(sys.argv[1])
    Path(_job["out"]).write_text(json.dumps(_libcosim_child(_job["plant"], _job["n_steps"])))
