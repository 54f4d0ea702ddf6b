"""The FMUs in hosts that are not Python (issue 8), and what a host needs.

- a C host of the project's own (tests/closed_loop_host.c, compiled here with gcc) that
  dlopens each FMU's binary RTLD_LOCAL, as FMI Library and the Modelica tools do, runs
  the closed loop in a clean environment (no LD_PRELOAD, no PYTHONPATH) and equals the
  same loop in fmpy bit for bit;
- the loader's choice of interpreter ($FLEXDRIVE_PYTHON, the python a user's build
  recorded, python3 on PATH; the committed dist/ records none; a venv's site-packages) and its loud failures (no interpreter, no numpy): a
  message through the FMI logger and on stderr, fmi2Instantiate NULL, no crash;
- ecos (a C++ engine, PyPI ecospy) on dist/ClosedLoop.ssp against the harness;
- fmpy's command line with its defaults, and the README's host commands verbatim;
- documentation/index.html against the model description.

ecos 0.7.2 notes (measured): its CSV writes every value with ``std::to_string``, i.e.
``%f`` (6 decimals), so its trace is compared as printed; when an instantiation returns
NULL it neither stops nor crashes now (fmi2FreeInstance(NULL) is safe, every other call
on the missing instance returns fmi2Error), but it ignores those statuses, writes a CSV
of zeros and exits 0: the FMU's message on stderr is the only sign.  The wheel's
``ecos`` executable lacks its run bit, so it is copied and made executable here.
"""
from __future__ import annotations

import csv
import importlib.metadata
import json
import importlib.util
import os
import re
import shlex
import shutil
import stat
import subprocess
import sys
import zipfile
from html.parser import HTMLParser
from xml.etree import ElementTree as ET
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave

ROOT = Path(__file__).resolve().parent.parent
DIST = ROOT / "dist"
HOST_SOURCE = ROOT / "tests" / "closed_loop_host.c"
H = 1e-3
REALISTIC = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=11)
CONTROLLER = {"mode": 2}
#: recorded in every row: (FMU, variable)
OUTS = (("FlexibleDrive", "theta[3]"), ("FlexibleDrive", "i_a"), ("FlexibleDrive", "omega_m"),
        ("SensorlessPID", "i_ref"), ("SensorlessPID", "theta_hat[3]"), ("SensorlessPID", "phase"))
#: the contract's coupling (INTERFACE.md)
LINKS = (("FlexibleDrive", "i_a", "SensorlessPID", "i_a"),
         ("FlexibleDrive", "omega_m", "SensorlessPID", "omega_m"),
         ("SensorlessPID", "i_ref", "FlexibleDrive", "i_ref"))
NAMES = ("FlexibleDrive", "SensorlessPID")
STEPS = 3000


# ---------------------------------------------------------------- fixtures and helpers
@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("hosts")


#: the README's command that compiles the C host (run from the repository's root)
HOST_COMPILE = ("gcc -O2 -I\"$(python3 -c 'import fmpy, os; print(os.path.dirname(fmpy.__file__))')/c-code\" "
                "-o closed_loop_host tests/closed_loop_host.c -ldl")


@pytest.fixture(scope="module")
def host(work: Path) -> Path:
    """The C host, compiled by the README's command (in a scratch copy of the tree's
    layout, with this python first on PATH as ``python3``)."""
    assert shutil.which("gcc"), "gcc is needed (apt-get install gcc): the build compiles the FMUs' loader too"
    build = work / "host_build"
    (build / "tests").mkdir(parents=True)
    shutil.copy2(HOST_SOURCE, build / "tests" / HOST_SOURCE.name)
    bin_dir = python3_wrapper(build / "bin")
    proc = subprocess.run(["bash", "-c", HOST_COMPILE + " -Wall -Wextra -Werror"], cwd=build,
                          env={**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"},
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return build / "closed_loop_host"


def test_host_compile_takes_the_builds_fmi_headers(tmp_path: Path) -> None:
    """The README's compile command and the loader's build include one folder of FMI
    headers (:func:`harness.build.fmi_headers`), found through the ``python3`` on PATH."""
    from harness.build import fmi_headers

    include = re.search(r'-I"(.*?)"', HOST_COMPILE).group(1)
    bin_dir = python3_wrapper(tmp_path / "bin")
    proc = subprocess.run(["bash", "-c", f'echo "{include}"'], capture_output=True, text=True,
                          env={**os.environ, "PATH": f"{bin_dir}{os.pathsep}/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    assert Path(proc.stdout.strip()).resolve() == fmi_headers().resolve()


def extract(fmu: Path, dest: Path) -> Path:
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(dest)
    return dest


@pytest.fixture(scope="module")
def fmus(work: Path) -> dict[str, Path]:
    """dist/'s FMUs extracted (shared by the host runs that do not change them)."""
    return {n: extract(DIST / f"{n}.fmu", work / "dist" / n) for n in NAMES}


def variables(unzipdir: Path) -> dict[str, object]:
    return {v.name: v for v in read_model_description(str(unzipdir)).modelVariables}


def host_args(dirs: dict[str, Path], plant_start: dict, ctrl_start: dict,
              steps: int = STEPS) -> list[str]:
    """The C host's command line for the closed loop on ``dirs``."""
    letter = dict(zip(NAMES, "ab"))
    vs = {n: variables(d) for n, d in dirs.items()}
    args = [str(steps), repr(H)]
    for n in NAMES:
        args += [str(dirs[n]), n, read_model_description(str(dirs[n])).guid]
    for n, start in zip(NAMES, (plant_start, ctrl_start)):
        for var, value in start.items():
            v = vs[n][var]
            args.append(f"set:{letter[n]}:{'i' if v.type == 'Integer' else 'r'}:{v.valueReference}:{value!r}")
    for a, va, b, vb in LINKS:
        args.append(f"link:{letter[a]}:{vs[a][va].valueReference}:{letter[b]}:{vs[b][vb].valueReference}")
    for n, var in OUTS:
        v = vs[n][var]
        args.append(f"out:{letter[n]}:{'i' if v.type == 'Integer' else 'r'}:{v.valueReference}")
    return args


def clean_env(path: list[str], **extra: str) -> dict[str, str]:
    """A bare environment: PATH as given, HOME, nothing else (no LD_PRELOAD, no
    PYTHONPATH, no LD_LIBRARY_PATH) unless given in ``extra``."""
    return {"PATH": os.pathsep.join(path), "HOME": os.environ.get("HOME", "/tmp"), **extra}


def python_dir() -> str:
    """The folder of this test's python, which has the FMUs' dependencies.  Not
    resolved: a venv's ``bin/python`` is a link to the base interpreter, which without
    the venv's ``pyvenv.cfg`` beside the link has none of the venv's packages."""
    return str(Path(sys.executable).parent)


def python3_wrapper(bin_dir: Path) -> Path:
    """``bin_dir/python3``: a script that execs this test's python (a symlink would not
    do: a venv's interpreter called through a link outside the venv is the base one)."""
    bin_dir.mkdir(parents=True)
    wrapper = bin_dir / "python3"
    wrapper.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} "$@"\n')
    wrapper.chmod(0o755)
    return bin_dir


def run_host(host: Path, args: list[str], env: dict[str, str], log: bool = False,
             timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(host), *args, *(["log"] if log else [])], env=env,
                          capture_output=True, text=True, timeout=timeout, cwd=host.parent)


def parse_rows(stdout: str) -> np.ndarray:
    return np.array([[float(x) for x in line.split()] for line in stdout.splitlines()])


def fmpy_loop(dirs: dict[str, Path], plant_start: dict, ctrl_start: dict, steps: int) -> np.ndarray:
    """The C host's loop, call for call, through fmpy in this (Python) process."""
    slaves, vs = {}, {}
    for n in NAMES:
        md = read_model_description(str(dirs[n]))
        vs[n] = {v.name: v for v in md.modelVariables}
        s = FMU2Slave(guid=md.guid, unzipDirectory=str(dirs[n]),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=n)
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        slaves[n] = s
    for n, start in zip(NAMES, (plant_start, ctrl_start)):
        for var, value in start.items():
            v = vs[n][var]
            if v.type == "Integer":
                slaves[n].setInteger([v.valueReference], [int(value)])
            else:
                slaves[n].setReal([v.valueReference], [float(value)])
    for n in NAMES:
        slaves[n].enterInitializationMode()
        slaves[n].exitInitializationMode()
    rows = []
    for step in range(steps + 1):
        t = step * H
        row = [t]
        for n, var in OUTS:
            v = vs[n][var]
            get = slaves[n].getInteger if v.type == "Integer" else slaves[n].getReal
            row.append(float(get([v.valueReference])[0]))
        rows.append(row)
        if step == steps:
            break
        values = [slaves[a].getReal([vs[a][va].valueReference])[0] for a, va, _, _ in LINKS]
        for (_, _, b, vb), value in zip(LINKS, values):
            slaves[b].setReal([vs[b][vb].valueReference], [value])
        for n in NAMES:
            slaves[n].doStep(currentCommunicationPoint=t, communicationStepSize=H)
    for s in slaves.values():
        s.terminate()
        s.freeInstance()
    return np.array(rows)


def in_child(job: dict, out: Path) -> np.ndarray:
    """Run ``job`` (this file as a script, :func:`_child`) in a fresh Python process and
    return its rows.  A fresh process, because a PythonFMU FMU shares the host's
    ``sys.modules``: in this pytest process it would run the tree's ``plant_models`` or
    ``sensorless`` that other tests imported, not the copy inside the FMU."""
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), json.dumps({**job, "out": str(out)})],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and out.exists(), proc.stderr[-3000:]
    return np.array(json.loads(out.read_text()), dtype=float)


@pytest.fixture(scope="module")
def fmpy_reference(fmus: dict[str, Path], work: Path) -> np.ndarray:
    return in_child({"kind": "fmpy", "dirs": {n: str(d) for n, d in fmus.items()},
                     "plant": REALISTIC, "controller": CONTROLLER, "steps": STEPS},
                    work / "fmpy_reference.json")


def venv(path: Path, system_site_packages: bool) -> Path:
    """A venv (no pip: fast) at ``path``; returns its python."""
    cmd = [sys.executable, "-m", "venv", "--without-pip", str(path)]
    if system_site_packages:
        cmd.insert(4, "--system-site-packages")
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    return path / "bin" / "python"


def set_build_python(unzipdir: Path, python: str | None) -> None:
    """Edit the extracted FMU's resources/flexdrive_python.txt (``None``: no line)."""
    f = unzipdir / "resources" / "flexdrive_python.txt"
    lines = [ln for ln in f.read_text().splitlines() if not ln.startswith("python ")]
    if python is not None:
        lines.append(f"python {python}")
    f.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------- the C host
def test_c_host_runs_the_closed_loop_like_fmpy_bit_for_bit(
        host: Path, fmus: dict[str, Path], fmpy_reference: np.ndarray) -> None:
    """3 s of the realistic plant (encoder, current noise, Coulomb friction: a
    quantised loop in which any difference in the last bit grows) under mode-2 control;
    environment: PATH with this python's folder and /usr/bin, nothing else."""
    proc = run_host(host, host_args(fmus, REALISTIC, CONTROLLER),
                    clean_env([python_dir(), "/usr/bin", "/bin"]), log=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = parse_rows(proc.stdout)
    assert rows.shape == fmpy_reference.shape == (STEPS + 1, 1 + len(OUTS))
    np.testing.assert_array_equal(rows, fmpy_reference)
    # the plant's loader started Python (python3 on PATH: dist/ names none), the
    # controller's found it
    assert re.search(r"\[FlexibleDrive 0 logAll\] Python: \S+ \(from PATH", proc.stderr), proc.stderr[-2000:]
    assert "[SensorlessPID 0 logAll] Python: the host's own Python interpreter" in proc.stderr
    # not a trivial run: control throughout, the loads moved towards the set-point
    assert np.all(rows[:, 6] == 4)
    assert np.max(np.abs(rows[:, 1])) > 0.5


def test_c_host_takes_python3_from_path(host: Path, work: Path, fmpy_reference: np.ndarray) -> None:
    """dist/'s FMUs name no python: ``python3`` on PATH, here a script that execs this
    test's python, in a folder of its own."""
    dirs = {n: extract(DIST / f"{n}.fmu", work / "path_python" / n) for n in NAMES}
    for d in dirs.values():
        text = (d / "resources" / "flexdrive_python.txt").read_text()
        assert not re.search(r"^python ", text, flags=re.M), text
    bin_dir = python3_wrapper(work / "path_python" / "bin")
    proc = run_host(host, host_args(dirs, REALISTIC, CONTROLLER, steps=300),
                    clean_env([str(bin_dir), "/usr/bin", "/bin"]), log=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # the loader names the interpreter the PATH's python3 reports as its sys.executable
    assert f"Python: {sys.executable} (from PATH" in proc.stderr, proc.stderr[-2000:]
    np.testing.assert_array_equal(parse_rows(proc.stdout), fmpy_reference[:301])


def test_c_host_in_a_venv_named_by_flexdrive_python(host: Path, work: Path, fmus: dict[str, Path],
                                                    fmpy_reference: np.ndarray) -> None:
    """$FLEXDRIVE_PYTHON naming a venv's python: the embedded interpreter takes that
    venv's prefix and site-packages (its .pth file runs inside the host's process,
    which it records by pid)."""
    python = venv(work / "venv_ok", system_site_packages=True)
    site = next((work / "venv_ok" / "lib").glob("python3*/site-packages"))
    marks = work / "venv_marks"
    marks.mkdir()
    (site / "flexdrive_mark.pth").write_text(
        f"import os; open(os.path.join({str(marks)!r}, str(os.getpid())), 'w').close()\n")
    proc = subprocess.Popen([str(host), *host_args(fmus, REALISTIC, CONTROLLER, steps=100), "log"],
                            env=clean_env(["/usr/bin", "/bin"], FLEXDRIVE_PYTHON=str(python)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=work)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    assert f"Python: {python} (from $FLEXDRIVE_PYTHON" in err, err[-2000:]
    assert (marks / str(proc.pid)).exists(), "the host's embedded Python did not use the venv"
    np.testing.assert_array_equal(parse_rows(out), fmpy_reference[:101])


def own_libpython() -> Path:
    """This python's shared libpython."""
    import sysconfig

    lib = Path(sysconfig.get_config_var("LIBDIR")) / sysconfig.get_config_var("INSTSONAME")
    assert lib.exists(), f"{sys.executable} has no shared libpython at {lib}"
    return lib


def test_python_host_with_a_private_libpython_only_forwards(host: Path, fmus: dict[str, Path],
                                                            fmpy_reference: np.ndarray) -> None:
    """A host that runs Python from a libpython it opened RTLD_LOCAL (invisible to
    dlsym(RTLD_DEFAULT)): the loader finds it among the loaded objects, makes it global
    and uses it as it is, starting no other."""
    proc = run_host(host, [*host_args(fmus, REALISTIC, CONTROLLER, steps=100),
                           f"python:{own_libpython()}", "python-start"],
                    clean_env([python_dir(), "/usr/bin", "/bin"]), log=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stderr.count("Python: the host's own Python interpreter") == 2, proc.stderr[-2000:]
    np.testing.assert_array_equal(parse_rows(proc.stdout), fmpy_reference[:101])


def test_a_loaded_libpython_not_started_is_the_one_started(host: Path, fmus: dict[str, Path],
                                                           fmpy_reference: np.ndarray) -> None:
    proc = run_host(host, [*host_args(fmus, REALISTIC, CONTROLLER, steps=100), f"python:{own_libpython()}"],
                    clean_env([python_dir(), "/usr/bin", "/bin"]), log=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "[FlexibleDrive 0 logAll] Python: " in proc.stderr and "(from PATH" in proc.stderr
    np.testing.assert_array_equal(parse_rows(proc.stdout), fmpy_reference[:101])


def test_c_host_takes_the_python_a_build_recorded(host: Path, work: Path,
                                                  fmpy_reference: np.ndarray) -> None:
    """A user's build that recorded its python (``flexdrive build --record-python``, as
    :func:`harness.build.python_file` writes the line): that python comes before
    ``python3`` on PATH, here a folder whose python3 cannot be run."""
    from harness.build import python_file

    dirs = {n: extract(DIST / f"{n}.fmu", work / "recorded_python" / n) for n in NAMES}
    for d in dirs.values():
        f = d / "resources" / "flexdrive_python.txt"
        modules = next(ln for ln in f.read_text().splitlines() if ln.startswith("modules ")).split()[1:]
        f.write_bytes(python_file(modules, sys.executable))
    bad = work / "recorded_python" / "bin"
    bad.mkdir()
    (bad / "python3").write_text("#!/bin/sh\nexit 1\n")
    (bad / "python3").chmod(0o755)
    proc = run_host(host, host_args(dirs, REALISTIC, CONTROLLER, steps=100),
                    clean_env([str(bad), "/usr/bin", "/bin"]), log=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"Python: {sys.executable} (from resources/flexdrive_python.txt" in proc.stderr, proc.stderr[-2000:]
    np.testing.assert_array_equal(parse_rows(proc.stdout), fmpy_reference[:101])


def test_another_loaded_libpython_is_refused_not_doubled(host: Path, fmus: dict[str, Path]) -> None:
    """A libpython nobody started, other than the chosen interpreter's: loading the
    chosen one beside it would bind PythonFMU to either; refused with the fix."""
    mine = own_libpython().resolve()
    others = [p for pattern in ("/usr/lib/x86_64-linux-gnu/libpython3.*.so.1.0",
                                "/root/.pyenv/versions/3.*/lib/libpython3.*.so.1.0")
              for p in sorted(Path("/").glob(pattern.lstrip("/"))) if p.resolve() != mine]
    if not others:
        pytest.skip("no second shared libpython on this machine")
    proc = run_host(host, [*host_args(fmus, {}, {}, steps=10), f"python:{others[0]}"],
                    clean_env([python_dir(), "/usr/bin", "/bin"]))
    assert proc.returncode == 3, (proc.returncode, proc.stderr[-3000:])
    assert "the process already holds a Python library that is not started" in proc.stderr
    assert f"Fix: set FLEXDRIVE_PYTHON to the python of {others[0]}" in proc.stderr


#: a Python host's whole life with one FMU: instantiate, one step, free, and the
#: interpreter's own finalisation and exit handlers (not ``os._exit``)
_WHOLE_LIFE = """
import sys
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave
md = read_model_description(sys.argv[1])
s = FMU2Slave(guid=md.guid, unzipDirectory=sys.argv[1], modelIdentifier=md.coSimulation.modelIdentifier,
              instanceName="plant")
s.instantiate(); s.setupExperiment(startTime=0.0)
s.enterInitializationMode(); s.exitInitializationMode()
s.doStep(0.0, 1e-3); s.terminate(); s.freeInstance()
"""


def memcheck_errors_in(report: str, where: str) -> list[str]:
    """valgrind memcheck's invalid accesses and frees (its report's blocks) with a frame
    in a file under ``where``."""
    blocks = re.split(r"\n==\d+== \n", report)
    return [b for b in blocks
            if re.search(r"== (Invalid (read|write|free)|Mismatched free)", b) and where in b]


def test_the_binaries_touch_no_freed_memory_at_exit(fmus: dict[str, Path]) -> None:
    """PythonFMU's binary empties its static interpreter guard (a std::shared_ptr) from
    a library destructor that runs after that shared_ptr's own static destructor: a use
    after free at every exit, which glibc now and then aborts ("corrupted double-linked
    list", SIGABRT, after all the work: CI saw it).  The loader releases the guard from
    an exit handler that runs first.  Under valgrind's memcheck, a Python host's whole
    life with the plant FMU shows no invalid access in the FMU's binaries (before the
    fix: an invalid read of 4 bytes in finalizePythonInterpreter, inside a block freed
    by the exit handlers)."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        pytest.skip("valgrind is not installed (apt-get install valgrind)")
    unzipdir = fmus["FlexibleDrive"]
    proc = subprocess.run([valgrind, "--error-limit=no", "--num-callers=30", sys.executable, "-c",
                           _WHOLE_LIFE, str(unzipdir)],
                          env={**os.environ, "PYTHONMALLOC": "malloc"}, cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "ERROR SUMMARY" in proc.stderr, proc.stderr[-3000:]   # memcheck did run
    errors = memcheck_errors_in(proc.stderr, str(unzipdir / "binaries"))
    assert errors == [], "\n\n".join(errors)


# ---------------------------------------------------------------- loud failures
def _assert_loud_failure(proc: subprocess.CompletedProcess, *needles: str) -> None:
    """fmi2Instantiate returned NULL (the host exits 3 after fmi2FreeInstance(NULL)),
    no crash, and the message went through the FMI logger (status 3, fmi2Error) and to
    stderr."""
    assert proc.returncode == 3, (proc.returncode, proc.stderr[-3000:])
    err = proc.stderr
    assert "[FlexibleDrive 3 logStatusError] no usable Python interpreter" in err, err[-3000:]
    assert "FMU FlexibleDrive: no usable Python interpreter" in err  # the stderr copy
    assert "Fix: set FLEXDRIVE_PYTHON to a python that has them" in err
    for needle in needles:
        assert needle in err, (needle, err[-3000:])


def test_missing_numpy_is_reported_not_a_crash(host: Path, work: Path, fmus: dict[str, Path]) -> None:
    python = venv(work / "venv_bare", system_site_packages=False)
    proc = run_host(host, host_args(fmus, {}, {}, steps=10),
                    clean_env(["/usr/bin", "/bin"], FLEXDRIVE_PYTHON=str(python)))
    _assert_loud_failure(proc, f"{python} from $FLEXDRIVE_PYTHON: lacks numpy "
                         "(ModuleNotFoundError: No module named 'numpy')",
                         f"{python} -m pip install numpy scipy")


def test_no_interpreter_is_reported_not_a_crash(host: Path, work: Path) -> None:
    """The python a build recorded gone, no python3 on PATH (an empty folder), no variable."""
    dirs = {n: extract(DIST / f"{n}.fmu", work / "no_python" / n) for n in NAMES}
    for d in dirs.values():
        set_build_python(d, "/nonexistent/bin/python3")
    empty = work / "no_python" / "empty_bin"
    empty.mkdir()
    proc = run_host(host, host_args(dirs, {}, {}, steps=10), clean_env([str(empty)]))
    _assert_loud_failure(proc, "/nonexistent/bin/python3 from resources/flexdrive_python.txt",
                         "python3 from PATH: cannot be run (No such file or directory)")


def test_a_missing_submodule_is_named(host: Path, work: Path) -> None:
    """The modules the build lists are checked one by one (submodules found, not
    imported): one the interpreter lacks is named."""
    dirs = {n: extract(DIST / f"{n}.fmu", work / "submodule" / n) for n in NAMES}
    f = dirs["FlexibleDrive"] / "resources" / "flexdrive_python.txt"
    text = f.read_text()
    assert "\nmodules numpy" in text
    f.write_text(text.replace("\nmodules ", "\nmodules scipy.no_such_module "))
    proc = run_host(host, host_args(dirs, {}, {}, steps=10), clean_env([python_dir(), "/usr/bin", "/bin"]))
    _assert_loud_failure(proc, "lacks scipy.no_such_module (ModuleNotFoundError: No module named "
                               "'scipy.no_such_module')")


FAKE_ANSWERS = {
    # what a stand-in "python" prints -> what the loader must say about it
    "old": ("version=3.10.4\nexecutable=/fake/python\nlibpython=/fake/libpython3.10.so\n"
            "missing=\ndone=1", "(/fake/python) is Python 3.10.4; the FMU needs Python 3.11 or newer"),
    "static": ("version=3.11.2\nexecutable=/fake/python\nlibpython=\nmissing=\ndone=1",
               "(/fake/python) has no shared libpython (it was built without --enable-shared, "
               "or its libpython3.11.so is not installed)"),
    "broken": ("Fatal Python error: init_fs_encoding\nexit 1",
               "did not answer (exit status 1: Fatal Python error: init_fs_encoding)"),
}


@pytest.mark.parametrize("case", sorted(FAKE_ANSWERS))
def test_unusable_interpreters_are_named_with_the_reason(host: Path, work: Path,
                                                         fmus: dict[str, Path], case: str) -> None:
    """A stand-in interpreter (a shell script answering the loader's question as a
    real one would) that is too old, static or broken is refused with its reason."""
    answer, reason = FAKE_ANSWERS[case]
    fake = work / f"fake_{case}" / "python"
    fake.parent.mkdir()
    lines = answer.splitlines()
    body = "".join(f"echo '{ln}'\n" for ln in lines if not ln.startswith("exit "))
    status = next((ln.split()[1] for ln in lines if ln.startswith("exit ")), "0")
    fake.write_text(f"#!/bin/sh\n{body}exit {status}\n")
    fake.chmod(0o755)
    proc = run_host(host, host_args(fmus, {}, {}, steps=10),
                    clean_env(["/usr/bin", "/bin"], FLEXDRIVE_PYTHON=str(fake)))
    _assert_loud_failure(proc, f"{fake} from $FLEXDRIVE_PYTHON: {reason}")


# ---------------------------------------------------------------- ecos
def ecos_command(work: Path) -> tuple[Path, str]:
    """ecos's CLI from the ecospy wheel (copied with its run bit) and the folder of the
    tbb wheel's libtbb.so.12 (for LD_LIBRARY_PATH).  Not imported: importing ecospy
    itself needs libtbb on the library path."""
    spec = importlib.util.find_spec("ecospy")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("pip install ecospy tbb (test extra)")
    binaries = Path(next(iter(spec.submodule_search_locations))) / "binaries"
    dest = work / "ecos_bin"
    dest.mkdir(exist_ok=True)
    for name in ("ecos", "proxyfmu"):
        shutil.copy2(binaries / name, dest / name)
        (dest / name).chmod((dest / name).stat().st_mode | stat.S_IXUSR)
    try:
        tbb = importlib.metadata.distribution("tbb")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("pip install tbb (test extra): ecos needs libtbb.so.12")
    lib = next((Path(tbb.locate_file(f)) for f in tbb.files or [] if f.name == "libtbb.so.12"), None)
    assert lib is not None and lib.exists(), "the tbb wheel has no libtbb.so.12"
    return dest / "ecos", str(lib.parent)


def run_ecos(work: Path, name: str, stop_time: float, **env: str) -> subprocess.CompletedProcess:
    ecos, tbb_dir = ecos_command(work)
    cwd = work / name
    cwd.mkdir()
    return subprocess.run([str(ecos), "simulate", "--path", str(DIST / "ClosedLoop.ssp"),
                           "--stepSize", "0.001", "--stopTime", repr(stop_time)],
                          env=clean_env([python_dir(), "/usr/bin", "/bin"], LD_LIBRARY_PATH=tbb_dir, **env),
                          cwd=cwd, capture_output=True, text=True, timeout=300)


def test_ecos_runs_the_ssp_like_the_harness(work: Path) -> None:
    """``ecos simulate`` on dist/ClosedLoop.ssp as it is (its default start values:
    mode 0, the identification's first experiment, on the ideal plant), 3 s, against
    the harness's master on the same FMUs: every printed value equals the harness's
    printed the same way (``%f``), every row."""
    proc = run_ecos(work, "ecos_ok", 3.0)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(work / "ecos_ok" / "ClosedLoop.csv", newline="") as f:
        rows = [[c.strip() for c in r] for r in csv.reader(f)]
    head, data = rows[0], rows[1:]
    signals = {"plant.theta[3]": "FlexibleDrive::theta[3][REAL]", "plant.i_a": "FlexibleDrive::i_a[REAL]",
               "plant.omega_m": "FlexibleDrive::omega_m[REAL]",
               "controller.i_ref": "SensorlessPID::i_ref[REAL]",
               "controller.theta_hat[3]": "SensorlessPID::theta_hat[3][REAL]",
               "controller.phase": "SensorlessPID::phase[INT]"}
    ours = in_child({"kind": "harness", "signals": list(signals), "duration": 3.0},
                    work / "harness_run.json")
    assert [int(r[0]) for r in data] == list(range(len(ours))) == list(range(3001))
    for k, (name, column) in enumerate(signals.items()):
        j = head.index(column)
        printed = ["%d" % v if name.endswith("phase") else "%f" % v for v in ours[:, k]]
        assert [r[j] for r in data] == printed, name
    theta3 = np.array([float(r[head.index(signals["plant.theta[3]"])]) for r in data])
    assert np.max(np.abs(theta3)) > 0.1  # the experiment moved the loads


def test_ecos_without_numpy_reports_and_does_not_crash(work: Path) -> None:
    """What ecos 0.7.2 does with a NULL instantiation (module docstring): no crash, the
    FMU's message on stderr, and it goes on (exit 0)."""
    python = venv(work / "venv_bare_ecos", system_site_packages=False)
    proc = run_ecos(work, "ecos_fail", 0.01, FLEXDRIVE_PYTHON=str(python))
    assert proc.returncode >= 0, f"ecos killed by signal {-proc.returncode}"
    text = proc.stdout + proc.stderr
    assert text.count("no usable Python interpreter") == 2, text[-3000:]
    assert "lacks numpy" in text and "FLEXDRIVE_PYTHON" in text


# ---------------------------------------------------------------- fmpy's command line
#: fmpy's console script (``fmpy = fmpy.cli:main``) as pip writes it, for this python
FMPY_SCRIPT = "import sys; from fmpy.cli import main; sys.argv[0] = 'fmpy'; sys.exit(main())"


def run_fmpy_cli(*args: str) -> subprocess.CompletedProcess:
    """``fmpy ARGS`` in a child process, fmpy's own command line ending as the console
    script does (through the interpreter's finalisation: once every few runs on CI's
    machines that aborted, before the loader's fix of PythonFMU's exit,
    :func:`test_the_binaries_touch_no_freed_memory_at_exit`)."""
    return subprocess.run([sys.executable, "-c", FMPY_SCRIPT, *args], capture_output=True,
                          text=True, timeout=300, cwd=ROOT)


def test_fmpy_cli_defaults_plant_runs_correctly(tmp_path: Path) -> None:
    """fmpy's defaults widen the step to 32 ms for 20 s: the plant takes any step, and
    its zero-order hold is exact, so a constant current gives the same samples as with
    1 ms steps (to rounding)."""
    wide, fine = tmp_path / "wide.csv", tmp_path / "fine.csv"
    for out, extra in ((wide, []), (fine, ["--output-interval", "1e-3"])):
        proc = run_fmpy_cli("simulate", str(DIST / "FlexibleDrive.fmu"), "--stop-time", "20",
                            "--start-values", "i_ref", "0.1", *extra, "--output-file", str(out))
        assert proc.returncode == 0, proc.stdout + proc.stderr
    a, b = (fmpy.read_csv(str(p)) for p in (wide, fine))
    assert a["time"][-1] == pytest.approx(20.0) and len(a) > 500
    idx = np.searchsorted(b["time"], a["time"])
    np.testing.assert_allclose(b["time"][idx], a["time"], rtol=0, atol=1e-9)
    for name in ("theta_m", "theta[3]", "omega[3]"):
        span = np.ptp(b[name])
        assert span > 0.1
        np.testing.assert_allclose(a[name], b[name][idx], rtol=0, atol=1e-9 * span, err_msg=name)


def test_fmpy_cli_defaults_controller_fails_naming_the_step(tmp_path: Path) -> None:
    """The README's `fmpy simulate dist/SensorlessPID.fmu --stop-time 20`: fmpy widens
    the step to 32 ms; the controller must end the run with an error status (fmpy then
    exits non-zero) and a message naming the step and the sample time, not a two-row
    CSV and exit 0 (the controller facade's refusal; the loader passes PythonFMU's
    error messages to the host with logging off)."""
    out = tmp_path / "out.csv"
    proc = run_fmpy_cli("simulate", "dist/SensorlessPID.fmu", "--stop-time", "20",
                        "--output-file", str(out))
    text = proc.stdout + proc.stderr
    assert proc.returncode == 1, f"fmpy exited {proc.returncode} ({out.read_text().count(chr(10)) if out.exists() else 0} lines):\n{text[-2000:]}"
    assert re.search(r"0\.032\b", text) and "sample_time" in text and "0.001" in text, text[-2000:]


def test_fmpy_cli_with_the_sample_time_runs_the_controller(tmp_path: Path) -> None:
    out = tmp_path / "out.csv"
    proc = run_fmpy_cli("simulate", "dist/SensorlessPID.fmu", "--stop-time", "2",
                        "--output-interval", "1e-3", "--output-file", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    with open(out, newline="") as f:  # fmpy.read_csv cannot read Boolean columns
        rows = list(csv.DictReader(f))
    assert len(rows) == 2001 and float(rows[-1]["time"]) == pytest.approx(2.0)
    assert max(abs(float(r["i_ref"])) for r in rows) > 0  # the identification's excitation ran


# ---------------------------------------------------------------- the README's commands
README_COMMANDS = (
    "fmpy simulate dist/FlexibleDrive.fmu --stop-time 20 --start-values i_ref 0.1",
    "fmpy simulate dist/SensorlessPID.fmu --stop-time 2 --output-interval 1e-3",
    "fmpy simulate dist/SensorlessPID.fmu --stop-time 20",
    "simulate --path dist/ClosedLoop.ssp --stepSize 0.001 --stopTime 3",
    "u.find_spec(\"ecospy\").submodule_search_locations[0])')/binaries/ecos",
    "export FLEXDRIVE_PYTHON=",
    HOST_COMPILE,
    "LD_LIBRARY_PATH=\"$(python3 -c 'import sys; print(sys.prefix)')/lib\"",
)


def test_readme_host_section_states_the_tested_commands() -> None:
    """Each command of the README's host section is the one a test here runs (the
    fmpy ones above, ecos's in run_ecos, the C host's in :func:`host`)."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "## Using the FMUs in other hosts" in text, "README.md has no host section"
    body = _readme_hosts_section()
    for cmd in README_COMMANDS:
        assert cmd in body, cmd


def _readme_hosts_section() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return text.split("## Using the FMUs in other hosts", 1)[1].split("\n## ", 1)[0]


def test_readme_libcosim_snippet_runs() -> None:
    """The README's libcosim code, as it stands, in a fresh process from the root."""
    pytest.importorskip("libcosimpy", reason="pip install libcosimpy (test extra)")
    blocks = re.findall(r"```python\n(.*?)```", _readme_hosts_section(), flags=re.S)
    assert len(blocks) == 1, "one Python block (libcosim) in the README's host section"
    code = blocks[0] + "\nassert ex.status().current_time == 3_000_000_000, ex.status().current_time\n"
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_readme_ecos_library_path_is_the_tbb_wheels(work: Path) -> None:
    """The README's LD_LIBRARY_PATH for ecos, ``$(sys.prefix)/lib``, is where pip put
    the tbb wheel's libtbb.so.12 (for this python)."""
    _, tbb_dir = ecos_command(work)
    assert Path(tbb_dir).resolve() == (Path(sys.prefix) / "lib").resolve()


# ---------------------------------------------------------------- documentation
class _Table(HTMLParser):
    """The rows of the table with id="variables"."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self._in = False
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "table" and ("id", "variables") in attrs:
            self._in = True
        elif self._in and tag == "tr":
            self.rows.append([])
        elif self._in and tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag == "table":
            self._in = False
        elif self._in and tag in ("td", "th") and self._cell is not None:
            self.rows[-1].append("".join(self._cell))
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


@pytest.mark.parametrize("name", NAMES)
def test_documentation_matches_the_model_description(name: str) -> None:
    with zipfile.ZipFile(DIST / f"{name}.fmu") as zf:
        page = zf.read("documentation/index.html").decode("utf-8")
        md_xml = zf.read("modelDescription.xml")
    md = read_model_description(str(DIST / f"{name}.fmu"))
    table = _Table()
    table.feed(page)
    head, *rows = table.rows
    assert head == ["name", "causality", "variability", "type", "unit", "start", "description"]
    expected = [[v.name, v.causality, v.variability, v.type, v.unit or "",
                 "" if v.start is None else str(v.start), v.description or ""]
                for v in md.modelVariables]
    # start as the XML spells it (fmpy converts it to a number)
    starts = [next(iter(sv)).get("start", "") for sv in ET.fromstring(md_xml).iter("ScalarVariable")]
    for row, start in zip(expected, starts):
        row[5] = start
    assert rows == expected
    for needle in ("What a host needs", "FLEXDRIVE_PYTHON", "fmpy simulate", "libcosimpy",
                   "ecos simulate", "OpenModelica", "Dymola", "Communication step"):
        assert needle in page, needle
    readme = (ROOT / ("plant_models" if name == "FlexibleDrive" else "fmu_src") / "README.md").read_text()
    for heading in re.findall(r"^#{2,3} (.+)$", readme, flags=re.M):
        assert re.sub(r"[`*]", "", heading).split("(")[0].strip() in re.sub(r"<[^>]+>", "", page), heading
    if name == "SensorlessPID":
        assert "sample_time" in page and "--output-interval 0.001" in page


@pytest.mark.parametrize("name", NAMES)
def test_committed_fmus_validate(name: str) -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(DIST / f"{name}.fmu")) == []


def _child(job: dict) -> list[list[float]]:
    """The child process's work (see :func:`in_child`)."""
    if job["kind"] == "fmpy":
        dirs = {n: Path(d) for n, d in job["dirs"].items()}
        return fmpy_loop(dirs, job["plant"], job["controller"], job["steps"]).tolist()
    from harness.coupling import CoSimulation
    from harness.recording import MemoryTrace

    trace = MemoryTrace()
    with CoSimulation(DIST / "FlexibleDrive.fmu", DIST / "SensorlessPID.fmu") as sim:
        sim.run(job["duration"], plant_start={}, controller_start={}, record=job["signals"],
                sinks=[trace], progress=False)
    arrays = trace.arrays()
    return np.column_stack([np.asarray(arrays[s], dtype=float) for s in job["signals"]]).tolist()


if __name__ == "__main__":  # the child of in_child (run as a script: the tree's packages first)
    sys.path.insert(0, str(ROOT))
    _job = json.loads(sys.argv[1])
    Path(_job["out"]).write_text(json.dumps(_child(_job)))


def test_markdown_subset() -> None:
    """The readmes' Markdown constructs, converted, with the text escaped."""
    from harness.fmu_docs import markdown_to_html

    md = ("# Title\n\nA *word*, **bold**, `a<b & c*d*` and [a link](x.md).\n\n"
          "- one\n  continued\n- two\n\n1. first\n2. second\n\n"
          "| a | b |\n|---|---|\n| `x` | 1 < 2 |\n\n    M q'' + K q = T\n    next line\n\n"
          "```\nfenced <code>\n```\n")
    out = markdown_to_html(md, heading_offset=1)
    assert "<h2>Title</h2>" in out
    assert ("<p>A <em>word</em>, <strong>bold</strong>, <code>a&lt;b &amp; c*d*</code> and "
            '<a href="x.md">a link</a>.</p>') in out
    assert "<ul><li>one continued</li><li>two</li></ul>" in out
    assert "<ol><li>first</li><li>second</li></ol>" in out
    assert "<tr><th>a</th><th>b</th></tr>\n<tr><td><code>x</code></td><td>1 &lt; 2</td></tr>" in out
    assert "<pre>M q'' + K q = T\nnext line</pre>" in out
    assert "<pre>fenced &lt;code&gt;</pre>" in out
