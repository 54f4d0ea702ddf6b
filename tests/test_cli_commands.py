"""Every command of ``flexdrive --help`` and every example of each command's ``--help``,
on dist/'s FMUs (n = 3) and on FMUs built for one load (n = 1), in short scenarios.

Each example runs as a user would type it, with the test's own files: the FMUs of the
drive under test (``--plant``/``--controller``), a short stop time where the command
takes ``--set``, the output in a temporary folder; sweeps on one local worker (a
``report`` of every scenario runs their sweeps' points in this process, ``--workers 1``:
Dask worker processes would take longer to start than the 0.5 s points take to run, and
what is checked, the exit code and the message of each run, is the same wherever a
point runs). What each must do follows from the
drive and the scenario, not from a recorded result: a closed-loop run stopped after
``SHORT`` s never reaches control (exit 3, the phase it stopped in on stderr); a
scenario controlling a load the drive does not have is refused naming
``controlled_mass`` (exit 2); the traces record the drive's own loads.
"""
from __future__ import annotations

import shlex
from pathlib import Path

import pytest

from harness import cli, naming
from harness.recording import read_trace
from harness.scenarios import list_scenarios, load_scenario
from harness_testfmu import build_pd_fmu

ROOT = Path(__file__).resolve().parent.parent
SHORT = 0.5  # s: long enough to record, far too short to identify (35 s)
DRIVES = ("dist", "n1")


@pytest.fixture(scope="session")
def n1_dir(n1_fmus: Path) -> Path:
    """FMUs for one load, built once per session with the CLI itself (conftest.py)."""
    return n1_fmus


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLEXDRIVE_CACHE", str(tmp_path_factory.getbasetemp() / "cli_fmu_cache"))


def _drive(name: str, n1_dir: Path) -> tuple[int, Path, Path]:
    if name == "dist":
        return 3, naming.PLANT_FMU, naming.CONTROLLER_FMU
    return 1, n1_dir / "FlexibleDrive_n_loads1.fmu", n1_dir / "SensorlessPID_n_loads1.fmu"


def examples() -> list[tuple[str, int, list[str]]]:
    """(command, example number, argv without ``flexdrive``) of every --help example."""
    out = []
    for c in cli.COMMANDS:
        for i, line in enumerate(c.example.splitlines()):
            argv = shlex.split(line.strip())
            assert argv[:2] == ["flexdrive", c.name], (c.name, line)
            out.append((c.name, i, argv[1:]))
    return out


def _scenario_names(argv: list[str]) -> list[str]:
    """The scenarios a run/report/demo/sweep/identify/reference example runs."""
    cmd, rest = argv[0], argv[1:]
    if cmd == "identify":
        return ["table2_identification"]
    if cmd == "demo":
        return [rest[rest.index("--scenario") + 1] if "--scenario" in rest else "setpoint_load3"]
    pos = [a for i, a in enumerate(rest) if not a.startswith("-")
           and (i == 0 or not rest[i - 1].startswith("--"))]
    if cmd == "report" and not pos:
        return [s.name for s in list_scenarios() if s.closed_loop]
    return pos[:1] if cmd in ("run", "sweep", "reference") else pos


def _adapt(argv: list[str], n: int, plant: Path, ctrl: Path, tmp: Path,
           pd: tuple[Path, Path]) -> list[str]:
    """The example on the drive under test, short, writing into ``tmp``."""
    cmd = argv[0]
    out = [str(ROOT / a) if a.startswith("tests/") else a for a in argv]
    out = [str(pd[0]) if a == "my_pd.toml" else str(pd[1]) if a == "/tmp/PD.fmu" else a
           for a in out]
    if cmd == "build":
        if "--dest" in out:
            out[out.index("--dest") + 1] = str(tmp / "built")
        else:
            out += ["--dest", str(tmp / "built")]
        return out
    if cmd == "sweep":  # one point each, on one local worker
        if "--samples" in out:
            out[out.index("--samples") + 1] = "1"
        if "--scheduler" in out:
            i = out.index("--scheduler")
            out[i:i + 2] = ["--workers", "1"]
        out += ["--out", str(tmp / f"sweep{len(list(tmp.glob('sweep*')))}"), "--no-plots"]
        out = [a if not a.startswith("controller.controlled_mass=") else
               "controller.controlled_mass=" + ",".join(str(i) for i in range(1, n + 1))
               for a in out]
    if cmd in ("run", "report", "demo", "identify", "sweep"):
        out += ["--set", f"duration={SHORT}"]
    if cmd == "report" and "--workers" not in out:  # its sweeps' points one after the other
        out += ["--workers", "1"]
    if cmd in ("run", "report", "demo", "identify", "reference", "sweep"):
        names = _scenario_names(out)
        closed = any(load_scenario(s).closed_loop for s in names) if names else True
        if "--controller" not in out:
            out += ["--plant", str(plant)] + (["--controller", str(ctrl)] if closed else [])
        if cmd != "sweep":
            out.append("--no-progress")
    return out


def _expect(argv: list[str], n: int) -> tuple[int, str]:
    """The exit code and a piece of stderr the example must give on an n-load drive."""
    cmd = argv[0]
    if cmd in ("build", "list", "compare"):
        return 0, ""
    if "--from-csv" in argv:  # the traces of the short report before it: no forcing phase
        return 2, "the forcing phase (5) is not in the trace"
    if cmd == "run" and "my_pd.toml" in argv:  # --check: a new scenario has no reference
        return 2, "does not exist (run `flexdrive reference pd_check`)"
    names = _scenario_names(argv)
    scns = [load_scenario(s) for s in names]
    varied = " ".join(argv)
    for s in scns:
        if int(s.controller.get("controlled_mass", 1)) > n and "controlled_mass=" not in varied:
            return 2, f"controlled_mass: {s.controller['controlled_mass']} is out of range"
    if cmd == "reference" or not any(s.closed_loop for s in scns):
        return 0, ""
    return 3, "never entered its phase"


CASES = [(drive, cmd, i, argv) for drive in DRIVES for cmd, i, argv in examples()
         if not (cmd == "reference" and "--all" in argv)   # test_cli.py runs it
         and not (cmd == "build" and drive == "n1")]       # takes no FMUs: once


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One folder per drive, kept across its examples (compare reads run's trace)."""
    return {d: tmp_path_factory.mktemp(f"examples_{d}") for d in DRIVES}


@pytest.fixture(scope="module")
def pd(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from test_cli import PD_SCENARIO

    p = tmp_path_factory.mktemp("pd") / "pd_check.toml"
    p.write_text(PD_SCENARIO)
    return p, build_pd_fmu()


def test_help_lists_every_command(capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "3 the controller faulted" in out
    for c in cli.COMMANDS:
        assert c.name in out, c.name


@pytest.mark.parametrize("drive, cmd, i, argv", [
    pytest.param(*case, id=f"{case[0]}-{case[1]}{case[2]}",
                 marks=[pytest.mark.slow] if case[1] in ("sweep", "build") else [])
    for case in CASES])
def test_every_example(capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch,
                       n1_dir: Path, workdir: dict[str, Path], pd: tuple[Path, Path],
                       drive: str, cmd: str, i: int, argv: list[str]) -> None:
    n, plant, ctrl = _drive(drive, n1_dir)
    tmp = workdir[drive]
    monkeypatch.chdir(tmp)
    monkeypatch.setattr(naming, "REFERENCE_DIR", tmp / "reference")
    if cmd == "compare":  # its example's trace, full length (the run examples' are short)
        assert cli.main(["run", "plant_multisine", "--plant", str(plant), "--no-progress"]) == 0
    args = _adapt(argv, n, plant, ctrl, tmp, pd)
    code = cli.main(args)
    out, err = capsys.readouterr()
    want, said = _expect(argv, n)
    if "--from-csv" in argv and not (tmp / "runs" / f"{argv[1]}.csv").is_file():
        # the report before it stopped at a load this drive does not have
        want, said = 2, "does not exist: run without --from-csv"
    if cmd == "compare" and n != 3:  # the reference is the n = 3 plant's
        want, said = 1, "signals fail"
    assert code == want, (args, out, err)
    assert said in err, (args, err)
    if code == 3:  # the controller's phase, without -v, on one line per run
        assert "its last phase was" in err and "-v" not in err
    if cmd == "run" and code in (0, 3) and "my_pd.toml" not in argv:
        tr = read_trace(tmp / "runs" / f"{_scenario_names(argv)[0]}.csv")
        loads = {k for k in tr if k.startswith("plant.theta[")}
        assert loads <= {f"plant.theta[{j}]" for j in range(1, n + 1)} and \
            f"plant.theta[{n}]" in loads, sorted(tr)


@pytest.mark.slow
@pytest.mark.parametrize("drive", DRIVES)
def test_identify_as_its_help_says(capsys: pytest.CaptureFixture, tmp_path: Path,
                                   n1_dir: Path, drive: str) -> None:
    """`flexdrive identify` with no arguments (its own example) on each drive: exit 0,
    k_hat within 2 % of the plant's k (read from the plant FMU), no NOTES.md."""
    from harness.fmu_files import model_description

    n, plant, ctrl = _drive(drive, n1_dir)
    code = cli.main(["identify", "--out", str(tmp_path), "--no-progress",
                     "--plant", str(plant), "--controller", str(ctrl)])
    out, err = capsys.readouterr()
    assert code == 0, err
    k = float(next(v.start for v in model_description(plant).modelVariables if v.name == "k"))
    k_hat = float(out.split("k_hat  = ")[1].split()[0])
    assert abs(k_hat - k) / k < 0.02 and "NOTES.md" not in out and "current loop = " in out
    tr = read_trace(tmp_path / "identify.csv")
    assert f"plant.theta[{n}]" in tr and f"plant.theta[{n + 1}]" not in tr


def test_a_fault_exits_3_with_its_message(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    """Mode 2 with a stiffness 16 times too low drives the current into its limit: the
    controller faults; the run exits 3, prints its message and a report says fault."""
    sets = ["--set", "duration=2", "--set", "controller.mode=2",
            "--set", "controller.k_hat_start=0.01"]
    code = cli.main(["run", "setpoint_load3", "--out", str(tmp_path), "--no-progress", *sets])
    _, err = capsys.readouterr()
    assert code == 3 and "fault: " in err and "current limit" in err, err
    code = cli.main(["report", "setpoint_load3", "--out", str(tmp_path), "--no-progress",
                     "--no-plots", *sets])
    out, err = capsys.readouterr()
    assert code == 3 and "setpoint_load3: fault: " in out and "pass" not in out, out
