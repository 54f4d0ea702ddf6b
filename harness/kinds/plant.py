"""The plant alone under its inputs (no figure in the paper): the loads' peaks."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from harness import metrics as M
from harness.figures import Ctx, color, deg, first_run, style
from harness.kinds.base import Kind, Row, Runs, n_loads

if TYPE_CHECKING:
    from harness.scenarios import Scenario


def rows(scn: "Scenario", runs: Runs) -> list[Row]:
    """Each load's peak true angle."""
    _, tr = runs[0]
    n = n_loads(tr)
    return [Row(f"peak_abs_rad[{i}]", float(np.max(np.abs(M.signal(tr, f"plant.theta[{i}]")))), "rad")
            for i in range(1, n + 1)]


def plot(ctx: Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = first_run(runs)
    n = ctx.n_loads(tr)
    t = ctx.sig(tr, "time")
    th_m = ctx.sig(tr, "plant.theta_m")
    i_ref = ctx.scn.inputs.get("i_ref")
    rows = 3 if i_ref is not None else 2
    axes = fig.subplots(rows, 1, sharex=True)
    a, d = axes[0], axes[1]
    a.plot(t, deg(th_m), "k", lw=1.0, label="motor (true)")
    for i in range(1, n + 1):
        th = ctx.sig(tr, f"plant.theta[{i}]")
        a.plot(t, deg(th), color=color(i), lw=1.0, label=f"load {i} (true)")
        d.plot(t, deg(th - th_m), color=color(i), lw=1.0, label=f"load {i} - motor")
    a.set_title("(a) the plant's true angles", fontsize=9)
    d.axhline(0.0, color="k", lw=0.6)
    d.set_title("(b) the chain's flexing: each load's true angle relative to the motor",
                fontsize=9)
    style(a, "angle (deg)", "")
    style(d, "angle (deg)", "" if i_ref is not None else "time (s)")
    if i_ref is not None:
        b = axes[2]
        b.plot(t, [i_ref(float(x)) for x in t], color="tab:gray", lw=1.0, label="i_ref (input)")
        handles, labels = b.get_legend_handles_labels()
        tau = ctx.scn.inputs.get("tau_ext")
        if tau is not None:
            b2 = b.twinx()
            b2.plot(t, [1e3 * tau(float(x)) for x in t], color="tab:red", lw=1.0,
                    label="tau_ext (input, right axis)")
            b2.set_ylabel("tau_ext (mN m)", color="tab:red")
            h2, l2 = b2.get_legend_handles_labels()
            handles, labels = handles + h2, labels + l2
        b.set_title("(c) the inputs", fontsize=9)
        style(b, "current (A)", legend=False)
        b.legend(handles, labels, fontsize=8, loc="best")
    return note


KIND = Kind("plant", ("peak_abs_rad[{}]",), rows, plot,
            lambda s: "the plant alone (no figure in the paper)", (11.0, 8.5))
