"""Reports: each scenario's metrics against the plant's ground truth, beside the paper.

:func:`evaluate` turns a scenario's runs (one per sweep point) into a
:class:`ScenarioReport`: rows of (metric, paper's figure, this run's value, target,
pass), evaluated by the scenario's ``kind``; :func:`to_markdown` writes the table and
:mod:`harness.plots` the figures.  Targets in the scenario file name a metric of the
kind (the ``metric`` key) and give ``min`` and/or ``max``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from harness import metrics as M
from harness.errors import HarnessError
from harness.scenarios import PLANT_FMU, Scenario

Trace = Mapping[str, np.ndarray]

#: The paper's numbers (SI; the stiffness in N m/rad at the 10 mm lever arm of NOTES.md).
PAPER = {
    "k_theory": 0.1627,            # Eq. (23): 1.627 kN/m
    "k_table2": (0.1579, 0.1533, 0.1645, 0.1511, 0.1562),   # Table 2, 1.579 ... kN/m
    "B_table2": (8.8e-6, 8.7e-6, 8.8e-6, 8.9e-6, 8.9e-6),   # Table 2, 0.088 ... N s/m
    "final_error_deg": {1: 0.1, 2: 0.15},                    # Fig. 8, Fig. 9
    "rigid_valid_below": 4.0,                                # Sec. 4.1, rad/s
}


@dataclass
class Row:
    """One line of a report: a metric, the paper's figure, ours, the target."""

    metric: str
    value: float
    unit: str = ""
    paper: str = ""
    target: str = ""
    passed: bool | None = None


@dataclass
class ScenarioReport:
    """The metrics of one scenario."""

    scenario: Scenario
    rows: list[Row] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        """No target failed."""
        return all(r.passed is not False for r in self.rows)

    def value(self, metric: str) -> float:
        """The value of ``metric`` (the first row of that name)."""
        for r in self.rows:
            if r.metric == metric:
                return r.value
        raise HarnessError(f"{self.scenario.name}: no metric {metric!r} "
                           f"(has {[r.metric for r in self.rows]})")


@lru_cache(maxsize=4)
def _plant_defaults(path: str) -> dict[str, float]:
    from fmpy import read_model_description

    md = read_model_description(path)
    return {v.name: float(v.start) for v in md.modelVariables
            if v.causality == "parameter" and v.start is not None}


def plant_parameter(scn: Scenario, name: str, point: Mapping[str, Any] | None = None,
                    plant_fmu: Path = PLANT_FMU) -> float:
    """The plant's true ``name`` in this run: the sweep point's, the scenario's, or the
    FMU's default."""
    point = point or {}
    if f"plant.{name}" in point:
        return float(point[f"plant.{name}"])
    if name in scn.plant:
        return float(scn.plant[name])
    return _plant_defaults(str(plant_fmu))[name]


def controller_value(scn: Scenario, name: str, default: float) -> float:
    """A controller start value of the scenario (or ``default``)."""
    return float(scn.controller.get(name, default))


# ---------------------------------------------------------------------------- kinds
def _k_error_pct(scn: Scenario, tr: Trace, point: Mapping[str, Any] | None = None) -> float:
    return 100.0 * M.relative_error(M.final_value(tr, "controller.k_hat"),
                                    plant_parameter(scn, "k", point))


def _k_rows(scn: Scenario, tr: Trace, point: Mapping[str, Any] | None = None) -> list[Row]:
    e = _k_error_pct(scn, tr, point)
    return [Row("k_hat_error_pct", e, "%", "-3.7 (Table 2 mean vs Eq. 23)"),
            Row("k_hat_abs_error_pct", abs(e), "%", "3.7")]


def _setpoint(scn: Scenario, runs: Sequence[tuple[dict, Trace]]) -> list[Row]:
    """Per run: k_hat error, final error, residual vibration, settling, overshoot and
    both observers' errors; with a sweep, each run's rows carry the point and the rows
    without a suffix are the worst over the runs (what targets check)."""
    per_run = [_setpoint_run(scn, p, tr) for p, tr in runs]
    if len(per_run) == 1:
        return per_run[0]
    rows = []
    for (point, _), run_rows in zip(runs, per_run):
        label = ",".join(f"{k.split('.')[-1]}={v}" for k, v in point.items())
        rows += [Row(f"{r.metric}[{label}]", r.value, r.unit, r.paper) for r in run_rows]
    for r in per_run[0]:
        if r.metric in ("k_hat_abs_error_pct", "final_error_deg", "residual_p2p_deg",
                        "settling_time", "overshoot_pct"):
            worst = max(rr.value for run_rows in per_run for rr in run_rows if rr.metric == r.metric)
            rows.append(Row(r.metric, worst, r.unit, "worst of the runs"))
    return rows


def _setpoint_run(scn: Scenario, point: Mapping[str, Any], tr: Trace) -> list[Row]:
    load = int(point.get("controller.controlled_mass", controller_value(scn, "controlled_mass", 3)))
    n = sum(1 for k in tr if k.startswith("plant.theta["))
    ref = float(point.get("controller.theta_ref", controller_value(scn, "theta_ref", math.pi / 2)))
    sp = M.setpoint_metrics(tr, load, n, ref)
    t0 = M.control_start(tr)
    paper = PAPER["final_error_deg"].get(load)
    return [
        *_k_rows(scn, tr, point),
        Row("final_error_deg", abs(sp.final_error_deg), "deg",
            f"{paper} (Fig. {7 + load})" if paper else ""),
        Row("residual_p2p_deg", max(sp.residual_p2p_deg), "deg", "not given"),
        Row("settling_time", sp.settling_time, "s", "not given"),
        Row("overshoot_pct", sp.overshoot_pct, "%", "not given"),
        *[Row(f"estimate_rms_deg[{obs}][{i}]", math.degrees(e), "deg", "")
          for obs in ("kalman", "recursive") if f"controller.theta_hat_{obs}[1]" in tr
          for i, e in enumerate(M.estimation_errors(tr, n, obs, t0), start=1)],
    ]


def _tracking(scn: Scenario, runs: Sequence[tuple[dict, Trace]]) -> list[Row]:
    _, tr = runs[0]
    load = int(controller_value(scn, "controlled_mass", 3))
    t0 = M.control_start(tr)
    rms, peak = M.tracking_errors(tr, load, t0)
    return [*_k_rows(scn, tr),
            Row("tracking_rms_deg", rms, "deg", "shown, not quantified (Fig. 10)"),
            Row("tracking_peak_deg", peak, "deg", "shown, not quantified (Fig. 10)")]


def _identification(scn: Scenario, runs: Sequence[tuple[dict, Trace]]) -> list[Row]:
    ks = [M.final_value(tr, "controller.k_hat") for _, tr in runs]
    Bs = [M.final_value(tr, "controller.B_hat") for _, tr in runs]
    kp = [M.final_value(tr, "controller.k_hat_paper") for _, tr in runs]
    errs = [_k_error_pct(scn, tr, p) for p, tr in runs]
    k_mean, k_sd = M.spread(ks)
    B_mean, B_sd = M.spread(Bs)
    kp_mean, kp_sd = M.spread(kp)
    pk_mean, pk_sd = M.spread(PAPER["k_table2"])
    pB_mean, pB_sd = M.spread(PAPER["B_table2"])
    rows = [Row(f"k_hat[run {i + 1}]", k, "N.m/rad", f"{PAPER['k_table2'][i]:.4f}")
            for i, k in enumerate(ks)]
    B_true = [plant_parameter(scn, "B", p) for p, _ in runs]
    if all("controller.B_hat_ci" in tr for _, tr in runs):
        inside = sum(abs(M.final_value(tr, "controller.B_hat") - b) <= M.final_value(tr, "controller.B_hat_ci")
                     for (_, tr), b in zip(runs, B_true))
        rows.append(Row("B_true_inside_ci_runs", float(inside), f"of {len(runs)}", "no interval given"))
    rows += [
        Row("B_hat_error_mean", B_mean - float(np.mean(B_true)), "N.m.s/rad",
            "~0 (Table 2 mean is the theory's 0.0882 N s/m)"),
        Row("k_hat_mean", k_mean, "N.m/rad", f"{pk_mean:.4f} (Eq. 24)"),
        Row("k_hat_spread", k_sd, "N.m/rad", f"{pk_sd:.4f}"),
        Row("k_hat_error_pct", max(errs, key=abs), "%",
            f"{100 * (pk_mean - PAPER['k_theory']) / PAPER['k_theory']:.1f} (vs Eq. 23)"),
        Row("k_hat_abs_error_pct", max(abs(e) for e in errs), "%", "3.7 (mean), 7.1 (worst run)"),
        Row("k_hat_paper_method_mean", kp_mean, "N.m/rad", "the paper's Eq. 15, gamma-corrected"),
        Row("B_hat_mean", B_mean, "N.m.s/rad", f"{pB_mean:.3g} (Eq. 25)"),
        Row("B_hat_spread", B_sd, "N.m.s/rad", f"{pB_sd:.2g}"),
    ]
    return rows


#: Relative RMS error (of the sine's RMS) below which Eq. 10 counts as valid here.
RIGID_VALID_PCT = 10.0


def _sine_amplitude() -> float:
    """Motor-angle amplitude (rad) of experiment 2's single sine (its default)."""
    import inspect

    from fmu_src.sensorless_identification import ChainExperiment

    return float(inspect.signature(ChainExperiment).parameters["sine_amplitude"].default)


def _rigid_motion(scn: Scenario, runs: Sequence[tuple[dict, Trace]]) -> list[Row]:
    rows = []
    sine_rms = _sine_amplitude() / math.sqrt(2.0)
    for point, tr in runs:
        f = float(point.get("controller.f_init", controller_value(scn, "f_init", 1.0)))
        m, th = M.rigid_motion_fitted(tr)
        n = sum(1 for k in tr if k.startswith("plant.theta["))
        worst = max(M.rms(th - M.signal(tr, f"plant.theta[{i}]")[m]) for i in range(1, n + 1))
        flex = M.rms(M.signal(tr, "plant.theta_m")[m] - M.signal(tr, f"plant.theta[{n}]")[m])
        rel = 100.0 * worst / sine_rms
        paper = "valid" if f < PAPER["rigid_valid_below"] else "not valid"
        ours = "valid" if rel < RIGID_VALID_PCT else "not valid"
        rows.append(Row(f"rigid_rms_error_rad[f={f:g}]", worst, "rad", f"{paper} (Fig. 5)"))
        rows.append(Row(f"rigid_rel_error_pct[f={f:g}]", rel, "%",
                        f"{paper}; here {ours} (threshold {RIGID_VALID_PCT:g} % of the sine's RMS)"))
        rows.append(Row(f"chain_flex_rms_rad[f={f:g}]", flex, "rad", ""))
    return rows


def _flexible_estimation(scn: Scenario, runs: Sequence[tuple[dict, Trace]]) -> list[Row]:
    _, tr = runs[0]
    phase = M.signal(tr, "controller.phase")
    idx = np.flatnonzero(phase == 5)
    if idx.size == 0:
        raise M.MetricError(f"{scn.name}: the forcing phase (5) is not in the trace")
    t = M.signal(tr, "time")
    t0 = float(t[idx[0]]) + 1.0  # past the first second's transient
    n = sum(1 for k in tr if k.startswith("plant.theta["))
    m = M.window(tr, t0)
    rows = [Row(f"deflection_rms_deg[{i}]", math.degrees(M.rms(
        M.signal(tr, f"plant.theta[{i}]")[m] - M.signal(tr, "plant.theta_m")[m])), "deg",
        "") for i in range(1, n + 1)]
    for obs in ("kalman", "recursive"):
        for i, e in enumerate(M.estimation_errors(tr, n, obs, t0), start=1):
            rows.append(Row(f"rms_error_deg[{obs}][{i}]", math.degrees(e), "deg",
                            "'seems identical' (Fig. 7)"))
    return rows


def _external_torque(scn: Scenario, runs: Sequence[tuple[dict, Trace]]) -> list[Row]:
    _, tr = runs[0]
    sig = scn.inputs.get("tau_ext")
    if sig is None or not sig.steps:
        raise M.MetricError(f"{scn.name}: the scenario has no tau_ext step")
    t_step, value = sig.steps[-1]
    t = M.signal(tr, "time")
    before = M.window(tr, t_step - 2.0, t_step - 1e-9)
    after = M.window(tr, t[-1] - 2.0)
    est = M.signal(tr, "controller.tau_ext_hat")
    load = int(controller_value(scn, "controlled_mass", 3))
    ref = controller_value(scn, "theta_ref", math.pi / 2)
    err = math.degrees(float(np.mean(M.signal(tr, f"plant.theta[{load}]")[after])) - ref)
    return [Row("tau_ext_true", float(value), "N.m", "step at t = %g s" % t_step),
            Row("tau_ext_hat_before", float(np.mean(est[before])), "N.m", "truth 0"),
            Row("tau_ext_hat_after", float(np.mean(est[after])), "N.m"),
            Row("tau_ext_error_pct", 100.0 * (float(np.mean(est[after])) - value) / value, "%",
                "'possible' (Sec. 5)"),
            Row("tau_ext_abs_error_pct", 100.0 * abs(float(np.mean(est[after])) - value) / abs(value),
                "%", ""),
            Row("final_error_deg", abs(err), "deg", "")]


def _plant(scn: Scenario, runs: Sequence[tuple[dict, Trace]]) -> list[Row]:
    _, tr = runs[0]
    n = sum(1 for k in tr if k.startswith("plant.theta["))
    return [Row(f"peak_abs_rad[{i}]", float(np.max(np.abs(M.signal(tr, f"plant.theta[{i}]")))), "rad")
            for i in range(1, n + 1)]


KIND_METRICS: dict[str, Callable[[Scenario, Sequence[tuple[dict, Trace]]], list[Row]]] = {
    "setpoint": _setpoint, "tracking": _tracking, "identification": _identification,
    "rigid_motion": _rigid_motion, "flexible_estimation": _flexible_estimation,
    "external_torque": _external_torque, "plant": _plant,
}


def evaluate(scn: Scenario, runs: Sequence[tuple[dict, Trace]]) -> ScenarioReport:
    """Metrics of ``runs`` (``(sweep point, traces)`` pairs) and the scenario's targets."""
    rows = KIND_METRICS[scn.kind](scn, runs)
    report = ScenarioReport(scn, rows)
    for name, tgt in scn.targets.items():
        try:
            row = next(r for r in rows if r.metric == tgt["metric"])
        except StopIteration:
            raise HarnessError(f"{scn.name}: target {name!r} names metric {tgt['metric']!r}, "
                               f"which a {scn.kind!r} scenario does not compute "
                               f"({', '.join(r.metric for r in rows)})") from None
        lo, hi = tgt.get("min"), tgt.get("max")
        row.passed = (lo is None or row.value >= lo) and (hi is None or row.value <= hi)
        row.target = " ".join(s for s in ((f">= {lo:g}" if lo is not None else ""),
                                          (f"<= {hi:g}" if hi is not None else "")) if s)
    return report


def _fmt(x: float) -> str:
    if math.isinf(x):
        return "never"
    return f"{x:.4g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.3e}"


def to_markdown(reports: Sequence[ScenarioReport], figures: Mapping[str, Path] | None = None) -> str:
    """The reports as Markdown: one table per scenario, beside the paper's figures."""
    lines = ["# Sensorless flexible drive: report", ""]
    for rep in reports:
        scn = rep.scenario
        verdict = "pass" if rep.passed else "**FAIL**"
        lines += [f"## {scn.name} ({verdict})", "", scn.description, "",
                  "| metric | this product | unit | paper | target | |",
                  "|---|---|---|---|---|---|"]
        for r in rep.rows:
            mark = "" if r.passed is None else ("ok" if r.passed else "**fail**")
            lines.append(f"| {r.metric} | {_fmt(r.value)} | {r.unit} | {r.paper} | {r.target} | {mark} |")
        if figures and scn.name in figures:
            lines += ["", f"![{scn.name}]({figures[scn.name].name})"]
        lines.append("")
    return "\n".join(lines)


def to_text(reports: Sequence[ScenarioReport]) -> str:
    """A plain-text table for the terminal."""
    out = []
    for rep in reports:
        out.append(f"{rep.scenario.name}: {'pass' if rep.passed else 'FAIL'}")
        w = max((len(r.metric) for r in rep.rows), default=10)
        for r in rep.rows:
            mark = "" if r.passed is None else ("  ok" if r.passed else "  FAIL")
            tgt = f"  target {r.target}" if r.target else ""
            pap = f"  paper: {r.paper}" if r.paper else ""
            out.append(f"  {r.metric:<{w}}  {_fmt(r.value):>10} {r.unit:<9}{pap}{tgt}{mark}")
    return "\n".join(out)
