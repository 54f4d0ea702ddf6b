"""The rigid-motion estimate of Eq. 10 at several excitation frequencies (the paper's
Fig. 5): where it stops following the loads."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from harness import metrics as M
from harness.figures import Ctx, color, deg, style
from harness.kinds.base import Kind, Row, Runs, Trace, controller_value, kind_option, n_loads

if TYPE_CHECKING:
    from harness.scenarios import Scenario

#: Relative RMS error (of the sine's RMS) below which Eq. 10 counts as valid here.
RIGID_VALID_PCT = 10.0
#: rad/s, Sec. 4.1: the paper finds Eq. 10 valid below this excitation frequency.
PAPER_VALID_BELOW = 4.0


def rigid_motion_fitted(trace: Trace, phase: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The rigid-motion estimate of Eq. (10) with its integration constants fitted.

    The FMU's ``theta_hat_rigid`` runs on line with ``c1 = c2 = 0``; any constant bias
    of ``tau_ref_hat`` (friction left over, N m) then grows as ``t^2``.  As in the
    identification, ``c1 t + c2`` and a constant-torque term ``c0 t^2`` are fitted by
    least squares to the motor angle over the experiment (the joint deflection the
    motor angle adds averages out).  Returns the experiment's mask and the estimate
    (rad).
    """
    m = M.signal(trace, "controller.phase") == phase
    if not m.any():
        raise M.MetricError(f"phase {phase} is not in the trace")
    t = M.signal(trace, "time")[m]
    raw = M.signal(trace, "controller.theta_hat_rigid")[m]
    tt = t - t[0]
    A = np.column_stack([np.ones_like(tt), tt, tt ** 2])
    c, *_ = np.linalg.lstsq(A, M.signal(trace, "plant.theta_m")[m] - raw, rcond=None)
    return m, raw + A @ c


def rows(scn: "Scenario", runs: Runs) -> list[Row]:
    """Per excitation frequency: the worst load's RMS error of Eq. 10 (rad and % of the
    sine's RMS, ``sine_amplitude / sqrt 2``) and the chain's flexing."""
    out = []
    for point, tr in runs:
        sine_rms = kind_option(scn, "sine_amplitude", point) / math.sqrt(2.0)
        f = controller_value(scn, "f_init", 1.0, point)
        m, th = rigid_motion_fitted(tr)
        n = n_loads(tr)
        worst = max(M.rms(th - M.signal(tr, f"plant.theta[{i}]")[m]) for i in range(1, n + 1))
        flex = M.rms(M.signal(tr, "plant.theta_m")[m] - M.signal(tr, f"plant.theta[{n}]")[m])
        rel = 100.0 * worst / sine_rms
        paper = "valid" if f < PAPER_VALID_BELOW else "not valid"
        ours = "valid" if rel < RIGID_VALID_PCT else "not valid"
        out.append(Row(f"rigid_rms_error_rad[f={f:g}]", worst, "rad", f"{paper} (Fig. 5)"))
        out.append(Row(f"rigid_rel_error_pct[f={f:g}]", rel, "%",
                       f"{paper}; here {ours} (threshold {RIGID_VALID_PCT:g} % of the sine's RMS)"))
        out.append(Row(f"chain_flex_rms_rad[f={f:g}]", flex, "rad", ""))
    return out


def plot(ctx: Ctx, runs: Runs, fig: Any) -> None:
    axes = fig.subplots(len(runs), 2, squeeze=False)
    for row, (point, tr) in enumerate(runs):
        f = controller_value(ctx.scn, "f_init", 1.0, point)
        ctx.phase_mask(tr, 2, "experiment 2, the rigid-motion experiment")
        ctx.sig(tr, "controller.theta_hat_rigid")
        m, est = rigid_motion_fitted(tr)  # Eq. 10 with c1, c2 fitted
        n = ctx.n_loads(tr)
        t = ctx.sig(tr, "time")[m]
        a, b = axes[row]
        worst = 0.0
        for i in range(1, n + 1):
            th = ctx.sig(tr, f"plant.theta[{i}]")[m]
            a.plot(t, deg(th), color=color(i), lw=1.0, label=f"load {i} (true)")
            b.plot(t, deg(est - th), color=color(i), lw=1.0,
                   label=f"estimate - load {i}")
            worst = max(worst, M.rms(est - th))
        a.plot(t, deg(est), "k--", lw=1.2, label="rigid-motion estimate (Eq. 10)")
        b.axhline(0.0, color="k", lw=0.6)
        verdict = ("quasi-rigid: Eq. 10 valid per the paper" if f < PAPER_VALID_BELOW
                   else "chain flexes: Eq. 10 not valid per the paper")
        a.set_title(f"f_init = {f:g} rad/s: angles during experiment 2 ({verdict})", fontsize=9)
        b.set_title(f"f_init = {f:g} rad/s: estimate minus truth "
                    f"(worst RMS {math.degrees(worst):.3g} deg)", fontsize=9)
        style(a, "angle (deg)")
        style(b, "error (deg)")


KIND = Kind("rigid_motion", ("rigid_rms_error_rad[f={}]", "rigid_rel_error_pct[f={}]",
                             "chain_flex_rms_rad[f={}]"),
            rows, plot, lambda s: "cf. the paper's Fig. 5 (rigid-motion estimation)",
            (12.0, 0.6), row_height=2.8, options=("sine_amplitude",))
