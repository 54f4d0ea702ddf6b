"""Set-point of one load (the paper's Fig. 8, 9): final error, residual vibration,
settling, overshoot, both observers' errors; the figure magnifies the end of the move."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from harness import metrics as M
from harness.figures import (BAND_DEG, SMOOTH, Ctx, color, deg, first_run, moving_mean, style)
from harness.kinds.base import (K_METRICS, Kind, Row, Runs, Trace, controlled_load, k_rows,
                                n_loads, set_point)

if TYPE_CHECKING:
    from harness.scenarios import Scenario

#: The paper's steady-state errors (deg): Fig. 8 (load 1), Fig. 9 (load 2).
PAPER_FINAL_ERROR_DEG = {1: 0.1, 2: 0.15}
#: Metrics a sweep reports as the worst over its runs (what targets check).
WORST_OF_RUNS = ("k_hat_abs_error_pct", "final_error_deg", "residual_p2p_deg",
                 "settling_time", "overshoot_pct")


@dataclass(frozen=True)
class SetpointMetrics:
    """How a set-point move ended, on the plant's true angles."""

    final_error_deg: float
    residual_p2p_deg: tuple[float, ...]
    settling_time: float
    overshoot_pct: float


def setpoint_metrics(trace: Trace, load: int, n: int, theta_ref: float,
                     band_deg: float = 0.05, last: float = 1.0) -> SetpointMetrics:
    """Final error, residual vibration, settling time and overshoot of a set-point run.

    Args:
        load: the controlled load (1..n).
        theta_ref: its set-point (rad).
        band_deg: settling band around the set-point (deg).
        last: length of the final window for the error and the peak-to-peak (s).
    """
    t = M.signal(trace, "time")
    t_start = M.control_start(trace)
    end = M.window(trace, t[-1] - last)
    th = M.signal(trace, f"plant.theta[{load}]")
    final = math.degrees(float(np.mean(th[end])) - theta_ref)
    p2p = tuple(math.degrees(float(np.ptp(M.signal(trace, f"plant.theta[{i}]")[end])))
                for i in range(1, n + 1))
    ctl = M.window(trace, t_start)
    err = np.degrees(th[ctl] - theta_ref)
    outside = np.flatnonzero(np.abs(err) > band_deg)
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] == err.size - 1:
        settle = math.inf
    else:
        settle = float(t[ctl][outside[-1] + 1] - t_start)
    start_angle = float(th[ctl][0])
    move = theta_ref - start_angle
    if abs(move) > 0:
        over = float(np.max((th[ctl] - theta_ref) * math.copysign(1.0, move)))
        overshoot = max(0.0, 100.0 * over / abs(move))
    else:
        overshoot = 0.0
    return SetpointMetrics(final, p2p, settle, overshoot)


def rows(scn: "Scenario", runs: Runs) -> list[Row]:
    """Per run: k_hat error, final error, residual vibration, settling, overshoot and
    both observers' errors; with a sweep, each run's rows carry the point and the rows
    without a suffix are the worst over the runs (what targets check)."""
    per_run = [_run_rows(scn, p, tr) for p, tr in runs]
    if len(per_run) == 1:
        return per_run[0]
    out = []
    for (point, _), run_rows in zip(runs, per_run):
        label = ",".join(f"{k.split('.')[-1]}={v}" for k, v in point.items())
        out += [Row(f"{r.metric}[{label}]", r.value, r.unit, r.paper) for r in run_rows]
    for r in per_run[0]:
        if r.metric in WORST_OF_RUNS:
            worst = max(rr.value for run_rows in per_run for rr in run_rows if rr.metric == r.metric)
            out.append(Row(r.metric, worst, r.unit, "worst of the runs"))
    return out


def _run_rows(scn: "Scenario", point: Mapping[str, Any], tr: Trace) -> list[Row]:
    load = controlled_load(scn, point)
    n = n_loads(tr)
    ref = set_point(scn, point)
    sp = setpoint_metrics(tr, load, n, ref)
    t0 = M.control_start(tr)
    paper = PAPER_FINAL_ERROR_DEG.get(load)
    return [
        *k_rows(scn, tr, point),
        Row("final_error_deg", abs(sp.final_error_deg), "deg",
            f"{paper} (Fig. {7 + load})" if paper else ""),
        Row("residual_p2p_deg", max(sp.residual_p2p_deg), "deg", "not given"),
        Row("settling_time", sp.settling_time, "s", "not given"),
        Row("overshoot_pct", sp.overshoot_pct, "%", "not given"),
        *[Row(f"estimate_rms_deg[{obs}][{i}]", math.degrees(e), "deg", "")
          for obs in ("kalman", "recursive") if f"controller.theta_hat_{obs}[1]" in tr
          for i, e in enumerate(M.estimation_errors(tr, n, obs, t0), start=1)],
    ]


def plot(ctx: Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = first_run(runs)
    n = ctx.n_loads(tr)
    load = controlled_load(ctx.scn)
    if not 1 <= load <= n:
        raise ctx.fail(f"controlled_mass {load} is not a load of the trace (1..{n})")
    ref = set_point(ctx.scn)
    m, t, t0 = ctx.control_window(tr)
    est = ctx.sig(tr, f"controller.theta_hat[{load}]")[m]
    traj = ctx.sig(tr, "controller.theta_ref_traj")[m]
    th = {i: ctx.sig(tr, f"plant.theta[{i}]")[m] for i in range(1, n + 1)}
    gs = fig.add_gridspec(2, 2)
    a = fig.add_subplot(gs[0, :])
    for i in range(1, n + 1):
        a.plot(t, deg(th[i]), color=color(i), lw=1.3 if i == load else 0.9,
               label=f"load {i} (true)")
    a.plot(t, deg(traj), color="tab:red", lw=4.0, alpha=0.35, zorder=1, label="reference")
    a.plot(t, deg(est), "k--", lw=0.8, label=f"load {load} estimate (fed back)")
    a.set_title(f"(a) set-point {math.degrees(ref):g} deg on load {load}, sensorless: "
                f"the loads during control (from t = {t0:.2f} s)", fontsize=9)
    style(a, "angle (deg)", "time since the control phase began (s)")
    # Magnified: from when the controlled load first comes within 1 deg to the end.
    err = deg(th[load] - ref)
    near = np.flatnonzero(np.abs(err) < 1.0)
    k0 = int(near[0]) if near.size else max(0, t.size - t.size // 3)
    z = slice(k0, None)
    final = float(np.mean(err[t >= t[-1] - 1.0]))
    others = [i for i in range(1, n + 1) if i != load]
    panels = [(fig.add_subplot(gs[1, 0] if others else gs[1, :]), [load], "b")]
    if others:  # one load: no panel of the others
        panels.append((fig.add_subplot(gs[1, 1]), others, "c"))
    for ax, loads, tag in panels:
        ax.axhspan(-BAND_DEG, BAND_DEG, color="tab:green", alpha=0.15,
                   label=f"+-{BAND_DEG} deg band")
        ax.axhline(0.0, color="tab:red", ls=":", lw=1.0, label="set-point")
        ys, spreads = [BAND_DEG], []
        for i in loads:
            e_true = deg(th[i] - ref)[z]
            e_est = deg(ctx.sig(tr, f"controller.theta_hat[{i}]")[m] - ref)[z]
            ax.plot(t[z], moving_mean(t[z], e_est, SMOOTH), "--", color=color(i), lw=1.0,
                    zorder=2, label=f"load {i} estimate ({SMOOTH:g} s mean)")
            spreads.append(f"{i}: {np.std(e_est):.2g}")
            ax.plot(t[z], e_true, color=color(i), lw=1.4, zorder=3, label=f"load {i} (true)")
            ys.append(float(np.max(np.abs(e_true[e_true.size // 2:]))))
        # Scaled to the true angles; the noisier estimate may leave the view.
        lim = 1.5 * max(ys)
        ax.set_ylim(-lim, 1.6 * lim)  # room for the legend above the traces
        if tag == "b":
            ax.set_title(f"(b) load {load} magnified near the set-point: final error "
                         f"{final:+.4f} deg (mean of the last 1 s)\n"
                         f"raw estimate's spread (deg) {', '.join(spreads)}", fontsize=9)
        else:
            ax.set_title(f"(c) the other loads ({', '.join(map(str, loads)) or 'none'}) "
                         "near the set-point\n"
                         f"raw estimates' spread (deg) {', '.join(spreads)}", fontsize=9)
        style(ax, "angle - set-point (deg)", "time since the control phase began (s)",
               legend=False)
        ax.legend(fontsize=7, loc="upper center", ncol=2)
    return note


def _caption(scn: "Scenario") -> str:
    load = controlled_load(scn)
    if load in PAPER_FINAL_ERROR_DEG:
        return f"cf. the paper's Fig. {7 + load} (sensorless control of load {load})"
    return "set-point as the paper's Fig. 8/9 (the paper shows loads 1, 2 only)"


KIND = Kind("setpoint", (*K_METRICS, "final_error_deg", "residual_p2p_deg", "settling_time",
                         "overshoot_pct", "estimate_rms_deg[{}][{}]"),
            rows, plot, _caption, (11.0, 8.5))
