"""The loads' estimates while forced through the resonances (the paper's Fig. 7): each
observer's RMS error per load."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from harness import metrics as M
from harness.figures import Ctx, color, deg, first_run, style
from harness.kinds.base import Kind, Row, Runs, n_loads

if TYPE_CHECKING:
    from harness.scenarios import Scenario

ESTIMATION_WINDOW = 4.0   # s of the error panels


def rows(scn: "Scenario", runs: Runs) -> list[Row]:
    """Over the forcing phase (5) after its first second: each load's deflection and each
    observer's RMS error per load."""
    _, tr = runs[0]
    phase = M.signal(tr, "controller.phase")
    idx = np.flatnonzero(phase == 5)
    if idx.size == 0:
        raise M.MetricError(f"{scn.name}: the forcing phase (5) is not in the trace")
    t = M.signal(tr, "time")
    t0 = float(t[idx[0]]) + 1.0  # past the first second's transient
    n = n_loads(tr)
    m = M.window(tr, t0)
    out = [Row(f"deflection_rms_deg[{i}]", math.degrees(M.rms(
        M.signal(tr, f"plant.theta[{i}]")[m] - M.signal(tr, "plant.theta_m")[m])), "deg",
        "") for i in range(1, n + 1)]
    for obs in ("kalman", "recursive"):
        for i, e in enumerate(M.estimation_errors(tr, n, obs, t0), start=1):
            out.append(Row(f"rms_error_deg[{obs}][{i}]", math.degrees(e), "deg",
                            "'seems identical' (Fig. 7)"))
    return out


def plot(ctx: Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = first_run(runs)
    m = ctx.phase_mask(tr, 5, "the forcing test")
    n = ctx.n_loads(tr)
    t_all = ctx.sig(tr, "time")
    t5 = float(t_all[m][0])
    axes = fig.subplots(n + 1, 1)
    a = axes[0]
    t = t_all[m]
    # Past the first second's transient (as rows()), a window of a few seconds.
    w0 = min(t5 + 1.0, float(t[-1]))
    w = (t_all >= w0 - 1e-12) & (t_all <= w0 + ESTIMATION_WINDOW + 1e-12) & m
    rest = (t_all >= w0 - 1e-12) & m
    for i in range(1, n + 1):
        a.plot(t, deg(ctx.sig(tr, f"plant.theta[{i}]")[m]), color=color(i), lw=0.9,
               label=f"load {i} (true)")
    a.axvspan(float(t_all[w][0]), float(t_all[w][-1]), color="0.92", zorder=0,
              label="window of (b)-(%s)" % chr(ord("a") + n))
    a.set_title("(a) the loads' true oscillation, forced through the resonances (phase 5)",
                fontsize=9)
    style(a, "angle (deg)")
    for i in range(1, n + 1):
        ax = axes[i]
        th = ctx.sig(tr, f"plant.theta[{i}]")
        parts = []
        for obs, line, label, z in (("kalman", "-", "Kalman observer", 3),
                                     ("recursive", "--", "recursive observer (Eq. 20)", 2)):
            est = ctx.sig(tr, f"controller.theta_hat_{obs}[{i}]")
            e = th - est
            ax.plot(t_all[w], deg(e[w]), line, lw=1.0, zorder=z,
                    label=f"{label}: truth - estimate")
            parts.append(f"{obs} RMS {math.degrees(M.rms(e[rest])):.3g} deg")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_title(f"({chr(ord('b') + i - 1)}) load {i}: estimation error "
                     f"({', '.join(parts)} over the forcing phase)", fontsize=9)
        style(ax, "error (deg)")
    return note


KIND = Kind("flexible_estimation", ("deflection_rms_deg[{}]", "rms_error_deg[{}][{}]"),
            rows, plot, lambda s: "cf. the paper's Fig. 7 (flexible-motion estimation)",
            (11.0, 11.0))
