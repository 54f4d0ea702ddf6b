"""Bit-identical traces on any x86-64 CPU (issue 9, item 2).

Three things choose code by the CPU: OpenBLAS its kernels (``OPENBLAS_CORETYPE`` forces
one), numpy its SIMD loops (``NPY_DISABLE_CPU_FEATURES`` turns them off) and glibc's libm
its FMA variants (``GLIBC_TUNABLES=glibc.cpu.hwcaps=-FMA,...``).  Running the same thing
under each in subprocesses is running it on several CPUs.  One more configuration is a
host where the C per-step path is missing (``FLEXDRIVE_NATIVE=0``: the Python fallback).  Each test first shows that
the configurations really compute differently (a probe's bits part), then that the
controller's results do not:

* the default closed loop (``setpoint_load3``: both FMUs through the harness, mode 0:
  both identification experiments, the fits, then control) writes byte-identical CSVs;
* the identification's fits, called in process on the same records, return the same
  floats;
* :mod:`flexdrive_common.fixed_linalg` agrees with the LAPACK routines it replaces to
  rounding (so determinism did not cost accuracy).

The closed-loop runs are made once per session (:func:`kernel_runs`); `flexdrive
compare`'s tests at the end take two of them as a reference and its rerun.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from conftest import cores_per_worker, once_per_session
from flexdrive_common import fixed_linalg as fl

ROOT = Path(__file__).resolve().parent.parent


def _core_types() -> list[str]:
    """OpenBLAS core types this CPU can run: the generic SSE3 ones always, the AVX ones
    where the CPU has the instructions (a forced kernel the CPU lacks would crash)."""
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    kinds = ["Prescott", "Nehalem"]
    if "avx" in flags:
        kinds.append("Sandybridge")
    if {"avx2", "fma"} <= flags:
        kinds.append("Haswell")
    if "avx512f" in flags:
        kinds.append("SkylakeX")
    return kinds


def _configs() -> dict[str, dict[str, str]]:
    """Environments that make this machine compute as another CPU would: each OpenBLAS
    core type; numpy without its dispatched SIMD loops (as on a CPU without AVX2/AVX-512);
    glibc's libm without its FMA/AVX2 variants (as on a CPU without FMA)."""
    out = {k: {"OPENBLAS_CORETYPE": k} for k in _core_types()}
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    simd = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    if simd:
        out["numpy-baseline"] = {"NPY_DISABLE_CPU_FEATURES": " ".join(simd)}
    out["libm-no-fma"] = {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX512F"}
    # not a CPU but a host where the C per-step path cannot be compiled: its Python
    # fallback (flexdrive_common.native) must give the same bits
    out["python-fallback"] = {"FLEXDRIVE_NATIVE": "0"}
    return out


CONFIGS = _configs()
KERNELS = list(CONFIGS)

#: printed by every subprocess first: bits that depend on the BLAS kernel, on numpy's
#: SIMD loops and on libm's variant
_PROBE = """
import hashlib, math, numpy as np
_r = np.random.default_rng(5)
_A, _x = _r.standard_normal((13, 37)), _r.standard_normal(37)
_v = _r.uniform(-50.0, 50.0, 4000)
print("PROBE", hashlib.sha256((_A @ _x).tobytes() + np.convolve(_x, _x[:9]).tobytes()
                              + np.log(np.abs(_v)).tobytes() + np.exp(_v / 10).tobytes()
                              + repr([math.sin(t) for t in _v.tolist()]).encode()).hexdigest())
"""


def _env(kernel: str) -> dict[str, str]:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for name in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "GLIBC_TUNABLES", "OPENBLAS_VERBOSE",
                 "FLEXDRIVE_NATIVE"):
        env.pop(name, None)
    env.update(CONFIGS[kernel])
    return env


def _run_all(script: str, args: dict[str, list[str]] | None = None) -> dict[str, tuple[str, str]]:
    """Run ``python -c script *args[kernel]`` under every kernel, two at a time (the next
    starts as soon as one ends; one at a time where this test process has one core,
    conftest.py's ``cores_per_worker``); returns ``{kernel: (probe hash, rest of stdout)}``."""
    from concurrent.futures import ThreadPoolExecutor

    def one(k: str) -> tuple[str, str]:
        p = subprocess.Popen([sys.executable, "-c", _PROBE + script, *(args or {}).get(k, [])],
                             cwd=ROOT, env=_env(k), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        stdout, stderr = p.communicate(timeout=900)
        assert p.returncode == 0, f"{k}: {stderr[-3000:]}"
        first, _, rest = stdout.partition("\n")
        assert first.startswith("PROBE "), stdout[:200]
        return first.split()[1], rest

    with ThreadPoolExecutor(max_workers=min(2, cores_per_worker())) as pool:
        return dict(zip(KERNELS, pool.map(one, KERNELS)))


def _kernels_differ(results: dict[str, tuple[str, str]]) -> None:
    """Each configuration computes differently from every other (its probe's bits),
    or the comparison would show nothing."""
    probes = {k: v[0] for k, v in results.items()}
    same = [(a, b) for i, a in enumerate(probes) for b in list(probes)[i + 1:] if probes[a] == probes[b]]
    assert len(set(probes.values())) >= 2, f"{sorted(probes)} compute alike here"
    if same:  # e.g. two OpenBLAS core types that share kernels on this CPU
        print(f"configurations computing alike: {same}")


@pytest.fixture(scope="session")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Both FMUs built from this tree (not dist/: that may be stale while working), once
    per session (conftest.py's ``once_per_session``)."""
    def build(dest: Path) -> Path:
        subprocess.run([sys.executable, "-m", "harness.cli", "build", "--dest", str(dest)], cwd=ROOT,
                       check=True, capture_output=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        return dest

    return once_per_session(tmp_path_factory, "determinism_fmus", build)


_CLOSED_LOOP = """
import sys
from harness.cli import run
run(["run", "setpoint_load3", "--plant", sys.argv[1] + "/FlexibleDrive.fmu",
     "--controller", sys.argv[1] + "/SensorlessPID.fmu", "--out", sys.argv[2], "--no-progress"])
"""


@pytest.fixture(scope="session")
def kernel_runs(fmus: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[str, Path]]:
    """The default closed loop (``setpoint_load3`` on :func:`fmus`) run under every
    kernel, each in its own subprocess, once per session: ``{kernel: (probe hash, its
    setpoint_load3.csv)}``."""
    def run_all(dest: Path) -> dict[str, tuple[str, Path]]:
        res = _run_all(_CLOSED_LOOP, {k: [str(fmus), str(dest / k)] for k in KERNELS})
        return {k: (probe, dest / k / "setpoint_load3.csv") for k, (probe, _) in res.items()}

    return once_per_session(tmp_path_factory, "determinism_kernel_runs", run_all)


def test_closed_loop_bit_identical_across_kernels(kernel_runs: dict[str, tuple[str, Path]]) -> None:
    """mode 0 (identification and control, realistic sensors, 44 s): the same bytes."""
    _kernels_differ({k: (probe, "") for k, (probe, _) in kernel_runs.items()})
    traces = {k: csv.read_text() for k, (_, csv) in kernel_runs.items()}
    lines = [ln for ln in traces[KERNELS[0]].splitlines() if not ln.startswith("#")]
    head = lines[0].split(",")
    phase = [float(ln.split(",")[head.index('"controller.phase"')]) for ln in lines[1:]]
    assert len(phase) > 2000 and phase[-1] == 4.0  # the whole run, into control
    differ = [k for k in KERNELS if traces[k] != traces[KERNELS[0]]]
    assert not differ, f"traces under {differ} differ from {KERNELS[0]}'s"


_FITS = """
import hashlib, json
from sensorless.config import ControllerConfig
from sensorless.experiments import ActuatorExperiment, ChainExperiment
from sensorless.fits import fit_actuator, fit_chain
from sensorless.measurement import Measurement
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

cfg = ControllerConfig()
h = cfg.h
plant = FlexibleDriveModel(DriveParameters(encoder_cpr=8000, current_noise=2e-3,
                                           tau_coulomb=2e-4, seed=4))
meas = Measurement(cfg.measurement.g_dist, h)


def run(exp):
    y, u_prev = plant.outputs, 0.0
    while not exp.done:
        u = exp.step(meas.step(y.i_a, y.omega_m))
        y = plant.step(u_prev, 0.0, h)
        u_prev = u


e1 = ActuatorExperiment(cfg.drive)
run(e1)
act = fit_actuator(e1.records(), e1.plateaus, e1.J_total)
meas.set_actuator(cfg.drive.J_m_nom, act.k_t, *act.friction_coefficients)
e2 = ChainExperiment(cfg.drive, cfg.identification, act)
run(e2)
ch = fit_chain(e2.records(), e2.windows, e2.lines_w, cfg.drive, act, cfg.measurement.g_dist,
               e2.multisine)
print(json.dumps({"actuator": act.to_dict(), "chain": ch.to_dict(),
                  "records": hashlib.sha256(e2.records().omega_m.tobytes()).hexdigest()}))
"""


def test_identification_fits_identical_across_kernels() -> None:
    """Experiment 1 and 2 on the plain plant, then the fits, in process: every float
    of both estimates is the same under every kernel (the records are, so any
    difference would be the fits')."""
    res = _run_all(_FITS)
    _kernels_differ(res)
    fits = {k: json.loads(v[1]) for k, v in res.items()}
    first = fits[KERNELS[0]]
    assert 0.15 < first["chain"]["k_hat"] < 0.175  # a real identification (k = 0.1627)
    for k in KERNELS[1:]:
        assert fits[k]["records"] == first["records"]
        assert fits[k]["actuator"] == first["actuator"], k
        assert fits[k]["chain"] == first["chain"], k


# ------------------------------------------------------------------ accuracy of the replacements
def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def test_fixed_log_agrees_with_libm() -> None:
    """``fixed_math.log`` (the current-loop fit's bandwidth) within 3 ulp of libm's over
    15 decades and exact at 1; a non-positive argument refused."""
    from flexdrive_common import fixed_math
    rng = np.random.default_rng(2)
    for x in np.exp(rng.uniform(-17.0, 17.0, 20000)).tolist() + [0.005, 0.5, 0.995, 2.0]:
        want = math.log(x)
        assert abs(fixed_math.log(x) - want) <= 3 * math.ulp(want) + 1e-300, x
    assert fixed_math.log(1.0) == 0.0
    with pytest.raises(ValueError):
        fixed_math.log(0.0)


def test_fixed_linalg_agrees_with_lapack() -> None:
    """Each replacement against the LAPACK routine it replaces, on the controller's
    kind of matrices (a 3-load chain) and on random ones (seeded)."""
    from flexdrive_common.chain import chain_state_space
    from scipy.signal import cont2discrete

    rng = np.random.default_rng(9)
    A, G = chain_state_space(2.09e-5, (5.15e-4, 5.15e-4, 6.19e-4), 0.1627, 8.8e-6)
    for h in (1e-3, 2e-2):
        Phi, Gam = fl.zoh(A, G, h)
        E = sla.expm(np.block([[A * h, G * h], [np.zeros((2, 10))]]))
        assert _rel(Phi, E[:8, :8]) < 1e-14 and _rel(Gam, E[:8, 8:]) < 1e-13
    M = rng.standard_normal((12, 12))
    assert _rel(fl.expm(M), sla.expm(M)) < 1e-13
    assert _rel(fl.solve(M, np.eye(12)), np.linalg.inv(M)) < 1e-12
    Bf, Cf, Df = rng.standard_normal((12, 2)), rng.standard_normal((3, 12)), np.zeros((3, 2))
    got = fl.foh(-M @ M.T * 0.1, Bf, Cf, Df, 0.1)
    ref = cont2discrete((-M @ M.T * 0.1, Bf, Cf, Df), 0.1, method="foh")
    for g, r in zip(got, ref[:4]):
        assert _rel(g, r) < 1e-12
    # DARE: the chain's LQR (a lightly damped chain: the hard case) and a random one
    Phi, Gam = fl.zoh(A, G[:, :1], 1e-3)
    Q = np.diag(np.r_[np.ones(4) * 1e3, np.ones(4)])
    X, Xs = fl.dare(Phi, Gam, Q, np.eye(1)), sla.solve_discrete_are(Phi, Gam, Q, np.eye(1))
    assert _rel(X, Xs) < 1e-8
    Ar = rng.standard_normal((6, 6)) * 0.5
    Br, Sr = rng.standard_normal((6, 2)), rng.standard_normal((6, 2)) * 0.1
    Qr = np.eye(6)
    assert _rel(fl.dare(Ar, Br, Qr, np.eye(2), Sr), sla.solve_discrete_are(Ar, Br, Qr, np.eye(2), s=Sr)) < 1e-10
    S = rng.standard_normal((5, 5))
    S = S + S.T
    w, V = fl.symmetric_eig(S)
    assert np.allclose(w, np.linalg.eigh(S)[0], rtol=0, atol=1e-13)
    assert np.allclose(V.T @ V, np.eye(5), atol=1e-14) and np.allclose(S @ V, V * w, atol=1e-12)
    Al, yl = rng.standard_normal((200, 5)), rng.standard_normal(200)
    x, C = fl.lstsq(Al, yl)
    assert _rel(x, np.linalg.lstsq(Al, yl, rcond=None)[0]) < 1e-13
    assert _rel(C, np.linalg.inv(Al.T @ Al)) < 1e-12
    a, b = rng.standard_normal(7), rng.standard_normal(4)
    assert _rel(fl.polymul(a, b), np.convolve(a, b)) < 1e-15
    Mv, xv = rng.standard_normal((9, 11)), rng.standard_normal(11)
    assert _rel(np.array(fl.compile_matvec(Mv)(xv.tolist())), Mv @ xv) < 1e-14
    with pytest.raises(np.linalg.LinAlgError):
        fl.solve(np.ones((3, 3)), np.eye(3))
    with pytest.raises(np.linalg.LinAlgError):  # an unstabilisable mode on the unit circle
        fl.dare(np.diag([1.0, 0.5]), np.array([[0.0], [1.0]]), np.zeros((2, 2)), np.eye(1))


# ------------------------------------------------------------------ tubes that can fail (item 3)
@pytest.fixture(scope="module")
def default_loop(kernel_runs: dict[str, tuple[str, Path]]) -> tuple[Path, Path]:
    """The default closed loop's reference, regenerated here (not in tests/reference), and
    a rerun of it: two independent runs in subprocesses of the same command on the same
    FMUs.  They are two of :func:`kernel_runs` (the reference under the CPU's own best
    OpenBLAS kernel, the rerun under the generic one), as a reference made on one CPU and
    rerun on another would be; running the same command twice more in the default
    environment would only repeat them."""
    return kernel_runs[_core_types()[-1]][1], kernel_runs[KERNELS[0]][1]


def _write_changed(ref: Path, out: Path, change) -> Path:
    """``ref`` with ``change(traces, in_control)`` applied, written as a trace file."""
    from harness.recording import CsvTraceWriter, read_trace_info

    traces, partial = read_trace_info(ref)
    assert not partial
    control = traces["controller.phase"] == 4.0
    assert control.sum() > 100  # the run has a control phase to change
    change(traces, control)
    w = CsvTraceWriter(out)
    names = list(traces)
    w.begin(names)
    for row in zip(*(traces[n].tolist() for n in names)):
        w.write(list(row))
    w.close()
    return out


def _compare(capsys: pytest.CaptureFixture, run: Path, ref: Path) -> tuple[int, str]:
    from harness.cli import main

    capsys.readouterr()
    code = main(["compare", str(run), str(ref), "--scenario", "setpoint_load3"])
    return code, capsys.readouterr().out


DEG = np.pi / 180.0
REGRESSIONS = {
    "the command 20 % larger in control":
        lambda tr, c: tr["controller.i_ref"].__setitem__(c, 1.2 * tr["controller.i_ref"][c]),
    "the fed-back estimate 0.3 deg off in control":
        lambda tr, c: tr["controller.theta_hat[3]"].__setitem__(c, tr["controller.theta_hat[3]"][c] + 0.3 * DEG),
    "tau_ext_hat 0.3 mN m off":
        lambda tr, c: tr.__setitem__("controller.tau_ext_hat", tr["controller.tau_ext_hat"] + 3e-4),
    "load 3's true angle 0.03 deg off":
        lambda tr, c: tr.__setitem__("plant.theta[3]", tr["plant.theta[3]"] + 0.03 * DEG),
    "load 1's true angle 0.03 deg off in control":
        lambda tr, c: tr["plant.theta[1]"].__setitem__(c, tr["plant.theta[1]"][c] - 0.03 * DEG),
}


def test_compare_passes_a_rerun_and_catches_regressions(default_loop: tuple[Path, Path],
                                                        capsys: pytest.CaptureFixture,
                                                        tmp_path: Path) -> None:
    """`flexdrive compare` with the closed-loop profile: an untouched rerun passes (it is
    byte-identical), each regression the issue names fails, on the signal changed."""
    ref, rerun = default_loop
    assert rerun.read_bytes() == ref.read_bytes()
    code, out = _compare(capsys, rerun, ref)
    assert code == 0 and "19 of 19 signals inside" in out, out
    copy = _write_changed(ref, tmp_path / "copy.csv", lambda tr, c: None)
    assert _compare(capsys, copy, ref)[0] == 0  # rewriting alone changes nothing
    for i, (what, change) in enumerate(REGRESSIONS.items()):
        bad = _write_changed(ref, tmp_path / f"bad{i}.csv", change)
        code, out = _compare(capsys, bad, ref)
        assert code == 1 and "18 of 19 signals inside" in out, f"{what}: {out}"


def test_compare_names_other_package_versions(default_loop: tuple[Path, Path],
                                              capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    """The trace files record numpy's, scipy's, fmpy's and PythonFMU's versions; a
    comparison across other versions says so in its first line (and none otherwise)."""
    from harness.recording import package_versions, read_trace_versions

    ref, rerun = default_loop
    here = package_versions()
    assert read_trace_versions(ref) == here and set(here) == {"numpy", "scipy", "fmpy", "pythonfmu"}
    lines = rerun.read_text().split("\n")
    assert lines[0].startswith("# versions: numpy ") and lines[1].startswith('"time",')
    other = tmp_path / "other.csv"
    other.write_text("\n".join([lines[0].replace(f"numpy {here['numpy']}", "numpy 1.0.0")] + lines[1:]))
    code, out = _compare(capsys, other, ref)
    assert code == 0
    first = out.splitlines()[0]
    assert first.startswith("NOTE: made under other package versions") and \
        f"numpy {here['numpy']} -> 1.0.0" in first, out
    assert not _compare(capsys, rerun, ref)[1].startswith("NOTE")
