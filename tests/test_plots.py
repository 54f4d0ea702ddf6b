"""harness.plots: one PNG per kind, of the advertised pixel size; a clear error when a
signal or phase the figure needs is missing. Synthetic traces (no FMU runs)."""
from __future__ import annotations

import math
import re
import struct
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from harness.errors import HarnessError
from harness.plots import PlotError, figure_size_px, plot_scenario
from harness.scenarios import KINDS, parse_scenario

N = 3
DT = 0.01


def _png_size(path: Path) -> tuple[int, int]:
    """Width and height from the PNG's IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _phases(t: np.ndarray, last: int) -> np.ndarray:
    """0 before 0.05 s, experiment 1 to 1 s, experiment 2 to 3 s, then ``last``."""
    ph = np.where(t < 1.0, 1, np.where(t < 3.0, 2, last)).astype(float)
    ph[t < 0.05] = 0
    return ph


def _trace(last_phase: int, duration: float = 6.0, ref: float = math.pi / 2,
           traj: str = "move") -> dict[str, np.ndarray]:
    """A closed-loop-like trace: loads that ring and settle on ``ref``, estimates with a
    small error, every controller output the figures read."""
    rng = np.random.default_rng(0)
    t = np.round(np.arange(0.0, duration + DT / 2, DT), 9)
    ph = _phases(t, last_phase)
    tc = np.clip(t - 3.0, 0.0, None)
    if traj == "sine":
        reference = np.where(t >= 3.0, ref * np.sin(4.0 * tc), 0.0)
    else:
        reference = np.where(t >= 3.0, ref * (1.0 - np.exp(-3.0 * tc)), 0.0)
    tr: dict[str, np.ndarray] = {"time": t, "controller.phase": ph,
                                 "controller.theta_ref_traj": reference}
    tr["plant.theta_m"] = reference + 0.01 * np.sin(20 * t)
    for i in range(1, N + 1):
        th = reference + 0.02 * i * np.exp(-0.5 * tc) * np.sin(16.8 * t + i) + 0.3 * np.sin(t) * (t < 3)
        tr[f"plant.theta[{i}]"] = th
        for name, s in (("theta_hat", 1e-3), ("theta_hat_kalman", 1e-3), ("theta_hat_recursive", 5e-3)):
            tr[f"controller.{name}[{i}]"] = th + s * rng.standard_normal(t.size)
    tr["controller.theta_hat_rigid"] = tr["plant.theta[2]"] + 0.01 * t
    tr["controller.tau_ext_hat"] = np.where(t >= 4.5, 2e-3, 0.0) + 1e-4 * rng.standard_normal(t.size)
    for name, v in (("k_hat", 0.1627), ("k_hat_ci", 2e-4), ("k_hat_paper", 0.157),
                    ("B_hat", 8e-6), ("B_hat_ci", 1e-5)):
        tr[f"controller.{name}"] = np.where(ph >= 3, v, 0.0) + rng.normal(0, 1e-5)
    return tr


def _scenario(kind: str, **extra):
    data = {"name": f"synthetic_{kind}", "description": f"synthetic {kind} trace",
            "duration": 6.0, "kind": kind, "plant": {"k": 0.1627, "B": 8.82e-6}}
    data.update(extra)
    return parse_scenario(data, "test")


CASES = {
    # kind: (scenario extras, runs builder, a signal the figure needs)
    "rigid_motion": ({"controller": {"mode": 1}, "sweep": {"controller.f_init": [1.0, 6.0]}},
                     lambda s: [(p, _trace(3)) for p in s.sweep_points()],
                     "controller.theta_hat_rigid"),
    "identification": ({"controller": {"mode": 1}, "sweep": {"seed": [1, 2, 3]}},
                       lambda s: [(p, _trace(3)) for p in s.sweep_points()],
                       "controller.k_hat_ci"),
    "flexible_estimation": ({}, lambda s: [({}, _trace(5))],
                            "controller.theta_hat_recursive[2]"),
    "setpoint": ({"controller": {"controlled_mass": 2, "theta_ref": math.pi / 2}},
                 lambda s: [({}, _trace(4))], "controller.theta_hat[2]"),
    "tracking": ({"controller": {"controlled_mass": 3, "theta_ref": 0.5}},
                 lambda s: [({}, _trace(4, ref=0.5, traj="sine"))],
                 "controller.theta_ref_traj"),
    "external_torque": ({"tau_ext": [[0.0, 0.0], [4.5, 2e-3]]},
                        lambda s: [({}, _trace(4))], "controller.tau_ext_hat"),
    "plant": ({"closed_loop": False,
               "inputs": {"i_ref": {"sines": [[0.03, 1.0, 0.0]]},
                          "tau_ext": {"steps": [[0.0, 0.0], [2.0, 2e-3]]}}},
              lambda s: [({}, {k: v for k, v in _trace(0).items()
                               if k.startswith("plant.") or k == "time"})],
              "plant.theta_m"),
}


def test_every_kind_has_a_case() -> None:
    assert set(CASES) == set(KINDS)


@pytest.mark.parametrize("kind", sorted(CASES))
def test_writes_png_of_the_expected_size(kind: str, tmp_path: Path) -> None:
    extra, build, _ = CASES[kind]
    scn = _scenario(kind, **extra)
    runs = build(scn)
    out = plot_scenario(scn, runs, tmp_path / "sub" / f"{kind}.png")
    assert out == tmp_path / "sub" / f"{kind}.png"
    assert out.stat().st_size > 10_000  # a drawn figure, not an empty canvas
    assert _png_size(out) == figure_size_px(kind, len(runs))


def test_rigid_motion_grows_a_row_per_frequency() -> None:
    w1, h1 = figure_size_px("rigid_motion", 1)
    w4, h4 = figure_size_px("rigid_motion", 4)
    assert w1 == w4 and h4 > h1


@pytest.mark.parametrize("kind", sorted(CASES))
def test_missing_signal_is_named(kind: str, tmp_path: Path) -> None:
    extra, build, needed = CASES[kind]
    scn = _scenario(kind, **extra)
    runs = [(p, {k: v for k, v in tr.items() if k != needed}) for p, tr in build(scn)]
    with pytest.raises(PlotError, match=re.escape(repr(needed))) as err:
        plot_scenario(scn, runs, tmp_path / "x.png")
    assert isinstance(err.value, HarnessError)
    assert scn.name in str(err.value) and "not recorded" in str(err.value)
    assert not (tmp_path / "x.png").exists()


def test_missing_phase_is_named(tmp_path: Path) -> None:
    scn = _scenario("setpoint")
    with pytest.raises(PlotError, match=r"never entered phase 4 \(control\)"):
        plot_scenario(scn, [({}, _trace(3))], tmp_path / "x.png")
    scn = _scenario("flexible_estimation")
    with pytest.raises(PlotError, match="phase 5"):
        plot_scenario(scn, [({}, _trace(4))], tmp_path / "x.png")


def test_gap_in_the_loads_is_named(tmp_path: Path) -> None:
    scn = _scenario("setpoint")
    tr = {k: v for k, v in _trace(4).items() if k != "plant.theta[1]"}
    with pytest.raises(PlotError, match=re.escape("'plant.theta[1]'")):
        plot_scenario(scn, [({}, tr)], tmp_path / "x.png")


def test_no_runs_and_unknown_kind(tmp_path: Path) -> None:
    scn = _scenario("setpoint")
    with pytest.raises(PlotError, match="no runs"):
        plot_scenario(scn, [], tmp_path / "x.png")
    with pytest.raises(PlotError, match="no figure for kind 'bogus'"):
        plot_scenario(replace(scn, kind="bogus"), [({}, _trace(4))], tmp_path / "x.png")


def test_external_torque_needs_the_input(tmp_path: Path) -> None:
    scn = _scenario("external_torque")
    with pytest.raises(PlotError, match="no tau_ext input"):
        plot_scenario(scn, [({}, _trace(4))], tmp_path / "x.png")



# ----------------------------------------------------- what the figures show (their data)
def _draw(kind: str):
    from harness.plots import draw_scenario

    extra, build, _ = CASES[kind]
    scn = _scenario(kind, **extra)
    runs = build(scn)
    return scn, runs, draw_scenario(scn, runs)


def _lines(ax) -> dict[str, object]:
    """The axis's lines by legend label."""
    return {ln.get_label(): ln for ln in ax.get_lines()}


def _same(line, x, y) -> None:
    assert np.array_equal(np.asarray(line.get_xdata(), float), np.asarray(x, float))
    assert np.allclose(np.asarray(line.get_ydata(), float), np.asarray(y, float), rtol=0, atol=1e-12)


def _span(ax) -> tuple[float, float]:
    """The y extent of the axis's one horizontal band (axhspan)."""
    (patch,) = list(ax.patches)
    if hasattr(patch, "get_height"):         # a Rectangle (matplotlib >= 3.9)
        return float(patch.get_y()), float(patch.get_y() + patch.get_height())
    ys = np.asarray(patch.get_xy())[:, 1]    # a Polygon (older matplotlib)
    return float(np.min(ys)), float(np.max(ys))


def test_setpoint_figure_shows_the_loads_reference_and_band() -> None:
    _, runs, fig = _draw("setpoint")
    tr = runs[0][1]
    ctl = tr["controller.phase"] == 4
    t = tr["time"][ctl] - tr["time"][ctl][0]
    a, b, c = fig.axes[:3]
    la = _lines(a)
    for i in range(1, N + 1):               # (a) every load's true angle, in degrees
        _same(la[f"load {i} (true)"], t, np.degrees(tr[f"plant.theta[{i}]"][ctl]))
    _same(la["reference"], t, np.degrees(tr["controller.theta_ref_traj"][ctl]))
    _same(la["load 2 estimate (fed back)"], t, np.degrees(tr["controller.theta_hat[2]"][ctl]))
    # (b) the controlled load's true error to the set-point, inside the +-0.05 deg band
    err = np.degrees(tr["plant.theta[2]"][ctl] - math.pi / 2)
    line = _lines(b)["load 2 (true)"]
    k0 = int(np.flatnonzero(np.abs(err) < 1.0)[0])
    _same(line, t[k0:], err[k0:])
    assert _span(b) == pytest.approx((-0.05, 0.05))
    lo, hi = b.get_ylim()
    tail = np.max(np.abs(err[k0:][(len(err) - k0) // 2:]))
    assert lo == pytest.approx(-1.5 * max(0.05, tail)) and hi == pytest.approx(1.6 * 1.5 * max(0.05, tail))
    assert set(_lines(c)) >= {"load 1 (true)", "load 3 (true)"} and "load 2 (true)" not in _lines(c)


def test_tracking_figure_shows_the_error_and_its_limits() -> None:
    _, runs, fig = _draw("tracking")
    tr = runs[0][1]
    ctl = tr["controller.phase"] == 4
    t = tr["time"][ctl] - tr["time"][ctl][0]
    a, b = fig.axes[:2]
    _same(_lines(a)["reference"], t, np.degrees(tr["controller.theta_ref_traj"][ctl]))
    e = np.degrees(tr["plant.theta[3]"][ctl] - tr["controller.theta_ref_traj"][ctl])
    _same(_lines(b)["true - reference"], t, e)
    lim = 1.5 * max(0.05, np.max(np.abs(e)))
    assert b.get_ylim() == pytest.approx((-lim, lim))
    assert f"RMS {np.sqrt(np.mean(np.radians(e) ** 2)) * 180 / math.pi:.3g} deg" in b.get_title()


def test_identification_figure_shows_each_run_and_the_paper(monkeypatch) -> None:
    """On the paper's rig (a packaged scenario, dist/'s plant: here asserted) the figure
    carries the paper's Table 2; a synthetic scenario is not the paper's rig and has none."""
    from harness.scenarios import Scenario

    _, _, fig_own = _draw("identification")
    assert not [ln for ln in fig_own.axes[0].get_lines()
                if ln.get_label().startswith("paper Table 2")]
    monkeypatch.setattr(Scenario, "on_paper_rig", lambda self, point=None: True)
    _, runs, fig = _draw("identification")
    ax_k, ax_b = fig.axes[:2]
    k = [tr["controller.k_hat"][-1] for _, tr in runs]
    ci = [tr["controller.k_hat_ci"][-1] for _, tr in runs]
    (bars,) = ax_k.containers                      # the errorbar: points and their CI
    _same(bars.lines[0], [1, 2, 3], k)
    segs = bars.lines[2][0].get_segments()
    assert [s[1, 1] - s[0, 1] for s in segs] == pytest.approx([2 * c for c in ci])
    paper = [ln for ln in ax_k.get_lines() if ln.get_label().startswith("paper Table 2")][0]
    _same(paper, [1, 2, 3, 4, 5], [0.1579, 0.1533, 0.1645, 0.1511, 0.1562])
    true = _lines(ax_k)["plant's true k"]
    assert set(np.asarray(true.get_ydata(), float)) == {0.1627}


def test_rigid_motion_figure_has_a_row_per_frequency_with_the_loads() -> None:
    _, runs, fig = _draw("rigid_motion")
    assert len(fig.axes) == 2 * len(runs)
    for row, (point, tr) in enumerate(runs):
        a = fig.axes[2 * row]
        m = tr["controller.phase"] == 2
        for i in range(1, N + 1):
            _same(_lines(a)[f"load {i} (true)"], tr["time"][m], np.degrees(tr[f"plant.theta[{i}]"][m]))
        assert f"f_init = {point['controller.f_init']:g} rad/s" in a.get_title()


def test_flexible_estimation_figure_shows_each_observers_error() -> None:
    _, runs, fig = _draw("flexible_estimation")
    tr = runs[0][1]
    m = tr["controller.phase"] == 5
    t = tr["time"]
    w0 = t[m][0] + 1.0
    w = (t >= w0 - 1e-12) & (t <= w0 + 4.0 + 1e-12) & m
    for i in range(1, N + 1):
        lines = _lines(fig.axes[i])
        for obs, label in (("kalman", "Kalman observer"), ("recursive", "recursive observer (Eq. 20)")):
            e = tr[f"plant.theta[{i}]"] - tr[f"controller.theta_hat_{obs}[{i}]"]
            _same(lines[f"{label}: truth - estimate"], t[w], np.degrees(e[w]))


def test_external_torque_figure_shows_the_true_step() -> None:
    _, runs, fig = _draw("external_torque")
    tr = runs[0][1]
    ctl = tr["controller.phase"] == 4
    t = tr["time"][ctl]
    a = fig.axes[0]
    _same(_lines(a)["true tau_ext"], t, np.where(t >= 4.5 - 1e-9, 2.0, 0.0))   # mN m
    _same(_lines(a)["tau_ext_hat (estimate)"], t, 1e3 * tr["controller.tau_ext_hat"][ctl])


def test_plant_figure_shows_each_load_against_the_motor_and_the_inputs() -> None:
    _, runs, fig = _draw("plant")
    tr = runs[0][1]
    t = tr["time"]
    d = _lines(fig.axes[1])
    for i in range(1, N + 1):
        _same(d[f"load {i} - motor"], t, np.degrees(tr[f"plant.theta[{i}]"] - tr["plant.theta_m"]))
    _same(_lines(fig.axes[2])["i_ref (input)"], t, 0.03 * np.sin(t))
