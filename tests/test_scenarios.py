"""Every packaged scenario runs through the FMUs and matches its reference trace, and
the closed-loop targets of the paper's experiments hold on the plant's ground truth.

The runs (one per scenario and sweep point) happen once per session on Dask worker
processes (harness.sweep); each test then checks one scenario.  A regression shows as a
signal leaving its tube (harness.comparison), with where and by how much.
"""
from __future__ import annotations

from pathlib import Path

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


@pytest.mark.parametrize("name", sorted(n for n, s in SCENARIOS.items() if s.targets))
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
