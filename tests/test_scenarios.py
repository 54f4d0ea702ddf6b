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

from conftest import cores_per_worker, once_per_session
from harness.report import evaluate
from harness.runner import check_reference
from harness.scenarios import list_scenarios

SCENARIOS = {s.name: s for s in list_scenarios()}


def _reference(scn, point) -> Path:
    return scn.reference_path(point)


def _run_all(scn_point):
    """One point's traces, or the error that stopped it (as text: one scenario's failure
    fails its own tests, not every test of the session)."""
    from flexdrive_common.errors import FlexDriveError
    from harness.errors import describe
    from harness.runner import run_scenario

    scn, point = scn_point
    try:
        return run_scenario(scn.with_overrides(point), None, progress=False).traces
    except FlexDriveError as err:
        return describe(err)


def _all_scenario_runs() -> dict[str, list[tuple[dict, dict]]]:
    """Traces of every scenario point, run on Dask worker processes (fresh interpreters:
    PythonFMU FMUs of concurrent co-simulations must not share one), as many as this
    test process has cores (conftest.py's ``cores_per_worker``: under ``-n 2`` on two
    cores one, while the other worker runs other tests)."""
    import dask

    jobs = [(scn, point) for scn in SCENARIOS.values() for point in scn.sweep_points()]
    traces = dask.compute(*[dask.delayed(_run_all)(j) for j in jobs], scheduler="processes",
                          num_workers=cores_per_worker())
    out: dict[str, list[tuple[dict, dict]]] = {}
    for (scn, point), tr in zip(jobs, traces):
        out.setdefault(scn.name, []).append((point, tr))
    return out


@pytest.fixture(scope="session")
def scenario_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[tuple[dict, dict]]]:
    """:func:`_all_scenario_runs`, once per test session: under pytest-xdist the first
    worker that needs them runs them and the others read its pickle (a lock file orders
    them: conftest.py's ``once_per_session``).  The tests that use them are one
    ``xdist_group``, so one worker runs them while the other goes on with the rest."""
    return once_per_session(tmp_path_factory, "scenario_runs", lambda _: _all_scenario_runs())


def _runs(scenario_runs, name: str) -> list[tuple[dict, dict]]:
    """The scenario's runs; a run that failed fails the test with its reason."""
    runs = scenario_runs[name]
    for point, tr in runs:
        if isinstance(tr, str):
            pytest.fail(f"{name} {point} did not run: {tr}")
    return runs


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_matches_its_reference(name: str, scenario_runs) -> None:
    scn = SCENARIOS[name]
    for point, traces in _runs(scenario_runs, name):
        res = check_reference(scn, traces, _reference(scn, point))
        assert res.passed, f"{name} {point}: " + res.summary()


#: Targets this product misses today, measured and kept visible (strict: a pass fails,
#: so the mark goes once the controller meets them).
KNOWN_MISSES: dict[str, str] = {}


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_MISSES[n]))
    if n in KNOWN_MISSES else n
    for n in sorted(n for n, s in SCENARIOS.items() if s.targets)])
def test_scenario_targets_hold(name: str, scenario_runs) -> None:
    """The issue's targets, in the scenario files: k_hat within 2 %, the controlled
    load's true angle within 0.05 deg of the set-point, every load still (p2p <= 0.05
    deg over the last second), tracking RMS, tau_ext estimate."""
    report = evaluate(SCENARIOS[name], _runs(scenario_runs, name))
    failed = [f"{r.metric} = {r.value:.4g} (target {r.target})" for r in report.rows
              if r.passed is False]
    assert not failed, f"{name}: " + "; ".join(failed)


def test_reference_catches_a_half_percent_offset(scenario_runs) -> None:
    """The closed-loop tubes are wide enough for CPU-to-CPU rounding but not for a
    regression: 0.5 % more move on the controlled load leaves its tube."""
    scn = SCENARIOS["setpoint_load3"]
    (point, traces), = _runs(scenario_runs, "setpoint_load3")
    bad = dict(traces)
    bad["plant.theta[3]"] = traces["plant.theta[3]"] * 1.005
    res = check_reference(scn, bad, _reference(scn, point))
    assert not res.passed
    assert [f.name for f in res.failures] == ["plant.theta[3]"]


def test_closed_loop_csv_is_byte_identical_on_rerun(tmp_path: Path) -> None:
    """Two runs of a closed-loop scenario with the same seed write the same bytes."""
    from dataclasses import replace

    from harness.runner import run_scenario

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


@pytest.fixture(scope="module")
def fig8_cli_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path]:
    """``flexdrive run fig8_setpoint_load1 --check`` through the CLI, once for the two
    tests below (one ``xdist_group``): its exit code and its output folder."""
    from harness.cli import main

    out = tmp_path_factory.mktemp("fig8_cli")
    return main(["run", "fig8_setpoint_load1", "--out", str(out), "--check", "--no-progress"]), out


def test_cli_run_check_and_report(fig8_cli_run: tuple[int, Path], capsys) -> None:
    """Through the CLI: a paper experiment runs, matches its reference (exit 0), and its
    report from the CSV meets the targets (exit 0) and writes report.md and the plot."""
    from harness.cli import main

    rc, out_dir = fig8_cli_run
    assert rc == 0
    assert main(["report", "fig8_setpoint_load1", "--from-csv", "--out", str(out_dir)]) == 0
    out = capsys.readouterr().out
    assert "final_error_deg" in out and "fig8_setpoint_load1: pass" in out
    assert (out_dir / "report.md").read_text().count("| final_error_deg |") == 1
    assert (out_dir / "fig8_setpoint_load1.png").stat().st_size > 10_000


def test_cli_report_exits_1_when_a_target_fails(fig8_cli_run: tuple[int, Path], tmp_path: Path,
                                                capsys) -> None:
    """A target the run misses makes `report` exit 1 and name the scenario.  The run is
    fig8_setpoint_load1's through the CLI (``strict`` is that scenario under another name,
    with one target unreachable: the co-simulation is the same, so running it again would
    only repeat :func:`fig8_cli_run`); `report --from-csv` evaluates its trace against
    ``strict``'s targets."""
    import shutil
    import tomllib

    from harness.cli import main

    src = SCENARIOS["fig8_setpoint_load1"].source
    data = tomllib.loads(src.read_text())
    text = src.read_text().replace('name = "fig8_setpoint_load1"', 'name = "strict"')
    text = text.replace("max = 0.05", "max = 1e-9")  # unreachable: 1e-9 deg
    (tmp_path / "strict.toml").write_text(text)
    assert data["targets"]["final_error"]["max"] == 0.05
    assert tomllib.loads(text)["targets"]["final_error"]["max"] == 1e-9
    assert {k: v for k, v in tomllib.loads(text).items() if k not in ("name", "targets")} == \
        {k: v for k, v in data.items() if k not in ("name", "targets")}  # the same run
    rc, out_dir = fig8_cli_run
    assert rc == 0
    shutil.copy(out_dir / "fig8_setpoint_load1.csv", tmp_path / "strict.csv")
    rc = main(["report", str(tmp_path / "strict.toml"), "--from-csv", "--out", str(tmp_path),
               "--no-plots", "--no-progress"])
    assert rc == 1
    assert "targets failed in strict" in capsys.readouterr().err


def test_failing_sweep_point_exits_2_with_one_line(capsys, tmp_path: Path) -> None:
    """A sweep whose points fail (the controller refuses a step other than its
    sample_time, which only it knows) names the point and the FMU's reason on one
    stderr line and exits 2 (a run error, not a failed comparison)."""
    from harness.cli import main

    rc = main(["run", "table2_identification", "--set", "controller.sample_time=0.002",
               "--set", "duration=0.01", "--out", str(tmp_path), "--workers", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1
    assert "{'seed': 1}" in err[0] and "sample_time" in err[0] and "controller FMU failed" in err[0]
    assert f"partial trace: {tmp_path / 'table2_identification_seed1.partial.csv'}" in err[0]


# ----------------------------------------------- scenario files checked before running
BAD_TEMPLATE = """\
name = "bad"
description = "a plant-only scenario with one thing wrong"
duration = 0.01
closed_loop = false
record = ["plant.theta[3]", "plant.i_a"]
{top}
[plant]
encoder_cpr = 8000
{plant}
[inputs.i_ref]
sines = [[0.03, 1.0, 0.0]]

[tolerances]
{tol}
[sweep]
{sweep}
[targets.peak]
metric = "{metric}"
min = 0.0
"""

#: (what is wrong, template fields, the key named, the reason given)
BAD_FILES = [
    ("unknown key", {"top": "colsed_loop = true"}, "colsed_loop", "unknown key"),
    ("wrong type", {"top": 'record_every = "ten"'}, "record_every", "must be an integer"),
    ("unknown parameter", {"plant": "kk = 0.1"}, "plant.kk", "no such variable (near names: k"),
    ("an output", {"plant": "theta_m = 0.1"}, "plant.theta_m", "is of causality 'output', which takes no start value"),
    ("Real given a boolean", {"plant": "current_noise = true"}, "plant.current_noise",
     "is a Real parameter"),
    ("Integer given 2.5", {"plant": "seed = 2.5"}, "plant.seed", "2.5 is not a whole number"),
    ("out of range", {"plant": "k = -0.1"}, "plant.k", "-0.1 is out of range: must be > 0"),
    ("sweep out of range", {"sweep": '"plant.current_noise" = [1e-3, -1e-3]'},
     "sweep plant.current_noise", "-0.001 is out of range: must be >= 0"),
    ("tolerance not recorded", {"tol": '"plant.theta[1]" = { abs = 1.0 }'},
     "tolerances.'plant.theta[1]'", "the scenario does not record this signal"),
    ("unknown metric", {"metric": "peak_rad[3]"}, "targets.peak.metric",
     "'peak_rad[3]' is not a metric of kind 'plant'"),
    ("unknown kind", {"top": 'kind = "setpiont"'}, "kind", "'setpiont' is not one of"),
    ("unknown profile", {"tol": 'profile = "closed"'}, "tolerances.profile",
     "'closed' is not a profile"),
    ("unknown sweep key", {"sweep": "gain = [1, 2]"}, "sweep.gain", "unknown key"),
    ("sweep of an unknown parameter", {"sweep": '"plant.kk" = [1.0, 2.0]'}, "sweep plant.kk",
     "no such variable"),
]


@pytest.fixture
def no_fmu_may_load(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """Loading or extracting any FMU fails the test; returns the (unused) cache folder."""
    from harness import fmu, fmu_files

    def refuse(*args, **kwargs):
        raise AssertionError("an FMU was loaded before the scenario was checked")

    monkeypatch.setattr(fmu.FmuUnit, "__init__", refuse)
    monkeypatch.setattr(fmu_files, "extract_cached", refuse)
    monkeypatch.setattr(fmu, "extract_cached", refuse)
    cache = tmp_path / "cache"
    monkeypatch.setenv("FLEXDRIVE_CACHE", str(cache))
    return cache


@pytest.mark.parametrize("what, fields, key, reason", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_a_bad_scenario_is_refused_before_any_fmu_loads(what, fields, key, reason, tmp_path: Path,
                                                        capsys, no_fmu_may_load: Path) -> None:
    from harness.cli import main

    values = {"top": "", "plant": "", "tol": "", "sweep": "", "metric": "peak_abs_rad[3]"}
    path = tmp_path / "bad.toml"
    path.write_text(BAD_TEMPLATE.format(**{**values, **fields}))
    rc = main(["run", str(path), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert f"{path}: {key}: " in err[0] and reason in err[0], err[0]
    assert not no_fmu_may_load.exists() and not (tmp_path / "out").exists()


def test_the_template_itself_is_accepted(tmp_path: Path) -> None:
    """The refusals above come from the one thing wrong: the file without it runs."""
    from harness.runner import run_scenario
    from harness.scenarios import load_scenario

    path = tmp_path / "bad.toml"
    path.write_text(BAD_TEMPLATE.format(top="", plant="", tol="", sweep="",
                                        metric="peak_abs_rad[3]"))
    run = run_scenario(load_scenario(path), None, progress=False, cache_dir=tmp_path / "c")
    assert len(run.traces["time"]) == 11


def test_a_bad_set_value_is_refused_before_any_fmu_loads(capsys, no_fmu_may_load: Path) -> None:
    from harness.cli import main

    for argv, key, reason in (
            (["--set", "plant.k=-1"], "plant.k", "-1 is out of range: must be > 0"),
            (["--set", "plant.encoder_cpr=0.5"], "plant.encoder_cpr", "is not a whole number"),
            (["--set", "controller.kp=1"], "controller", "this scenario has no controller FMU")):
        rc = main(["run", "plant_multisine", "--no-progress", *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and f": {key}: " in err[0] and reason in err[0], err
    assert not no_fmu_may_load.exists()


def test_profiles_are_inherited_and_overridden(tmp_path: Path) -> None:
    """A scenario's own entries override its profile's; unset fields come from the
    effective default; the packaged closed-loop scenarios hold the profile's tubes."""
    import tomllib

    from harness import naming
    from harness.scenarios import load_scenario

    profile = tomllib.loads(naming.PROFILES.read_text())["closed_loop"]
    scn = SCENARIOS["setpoint_load3"]
    assert scn.default_tolerance.abs == profile["default"]["abs"]
    assert scn.tolerances["controller.i_ref"].abs == profile["controller.i_ref"]["abs"]
    assert scn.tolerances["controller.i_ref"].time == profile["default"]["time"]
    text = scn.source.read_text().replace('name = "setpoint_load3"', 'name = "own"').replace(
        'profile = "closed_loop"', 'profile = "closed_loop"\ndefault = { time = 5e-3 }\n'
        '"controller.i_ref" = { abs = 0.2 }')
    (tmp_path / "own.toml").write_text(text)
    own = load_scenario(tmp_path / "own.toml")
    assert own.tolerances["controller.i_ref"].abs == 0.2
    assert own.tolerances["controller.i_ref"].time == 5e-3
    assert own.default_tolerance.abs == profile["default"]["abs"]    # the profile's, kept
    assert own.tolerances["plant.theta_m"].time == 5e-3               # the new default's
    assert own.own_tolerances == ("controller.i_ref",)
    closed = [s for s in SCENARIOS.values() if s.closed_loop]
    assert len(closed) >= 11 and all(s.tolerances == scn.tolerances for s in closed)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_packaged_scenario_fits_its_fmus(name: str) -> None:
    """Names, types and ranges of every packaged scenario against dist/'s model
    descriptions (read from the zip files; no FMU runs)."""
    from harness.scenario_check import check_scenario, descriptions

    scn = SCENARIOS[name]
    check_scenario(scn, descriptions(scn))


def test_the_harness_does_not_import_the_fmus_code() -> None:
    """The report reads what it needs from the scenario, the traces and the FMUs' model
    descriptions, never from the controller's or the plant's Python modules."""
    import subprocess
    import sys

    code = ("import sys; import harness.cli, harness.report, harness.plots, harness.workflows; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('fmu_src', 'sensorless', 'plant_models')); print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


_PROBE = r"""
import json, sys
from harness.coupling import CoSimulation
from harness.errors import CoSimulationError
from harness.scenario_check import RANGES, _range
out = []
with CoSimulation(sys.argv[1], sys.argv[2], cache_dir=sys.argv[3]) as sim:
    for role, table in RANGES.items():
        unit = sim.unit(role)
        n = sum(1 for v in unit.md.modelVariables if v.name.startswith("J[") and v.causality == "parameter")
        for v in unit.md.modelVariables:
            rng = _range(role, v, n) if v.causality == "parameter" else None
            if rng is None or v.min is not None or v.max is not None:
                continue
            hi = n if rng.hi == "n" else rng.hi
            for x in ([rng.lo if rng.lo_open else rng.lo - 1] if rng.lo is not None else []) + (
                    [hi + 1] if hi is not None else []):
                x = int(x) if v.type == "Integer" else float(x)
                start = {"plant": {}, "controller": {"mode": 2, "k_hat_start": 0.1627,
                                                    "B_hat_start": 8.82e-6}}
                start[role][v.name] = x
                try:
                    sim.run(0.002, plant_start=start["plant"], controller_start=start["controller"],
                            progress=False, record=["plant.theta_m"])
                    out.append([role, v.name, x, ""])
                except CoSimulationError as err:
                    out.append([role, v.name, x, err.fmu_message])
print(json.dumps(out), flush=True)
"""


def test_the_declared_ranges_are_no_stricter_than_the_fmus(tmp_path: Path) -> None:
    """Every value just outside a range of harness.scenario_check.RANGES is one the FMU
    itself refuses at initialisation: the early check refuses nothing the FMU would
    take. (In a subprocess: each refusal leaves an abandoned PythonFMU instance.)"""
    import json
    import subprocess
    import sys

    from harness.naming import CONTROLLER_FMU, PLANT_FMU

    proc = subprocess.run([sys.executable, "-c", _PROBE, str(PLANT_FMU), str(CONTROLLER_FMU),
                           str(tmp_path / "cache")], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(results) >= 30    # every range of both tables that the FMUs have
    accepted = [f"{role}.{name} = {x}" for role, name, x, said in results if not said]
    assert not accepted, f"the FMU takes values the harness refuses: {accepted}"
    for role, name, x, said in results:   # refused for that value (the plant's seed < 0
        # fails inside numpy, unnamed: the early check is what names it)
        assert name in said or (role, name) == ("plant", "seed"), (role, name, x, said)
