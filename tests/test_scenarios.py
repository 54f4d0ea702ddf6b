"""Every packaged scenario runs through the FMUs and matches its reference trace, and
the closed-loop targets of the paper's experiments hold on the plant's ground truth.

The runs (one per scenario and sweep point) happen once per session on Dask worker
processes (harness.sweep); each test then checks one scenario.  A regression shows as a
signal leaving its tube (harness.comparison), with where and by how much.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from harness.report import evaluate
from harness.scenarios import check_reference, list_scenarios
from harness.sweep import point_label

SCENARIOS = {s.name: s for s in list_scenarios()}


def _reference(scn, point) -> Path:
    path = scn.reference_path()
    return path if not point else path.with_name(f"{path.stem}_{point_label(point)}.csv")


def _run_all(scn_point):
    from harness.scenarios import run_scenario

    scn, point = scn_point
    return run_scenario(scn.with_overrides(point), None, progress=False).traces


@pytest.fixture(scope="session")
def scenario_runs() -> dict[str, list[tuple[dict, dict]]]:
    """Traces of every scenario point, run on Dask worker processes (fresh interpreters:
    PythonFMU FMUs of concurrent co-simulations must not share one)."""
    import dask

    jobs = [(scn, point) for scn in SCENARIOS.values() for point in scn.sweep_points()]
    traces = dask.compute(*[dask.delayed(_run_all)(j) for j in jobs], scheduler="processes")
    out: dict[str, list[tuple[dict, dict]]] = {}
    for (scn, point), tr in zip(jobs, traces):
        out.setdefault(scn.name, []).append((point, tr))
    return out


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_matches_its_reference(name: str, scenario_runs) -> None:
    scn = SCENARIOS[name]
    for point, traces in scenario_runs[name]:
        res = check_reference(scn, traces, _reference(scn, point))
        assert res.passed, f"{name} {point}: " + res.summary()


#: Targets this product misses today, measured and kept visible (strict: a pass fails,
#: so the mark goes once the controller meets them).
KNOWN_MISSES = {
    "setpoint_soft_joints": "k = 0.12: the motor's encoder/friction limit cycle (~67 rad/s, "
                            "0.4 deg p-p) moves load 1 by 0.077 deg p-p > 0.05",
}


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_MISSES[n]))
    if n in KNOWN_MISSES else n
    for n in sorted(n for n, s in SCENARIOS.items() if s.targets)])
def test_scenario_targets_hold(name: str, scenario_runs) -> None:
    """The issue's targets, in the scenario files: k_hat within 2 %, the controlled
    load's true angle within 0.05 deg of the set-point, every load still (p2p <= 0.05
    deg over the last second), tracking RMS, tau_ext estimate."""
    report = evaluate(SCENARIOS[name], scenario_runs[name])
    failed = [f"{r.metric} = {r.value:.4g} (target {r.target})" for r in report.rows
              if r.passed is False]
    assert not failed, f"{name}: " + "; ".join(failed)


def test_reference_catches_a_half_percent_offset(scenario_runs) -> None:
    """The closed-loop tubes are wide enough for CPU-to-CPU rounding but not for a
    regression: 0.5 % more move on the controlled load leaves its tube."""
    scn = SCENARIOS["setpoint_load3"]
    (point, traces), = scenario_runs["setpoint_load3"]
    bad = dict(traces)
    bad["plant.theta[3]"] = traces["plant.theta[3]"] * 1.005
    res = check_reference(scn, bad, _reference(scn, point))
    assert not res.passed
    assert [f.name for f in res.failures] == ["plant.theta[3]"]


def test_closed_loop_csv_is_byte_identical_on_rerun(tmp_path: Path) -> None:
    """Two runs of a closed-loop scenario with the same seed write the same bytes."""
    from dataclasses import replace

    from harness.scenarios import run_scenario

    base = SCENARIOS["setpoint_load3"]
    base = replace(base, record=base.record + ("plant.i_a",))  # the noisy measurement too
    scn = base.with_overrides({"duration": 3.0})
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    run_scenario(scn, a, progress=False)
    run_scenario(scn, b, progress=False)
    assert a.read_bytes() == b.read_bytes()
    other = base.with_overrides({"duration": 3.0, "seed": 99})
    c = tmp_path / "c.csv"
    run_scenario(other, c, progress=False)
    assert c.read_bytes() != a.read_bytes()  # the plant's noise follows the seed


def test_sweep_runs_every_point_and_names_its_files(tmp_path: Path) -> None:
    """harness.sweep on Dask processes: one CSV per point, each with its own seed."""
    from harness.recording import read_trace
    from harness.sweep import run_sweep

    scn = SCENARIOS["table2_identification"].with_overrides({"duration": 0.5})
    runs = run_sweep(scn, tmp_path, scheduler="processes", workers=2)
    assert [r.point for r in runs] == [{"seed": s} for s in (1, 2, 3, 4, 5)]
    names = sorted(p.name for p in tmp_path.glob("*.csv"))
    assert names == [f"table2_identification_seed{s}.csv" for s in (1, 2, 3, 4, 5)]
    for r in runs:
        assert np.array_equal(read_trace(r.csv_path)["controller.i_ref"], r.traces["controller.i_ref"])


def test_cli_run_check_and_report(tmp_path: Path, capsys) -> None:
    """Through the CLI: a paper experiment runs, matches its reference (exit 0), and its
    report from the CSV meets the targets (exit 0) and writes report.md and the plot."""
    from harness.cli import main

    assert main(["run", "fig8_setpoint_load1", "--out", str(tmp_path), "--check",
                 "--no-progress"]) == 0
    assert main(["report", "fig8_setpoint_load1", "--from-csv", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "final_error_deg" in out and "fig8_setpoint_load1: pass" in out
    assert (tmp_path / "report.md").read_text().count("| final_error_deg |") == 1
    assert (tmp_path / "fig8_setpoint_load1.png").stat().st_size > 10_000


def test_cli_report_exits_1_when_a_target_fails(tmp_path: Path, capsys) -> None:
    """A target the run misses makes `report` exit 1 and name the scenario."""
    import tomllib

    from harness.cli import main

    src = SCENARIOS["fig8_setpoint_load1"].source
    data = tomllib.loads(src.read_text())
    text = src.read_text().replace('name = "fig8_setpoint_load1"', 'name = "strict"')
    text = text.replace("max = 0.05", "max = 1e-9")  # unreachable: 1e-9 deg
    (tmp_path / "strict.toml").write_text(text)
    assert data["targets"]["final_error"]["max"] == 0.05
    rc = main(["report", str(tmp_path / "strict.toml"), "--out", str(tmp_path), "--no-plots",
               "--no-progress"])
    assert rc == 1
    assert "targets failed in strict" in capsys.readouterr().err


def test_failing_sweep_point_exits_2_with_one_line(capsys) -> None:
    """A sweep whose points fail (the plant refuses k = -1) names the point and the FMU's
    reason on one stderr line and exits 2 (a run error, not a failed comparison)."""
    from harness.cli import main

    rc = main(["run", "table2_identification", "--set", "plant.k=-1", "--set", "duration=0.01",
               "--out", "/tmp/flexdrive_failing_sweep"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1
    assert "{'seed': 1}" in err[0] and "invalid parameter k = -1.0" in err[0]
