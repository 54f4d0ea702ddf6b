"""Shared fixtures: FMUs extracted once per session, and FMI 2.0 co-simulation slaves
whose log messages are captured (for tests that check what an FMU reports); and
:func:`once_per_session`, which makes an expensive result once for all pytest-xdist
workers."""
from __future__ import annotations

import fcntl
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import pytest

# Import the installed PythonFMU (with its binaries) before any FMU is loaded: a PythonFMU
# FMU puts its own resources/ first on sys.path and imports the copy of pythonfmu it
# bundles, which has no binaries; a build later in the same process (harness.build)
# would then silently produce an FMU without binaries/.
import pythonfmu.builder  # noqa: F401,E402

ROOT = Path(__file__).resolve().parent.parent
DIST = ROOT / "dist"


def cores_per_worker() -> int:
    """This test process's share of the machine's cores: all of them alone, one per
    pytest-xdist worker under ``-n``.  A test that runs things in parallel processes runs
    this many at a time: more would only make the workers' processes take turns on the
    same cores (each slower, the sum of their CPU times higher)."""
    cores = len(os.sched_getaffinity(0))
    return max(1, cores // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))


def once_per_session(tmp_path_factory: pytest.TempPathFactory, name: str,
                     make: Callable[[Path], object]) -> object:
    """``make(folder)``, once per test session even under pytest-xdist: the first worker
    that needs it calls it and pickles what it returns, the others wait for it (an fcntl
    lock orders them) and read the pickle.  ``folder`` (empty) is the session's, seen by
    every worker, so paths into it that ``make`` returns are valid everywhere.  If
    ``make`` raises, nothing is kept: the next worker that needs it tries again (and
    fails its own tests the same way)."""
    shared = os.environ.get("PYTEST_XDIST_WORKER") is not None
    root = tmp_path_factory.getbasetemp().parent if shared else tmp_path_factory.getbasetemp()
    folder, data = root / f"shared_{name}", root / f"shared_{name}.pickle"
    with open(root / f"shared_{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if data.is_file():
            return pickle.loads(data.read_bytes())
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir()
        out = make(folder)
        data.write_bytes(pickle.dumps(out))
        return out


@pytest.fixture(scope="session")
def n1_fmus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """FMUs for one load (plant and controller), built once per session (for every
    xdist worker) with the CLI itself, from this tree."""
    def build(dest: Path) -> Path:
        proc = subprocess.run([sys.executable, "-m", "harness.cli", "build", "--plant-n", "1",
                               "--controller-n", "1", "--dest", str(dest)],
                              capture_output=True, text=True, cwd=ROOT)
        assert proc.returncode == 0, proc.stderr
        return dest

    return once_per_session(tmp_path_factory, "fmus_n1", build)


@dataclass
class CapturedLog:
    """Log messages an FMU sent to its logger callback: (status, category, message)."""

    records: list[tuple[int, str, str]] = field(default_factory=list)

    def messages(self, min_status: int = 0) -> list[str]:
        """Messages whose FMI status is at least ``min_status`` (3 = fmi2Error)."""
        return [m for s, _, m in self.records if s >= min_status]

    def clear(self) -> None:
        self.records.clear()


@pytest.fixture(scope="session")
def extract_fmu() -> Iterator[Callable[[Path], Path]]:
    """``extract(path) -> folder``: unzip an FMU once per session (cached by path)."""
    import fmpy

    tmp = Path(tempfile.mkdtemp(prefix="flexdrive_tests_"))
    cache: dict[Path, Path] = {}

    def extract(path: Path) -> Path:
        path = Path(path).resolve()
        if path not in cache:
            cache[path] = Path(fmpy.extract(str(path), unzipdir=str(tmp / f"{len(cache)}_{path.stem}")))
        return cache[path]

    yield extract
    shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture(scope="session")
def plant_fmu_dir(extract_fmu: Callable[[Path], Path]) -> Path:
    """The committed plant FMU, dist/FlexibleDrive.fmu, extracted."""
    path = DIST / "FlexibleDrive.fmu"
    if not path.exists():
        pytest.fail(f"{path} is missing: run `flexdrive build`")
    return extract_fmu(path)


@pytest.fixture
def make_slave() -> Iterator[Callable[..., tuple[object, CapturedLog]]]:
    """``make(unzipdir, name="inst") -> (FMU2Slave, CapturedLog)``, instantiated with
    logging on and a logger that records every message.  Slaves are freed at teardown;
    ``make.free(slave)`` frees one earlier (never call ``freeInstance`` twice)."""
    from fmpy import read_model_description
    from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                           fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
    from fmpy.fmi2 import calloc as c_calloc, free as c_free

    made: list[tuple[object, object]] = []

    def make(unzipdir: Path, name: str = "inst") -> tuple[object, CapturedLog]:
        md = read_model_description(str(unzipdir))
        log = CapturedLog()

        def logger(_env, _inst, status, category, message):  # noqa: ANN001 (ctypes)
            log.records.append((int(status), (category or b"").decode(),
                                (message or b"").decode()))

        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(c_calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(c_free)
        slave = FMU2Slave(guid=md.guid, unzipDirectory=str(unzipdir),
                          modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        slave.instantiate(callbacks=callbacks, loggingOn=True)
        made.append((slave, callbacks))  # keep the ctypes callbacks alive
        return slave, log

    def free(slave: object) -> None:
        """Terminate (if it can) and free ``slave`` now; teardown then skips it."""
        for i, (made_slave, _) in enumerate(made):
            if made_slave is slave:
                del made[i]
                break
        try:
            slave.terminate()
        except Exception:  # an instance refused at initialisation cannot terminate
            pass
        slave.freeInstance()

    make.free = free  # type: ignore[attr-defined]
    yield make
    for slave, _ in list(made):
        free(slave)


# ------------------------------------------------------------- scheduling under pytest-xdist
#: (test file, fixture or test function, or "*" for the whole file) -> xdist group.  The
#: tests that share one of these expensive results (a module- or session-scoped fixture,
#: a module's cache) run on one worker (pyproject's addopts: ``--dist loadgroup``): it is
#: made once, not once per worker, and the other worker goes on with other tests instead
#: of waiting for it.
XDIST_GROUPS = {
    ("test_scenarios.py", "scenario_runs"): "scenario_runs",  # every packaged scenario
    ("test_determinism.py", "kernel_runs"): "kernel_runs",    # 7 closed loops
    # one folder for the examples: `report --from-csv` reads the trace `report` wrote
    ("test_cli_commands.py", "workdir"): "cli_examples",
    ("test_hosts.py", "host"): "hosts",
    ("test_hosts.py", "fmpy_reference"): "hosts",
    ("test_closed_loop_fmu.py", "unzipped"): "closed_loop_fmu",
    ("test_commissioning.py", "identified"): "commissioning",
    ("test_ssp.py", "libcosim_run"): "ssp",
    ("test_invariance.py", "rig_run"): "invariance",
    ("test_scenarios.py", "fig8_cli_run"): "fig8_cli",
    ("test_identification.py", "*"): "identification",        # identified()'s cache
    # the second reuses the first's mode-0 closed loop (_MODE0)
    ("test_controller_fmu.py", "test_fmu_state_restores_bit_for_bit_in_every_phase_of_mode_0"):
        "controller_mode0",
    ("test_controller_fmu.py", "test_fmu_equals_plain_controller_in_mode_0"): "controller_mode0",
}


def _group(item: pytest.Item) -> str | None:
    return next((g for (module, name), g in XDIST_GROUPS.items() if item.path.name == module
                 and (name == "*" or name in item.fixturenames
                      or name == getattr(item, "originalname", None))), None)


#: Taken first, in this order (the longest work first, so that none starts last while
#: the other worker idles): the groups above, then the longest single tests.  Only the
#: order changes; every test runs.
FIRST = ["scenario_runs", "kernel_runs", "cli_examples", "hosts", "closed_loop_fmu",
         "tests/test_sweep.py::test_local_resumed_and_separate_scheduler_give_the_same_table",
         "tests/test_determinism.py::test_identification_fits_identical_across_kernels",
         "tests/test_hosts.py::test_the_binaries_touch_no_freed_memory_at_exit",
         "tests/test_docs.py::test_readme_identify_then_run_commands_run",
         "tests/test_block_properties.py::test_chain_experiment_bounded_and_restores",
         "tests/test_cli_commands.py::test_identify_as_its_help_says",
         "identification", "commissioning", "controller_mode0", "ssp", "invariance",
         "fig8_cli"]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        group = _group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
            return FIRST.index(group) if group in FIRST else len(FIRST)
        return next((i for i, key in enumerate(FIRST) if item.nodeid.startswith(key)), len(FIRST))

    items.sort(key=rank)  # stable: otherwise in the order collected
