"""The ``flexdrive`` CLI: help, every exit code, a failing run's report and partial trace."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from harness import cli, naming, scenarios
from harness.recording import CsvTraceWriter, read_trace, read_trace_info
from harness_testfmu import build_pd_fmu

PD_SCENARIO = """\
name = "pd_check"
description = "motor PD to 1 rad, a load torque step at 0.5 s (harness test controller)"
duration = 1.0
seed = 3
tau_ext = [[0.0, 0.0], [0.5, 1e-3]]
record = ["plant.theta_m", "plant.theta[3]", "plant.tau_ext", "controller.i_ref"]

[plant]
encoder_cpr = 8000
current_noise = 2e-3

[controller]
kp = 0.5
kd = 0.05
theta_ref = 1.0
"""


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLEXDRIVE_CACHE", str(tmp_path_factory.getbasetemp() / "cli_fmu_cache"))


@pytest.fixture(scope="module")
def pd_fmu() -> Path:
    return build_pd_fmu()


@pytest.fixture
def pd_scenario(tmp_path: Path) -> Path:
    p = tmp_path / "pd_check.toml"
    p.write_text(PD_SCENARIO)
    return p


def flexdrive(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_help_for_every_command(capsys: pytest.CaptureFixture) -> None:
    code, out, _ = flexdrive(capsys, "--help")
    assert code == 0
    for name in ("build", "list", "run", "compare", "reference", "exit codes"):
        assert name in out
    for c in cli.COMMANDS:
        code, out, _ = flexdrive(capsys, c.name, "--help")
        assert code == 0 and "example:" in out and f"flexdrive {c.name}" in out, c.name


def test_console_entry_point() -> None:
    proc = subprocess.run([sys.executable, "-c", "import sys; from harness.cli import main; "
                           "sys.exit(main(['list']))"], capture_output=True, text=True)
    assert proc.returncode == 0 and "plant_multisine" in proc.stdout
    exe = Path(sys.executable).with_name("flexdrive")
    if exe.exists():
        proc = subprocess.run([str(exe), "--help"], capture_output=True, text=True)
        assert proc.returncode == 0 and "run" in proc.stdout


def test_usage_errors_exit_2_with_one_line(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    for argv in (["run"], ["frobnicate"], ["run", "plant_multisine", "--set", "oops"],
                 ["run", "no_such_scenario"], ["compare", str(tmp_path / "a.csv"), str(tmp_path / "b.csv")],
                 ["run", "plant_multisine", "--set", "plant.kk=1", "--out", str(tmp_path)],
                 ["reference"]):
        code, _, err = flexdrive(capsys, *argv)
        assert code == 2, argv
        assert len(err.strip().splitlines()) == 1, (argv, err)
    code, _, err = flexdrive(capsys, "run", "plant_multisine", "--set", "plant.kk=1",
                             "--out", str(tmp_path))
    assert "near names: k" in err


def test_list(capsys: pytest.CaptureFixture) -> None:
    code, out, _ = flexdrive(capsys, "list")
    assert code == 0 and "plant_multisine" in out and "plant only" in out


def test_run_then_compare_pass_and_fail(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    code, out, _ = flexdrive(capsys, "run", "plant_multisine", "--out", str(tmp_path), "--no-progress")
    run_csv = tmp_path / "plant_multisine.csv"
    assert code == 0 and str(run_csv) in out and "4001 rows" in out
    ref = str(scenarios.load_scenario("plant_multisine").reference_path())
    code, out, _ = flexdrive(capsys, "compare", str(run_csv), ref, "--scenario", "plant_multisine")
    assert code == 0 and "13 of 13 signals inside" in out
    # a 0.5 % offset on one signal: exit 1, naming it, where and by how much
    tr = read_trace(run_csv)
    tr["plant.theta[3]"] = tr["plant.theta[3]"] + 0.005 * np.max(np.abs(tr["plant.theta[3]"]))
    bad = tmp_path / "bad.csv"
    w = CsvTraceWriter(bad)
    w.begin(list(tr))
    for row in np.column_stack(list(tr.values())):
        w.write([float(x) for x in row])
    w.close()
    code, out, err = flexdrive(capsys, "compare", str(bad), ref, "--scenario", "plant_multisine")
    assert code == 1
    assert "plant.theta[3]: FAIL: leaves its tube: first at t =" in out and "max excess" in out
    assert len(err.strip().splitlines()) == 1 and "plant.theta[3]" in err
    # looser default tolerance on the command line lets it through
    code, _, _ = flexdrive(capsys, "compare", str(bad), ref, "--rel", "0.02", "--abs", "0.03")
    assert code == 0


def test_run_check_fails_on_another_plant(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    code, out, err = flexdrive(capsys, "run", "plant_multisine", "--out", str(tmp_path),
                               "--no-progress", "--set", "plant.k=0.12", "--check")
    assert code == 1 and "leave their tubes" in err and "plant.theta[3]: FAIL" in out


def test_closed_loop_with_any_contract_controller(capsys: pytest.CaptureFixture, tmp_path: Path,
                                                  pd_fmu: Path, pd_scenario: Path) -> None:
    code, out, err = flexdrive(capsys, "run", str(pd_scenario), "--controller", str(pd_fmu),
                               "--out", str(tmp_path), "--no-progress")
    assert code == 0, err
    tr = read_trace(tmp_path / "pd_check.csv")
    assert list(tr) == ["time", "plant.theta_m", "plant.theta[3]", "plant.tau_ext", "controller.i_ref"]
    assert len(tr["time"]) == 1001 and tr["plant.tau_ext"][500] == 1e-3 and tr["plant.tau_ext"][499] == 0
    assert tr["plant.theta_m"][-1] > 0.3


@pytest.mark.parametrize("setting, role, step, time, said", [
    ("controller.fail_time=0.25", "controller", 250, "0.25", "refusing the step at t = 0.25"),
    ("controller.nan_time=0.25", "plant", 251, "0.251", "invalid input i_ref = nan"),
])
def test_failing_fmu_exits_2_and_keeps_the_trace(capsys: pytest.CaptureFixture, tmp_path: Path,
                                                 pd_fmu: Path, pd_scenario: Path, setting: str,
                                                 role: str, step: int, time: str, said: str) -> None:
    code, _, err = flexdrive(capsys, "run", str(pd_scenario), "--controller", str(pd_fmu),
                             "--out", str(tmp_path), "--no-progress", "--set", setting)
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert f"{role} FMU failed at step {step} (t = {time} s)" in err
    partial = tmp_path / "pd_check.partial.csv"
    assert said in err and f"partial trace: {partial} ({step + 1} rows)" in err
    assert not (tmp_path / "pd_check.csv").exists()
    part, why = read_trace_info(partial)
    assert len(part["time"]) == step + 1 and part["time"][-1] == pytest.approx(float(time), abs=1e-15)
    assert why.startswith(f"partial trace: stopped at step {step} of 1000 (t = {time} s), last "
                          f"row t = {time} s: {role} FMU failed")


def test_reference_regenerates_identical_bytes(capsys: pytest.CaptureFixture, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    committed = scenarios.load_scenario("plant_multisine").reference_path().read_bytes()
    monkeypatch.setattr(naming, "REFERENCE_DIR", tmp_path)
    # --all over two scenarios (an open-loop one and a closed-loop one): the path is the
    # same for every scenario, and tests/test_scenarios.py runs every one of them.  Only
    # the open-loop one's bytes are compared: the closed-loop one runs its first 0.5 s
    # (its length changes nothing on the path; the whole run is test_scenarios.py's).
    kept = [s if s.name == "plant_multisine" else s.with_overrides({"duration": 0.5})
            for s in scenarios.list_scenarios() if s.name in ("plant_multisine", "setpoint_load3")]
    monkeypatch.setattr(scenarios, "list_scenarios", lambda: kept)
    code, out, _ = flexdrive(capsys, "reference", "--all", "--no-progress")
    assert code == 0 and "wrote" in out
    assert (tmp_path / "plant_multisine.csv").read_bytes() == committed
    assert (tmp_path / "setpoint_load3.csv").is_file()


@pytest.mark.parametrize("sig, said", [(signal.SIGTERM, "stopped by SIGTERM"),
                                       (signal.SIGINT, "stopped by SIGINT")])
def test_a_run_stopped_by_a_signal_leaves_a_marked_partial_trace(
        capsys: pytest.CaptureFixture, tmp_path: Path, sig: signal.Signals, said: str) -> None:
    """Stopped mid-way, a run keeps every row so far under the partial name, with a last
    line saying where and why it stopped; `compare` on it fails and says so. (The run
    stops between two steps: a signal handled inside the plant's Python code would make
    the plant fail fatally instead.)"""
    env = dict(os.environ, FLEXDRIVE_CACHE=os.environ["FLEXDRIVE_CACHE"])
    proc = subprocess.Popen([sys.executable, "-m", "harness.cli", "run", "plant_multisine",
                             "--set", "duration=600", "--out", str(tmp_path), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    partial = tmp_path / "plant_multisine.partial.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if partial.is_file() and partial.stat().st_size > 400_000:   # > ~1500 rows
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert len(err.strip().splitlines()) == 1 and said in err and str(partial) in err, err
    assert not (tmp_path / "plant_multisine.csv").exists()
    traces, why = read_trace_info(partial)
    m = re.fullmatch(r"partial trace: stopped at step (\d+) of 600000 \(t = (\S+) s\), "
                     r"last row t = (\S+) s: (.*)", why)
    assert m and said in m.group(4), why
    k, last = int(m.group(1)), float(m.group(3))
    assert float(m.group(2)) == k * 1e-3
    # every row to the last is there: t_0 .. t_k (stopped after step k's row)
    assert k >= 1000 and len(traces["time"]) == k + 1 and traces["time"][-1] == last == k * 1e-3
    assert np.array_equal(traces["time"], np.arange(len(traces["time"])) * 1e-3)
    ref = str(scenarios.load_scenario("plant_multisine").reference_path())
    code, out, err = flexdrive(capsys, "compare", str(partial), ref, "--scenario", "plant_multisine")
    assert code == 1
    assert out.startswith(f"FAIL: {partial} is a partial trace: stopped at step {k} of 600000")
    assert len(err.strip().splitlines()) == 1 and "is a partial trace" in err and said in err


def test_a_reader_that_stops_early_ends_the_command_quietly() -> None:
    """``flexdrive list | head -1``: the reader closes the pipe after its line; the command
    ends with 141 (128 + SIGPIPE) and no traceback, however much it had left to write."""
    code = ("import sys; from harness import cli\n"
            "def flood(argv):\n"
            "    for _ in range(200000): cli.say('x' * 80)\n"
            "    return 0\n"
            "cli.main = flood\n"
            "cli.run([])\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, cwd=Path(__file__).resolve().parent.parent)
    p.stdout.readline()
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 141, err
    assert "Traceback" not in err, err
