"""A torque step on the last load (the paper's Sec. 5, no figure): tau_ext_hat against the
truth, the controlled load's error."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from harness import metrics as M
from harness.figures import BAND_DEG, Ctx, color, deg, first_run, style
from harness.kinds.base import Kind, Row, Runs, controlled_load, set_point

if TYPE_CHECKING:
    from harness.scenarios import Scenario


def rows(scn: "Scenario", runs: Runs) -> list[Row]:
    """tau_ext_hat before and after the last step of the scenario's tau_ext, its error,
    and the controlled load's final error."""
    _, tr = runs[0]
    sig = scn.inputs.get("tau_ext")
    if sig is None or not sig.steps:
        raise M.MetricError(f"{scn.name}: the scenario has no tau_ext step")
    t_step, value = sig.steps[-1]
    t = M.signal(tr, "time")
    before = M.window(tr, t_step - 2.0, t_step - 1e-9)
    after = M.window(tr, t[-1] - 2.0)
    est = M.signal(tr, "controller.tau_ext_hat")
    load = controlled_load(scn)
    ref = set_point(scn)
    err = math.degrees(float(np.mean(M.signal(tr, f"plant.theta[{load}]")[after])) - ref)
    return [Row("tau_ext_true", float(value), "N.m", "step at t = %g s" % t_step),
            Row("tau_ext_hat_before", float(np.mean(est[before])), "N.m", "truth 0"),
            Row("tau_ext_hat_after", float(np.mean(est[after])), "N.m"),
            Row("tau_ext_error_pct", 100.0 * (float(np.mean(est[after])) - value) / value, "%",
                "'possible' (Sec. 5)"),
            Row("tau_ext_abs_error_pct", 100.0 * abs(float(np.mean(est[after])) - value) / abs(value),
                "%", ""),
            Row("final_error_deg", abs(err), "deg", "")]


def plot(ctx: Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = first_run(runs)
    sig = ctx.scn.inputs.get("tau_ext")
    if sig is None:
        raise ctx.fail("the scenario has no tau_ext input (set `tau_ext` or [inputs.tau_ext])")
    load = controlled_load(ctx.scn)
    ref = set_point(ctx.scn)
    m, t, t0 = ctx.control_window(tr)
    t_abs = ctx.sig(tr, "time")[m]
    tau_hat = ctx.sig(tr, "controller.tau_ext_hat")[m]
    th = ctx.sig(tr, f"plant.theta[{load}]")[m]
    est = ctx.sig(tr, f"controller.theta_hat[{load}]")[m]
    tau = np.array([sig(float(x)) for x in t_abs])
    a, b = fig.subplots(2, 1, sharex=True)
    a.plot(t_abs, 1e3 * tau, color="k", lw=1.4, label="true tau_ext")
    a.plot(t_abs, 1e3 * tau_hat, color="tab:blue", lw=0.9, label="tau_ext_hat (estimate)")
    a.set_title("(a) external torque on the last load, estimated from the actuator alone",
                fontsize=9)
    style(a, "torque (mN m)", "")
    b.axhspan(-BAND_DEG, BAND_DEG, color="tab:green", alpha=0.15, label=f"+-{BAND_DEG} deg band")
    b.plot(t_abs, deg(th - ref), color=color(load), lw=1.1, label=f"load {load} (true)")
    b.plot(t_abs, deg(est - ref), "k--", lw=0.8, label=f"load {load} estimate")
    settle = t_abs >= t_abs[0] + 0.3 * (t_abs[-1] - t_abs[0])
    lim = 1.3 * max(BAND_DEG, float(np.max(np.abs(deg(th - ref)[settle]))),
                    float(np.max(np.abs(deg(est - ref)[settle]))))
    b.set_ylim(-lim, lim)
    b.set_title(f"(b) load {load} near its set-point {math.degrees(ref):g} deg "
                f"(control from t = {t0:.2f} s)", fontsize=9)
    style(b, "angle - set-point (deg)")
    return note


KIND = Kind("external_torque", ("tau_ext_true", "tau_ext_hat_before", "tau_ext_hat_after",
                                "tau_ext_error_pct", "tau_ext_abs_error_pct", "final_error_deg"),
            rows, plot, lambda s: "external torque estimate (the paper's Sec. 5; no figure)",
            (11.0, 7.5))
