"""Tube comparison (harness.comparison): the tube's construction, the structured
verdict, and that realistic tolerances pass a rerun but catch a 0.5 % offset and a
5 ms shift of a recorded plant trace."""
from __future__ import annotations


import numpy as np
import pytest

from harness.comparison import Tolerance, compare_files, compare_traces, tube
from harness.errors import HarnessError
from harness.recording import read_trace
from harness.scenarios import load_scenario, run_scenario

TOL = Tolerance(abs=1e-9, rel=1e-3, time=1e-3)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory):
    """The plant under plant_multisine's multi-sine (realistic sensors), run now, and
    the committed reference."""
    tmp = tmp_path_factory.mktemp("cmp")
    scn = load_scenario("plant_multisine")
    run = run_scenario(scn, tmp / "run.csv", progress=False, cache_dir=tmp / "cache")
    return scn, run.traces, read_trace(scn.reference_path()), tmp / "run.csv"


def test_tube_equals_a_brute_force_envelope() -> None:
    rng = np.random.default_rng(3)
    tr = np.sort(rng.uniform(0, 1, 150))
    yr = rng.normal(size=150)
    tol = Tolerance(abs=0.05, rel=0.1, time=0.013)
    t = np.linspace(0, 1, 301)
    lower, upper = tube(tr, yr, tol, t)
    dy = np.maximum(tol.abs, tol.rel * np.abs(yr))
    for j, tj in enumerate(t):
        # the band is piecewise linear: its extremes over the window are at the
        # reference points inside it and at the window's ends
        ts = np.concatenate([tr[(tr >= tj - tol.time) & (tr <= tj + tol.time)],
                             [tj - tol.time, tj + tol.time]])
        assert upper[j] == pytest.approx(np.interp(ts, tr, yr + dy).max(), abs=1e-12)
        assert lower[j] == pytest.approx(np.interp(ts, tr, yr - dy).min(), abs=1e-12)
        # and a dense sampling never exceeds it
        dense = np.linspace(tj - tol.time, tj + tol.time, 401)
        assert np.interp(dense, tr, yr + dy).max() <= upper[j] + 1e-12


def test_time_tolerance_admits_a_small_shift_of_a_step() -> None:
    t = np.arange(0, 2.0005, 1e-3)
    ref = {"time": t, "s": (t >= 1.0).astype(float)}
    late = {"time": t, "s": (t >= 1.0005).astype(float)}
    assert compare_traces(late, ref, default=Tolerance(0.0, 1e-3, 1e-3)).passed
    res = compare_traces(late, ref, default=Tolerance(0.0, 1e-3, 1e-4))
    assert not res.passed and res.signals["s"].first_time == 1.0


def test_verdict_says_where_and_how_much() -> None:
    t = np.linspace(0, 1, 1001)
    ref = {"time": t, "a": np.zeros_like(t), "b": np.ones_like(t)}
    y = np.zeros_like(t)
    y[500:503] = [0.05, 0.1, 0.05]
    res = compare_traces({"time": t, "a": y, "c": t}, ref, default=Tolerance(abs=0.01, rel=0, time=0))
    a, b = res.signals["a"], res.signals["b"]
    assert not a.passed and a.first_time == t[500] and a.n_outside == 3
    assert a.max_excess == pytest.approx(0.09) and a.max_time == t[501]
    assert (a.max_lower, a.max_upper, a.max_value) == pytest.approx((-0.01, 0.01, 0.1))
    assert not b.passed and "missing in the tested trace" in b.reason
    assert res.extra == ["c"] and not res.passed
    assert "a: FAIL" in res.summary() and "b: FAIL" in res.summary()


def test_short_trace_nan_and_bad_time_fail() -> None:
    t = np.linspace(0, 1, 101)
    ref = {"time": t, "a": np.sin(t)}
    short = compare_traces({"time": t[:60], "a": np.sin(t[:60])}, ref, default=TOL)
    assert not short.passed and "covers" in short.signals["a"].reason
    y = np.sin(t)
    y[40] = np.nan
    bad = compare_traces({"time": t, "a": y}, ref, default=TOL).signals["a"]
    assert not bad.passed and bad.first_time == t[40] and bad.max_excess == np.inf
    with pytest.raises(HarnessError, match="no 'time'"):
        compare_traces({"a": y}, ref)
    with pytest.raises(HarnessError, match="tolerance rel"):
        Tolerance(rel=-1.0)


def test_reference_passes_itself_and_a_rerun(recorded) -> None:
    scn, run, ref, run_csv = recorded
    assert compare_traces(ref, ref, default=TOL).passed
    res = compare_traces(run, ref, scn.tolerances, scn.default_tolerance)
    assert res.passed, res.summary()
    assert len(res.signals) == 13
    # the rerun is bit-identical to the committed reference
    for name in ref:
        assert np.array_equal(run[name], ref[name]), name
    assert compare_files(run_csv, scn.reference_path(), scn.tolerances,
                         scn.default_tolerance).passed


def test_catches_a_half_percent_offset_and_a_5ms_shift(recorded) -> None:
    scn, run, ref, _ = recorded
    t = ref["time"]
    assert scn.default_tolerance == TOL    # rel 1e-3, abs 1e-9, time 1 ms
    offset = {n: v if n == "time" else v + 0.005 * np.max(np.abs(v)) for n, v in ref.items()}
    scaled = {n: v if n == "time" else 1.005 * v for n, v in ref.items()}
    shifted = {n: v if n == "time" else np.interp(t - 0.005, t, v) for n, v in ref.items()}
    for name, trace in (("offset", offset), ("scaled", scaled), ("shifted", shifted)):
        res = compare_traces(trace, ref, scn.tolerances, scn.default_tolerance)
        failing = {s.name for s in res.failures}
        # every physical signal is caught, with its first exit and excess reported
        for sig in ("plant.theta_m", "plant.theta[1]", "plant.theta[2]", "plant.theta[3]",
                    "plant.omega[3]", "plant.tau_ref", "plant.omega_m_true"):
            assert sig in failing, (name, sig)
            r = res.signals[sig]
            assert r.max_excess > 0 and r.first_time is not None and r.max_time is not None
        assert len(failing) >= 12, (name, res.summary())


def test_run_check_names_other_package_versions(tmp_path) -> None:
    """`flexdrive run --check` (harness.runner.check_reference) compares a trace made
    now with the reference: it says so when the reference was made under other versions."""
    from harness.recording import package_versions, read_trace_info
    from harness.runner import check_reference
    from harness.scenarios import load_scenario

    scn = load_scenario("setpoint_load3")
    ref = scn.reference_path()
    traces, _ = read_trace_info(ref)
    same = check_reference(scn, traces, ref)
    assert same.passed and same.versions_note == ""
    numpy_now = package_versions()["numpy"]
    lines = ref.read_text().split("\n")
    assert f"numpy {numpy_now}" in lines[0]
    other = tmp_path / "other.csv"
    other.write_text("\n".join([lines[0].replace(f"numpy {numpy_now}", "numpy 1.0.0")] + lines[1:]))
    res = check_reference(scn, traces, other)
    assert res.passed and f"numpy 1.0.0 -> {numpy_now}" in res.versions_note
    assert res.summary().splitlines()[0] == res.versions_note
