"""Trajectory tracking of one load (the paper's Fig. 10): RMS and peak error of the true
angle against the controller's reference."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from harness import metrics as M
from harness.figures import (BAND_DEG, SMOOTH, Ctx, color, deg, first_run, moving_mean, style)
from harness.kinds.base import K_METRICS, Kind, Row, Runs, Trace, controlled_load, k_rows

if TYPE_CHECKING:
    from harness.scenarios import Scenario


def tracking_errors(trace: Trace, load: int, t0: float, t1: float | None = None) -> tuple[float, float]:
    """RMS and peak (deg) of the true angle of ``load`` minus the controller's reference."""
    m = M.window(trace, t0, t1)
    e = M.signal(trace, f"plant.theta[{load}]")[m] - M.signal(trace, "controller.theta_ref_traj")[m]
    return math.degrees(M.rms(e)), math.degrees(float(np.max(np.abs(e))))


def rows(scn: "Scenario", runs: Runs) -> list[Row]:
    """k_hat's error and the RMS and peak of the true angle minus the reference."""
    _, tr = runs[0]
    load = controlled_load(scn)
    t0 = M.control_start(tr)
    rms, peak = tracking_errors(tr, load, t0)
    return [*k_rows(scn, tr),
            Row("tracking_rms_deg", rms, "deg", "shown, not quantified (Fig. 10)"),
            Row("tracking_peak_deg", peak, "deg", "shown, not quantified (Fig. 10)")]


def plot(ctx: Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = first_run(runs)
    load = controlled_load(ctx.scn)
    m, t, t0 = ctx.control_window(tr)
    ref = ctx.sig(tr, "controller.theta_ref_traj")[m]
    th = ctx.sig(tr, f"plant.theta[{load}]")[m]
    est = ctx.sig(tr, f"controller.theta_hat[{load}]")[m]
    a, b = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    a.plot(t, deg(ref), color="tab:red", lw=4.0, alpha=0.35, label="reference")
    a.plot(t, deg(est), "k--", lw=0.7, alpha=0.6, label=f"load {load} estimate (fed back)")
    a.plot(t, deg(th), color=color(load), lw=1.2, label=f"load {load} (true)")
    a.set_title(f"(a) load {load} tracks the reference on its estimate (control from "
                f"t = {t0:.2f} s)", fontsize=9)
    style(a, "angle (deg)", "")
    e = th - ref
    e_est = deg(est - ref)
    b.plot(t, moving_mean(t, e_est, SMOOTH), "k--", lw=0.9, zorder=2,
           label=f"estimate - reference (what the loop sees), {SMOOTH:g} s mean "
                 f"(raw spread {np.std(e_est):.2g} deg)")
    b.plot(t, deg(e), color=color(load), lw=1.3, zorder=3, label="true - reference")
    b.axhline(0.0, color="k", lw=0.6)
    lim = 1.5 * max(BAND_DEG, float(np.max(np.abs(deg(e)))))
    b.set_ylim(-lim, lim)  # scaled to the true error; the noisier estimate may leave the view
    b.set_title(f"(b) tracking error: RMS {math.degrees(M.rms(e)):.3g} deg, peak "
                f"{math.degrees(float(np.max(np.abs(e)))):.3g} deg", fontsize=9)
    style(b, "error (deg)", "time since the control phase began (s)")
    return note


KIND = Kind("tracking", (*K_METRICS, "tracking_rms_deg", "tracking_peak_deg"), rows, plot,
            lambda s: "cf. the paper's Fig. 10 (trajectory tracking)", (11.0, 7.5))
