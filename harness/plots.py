"""Figures of a scenario's runs in the manner of the paper's Sec. 4 (Fig. 5-10, Table 2).

:func:`plot_scenario` dispatches on the scenario's ``kind`` and writes one PNG: the
controller's estimates drawn over the plant's ground truth, angles in degrees. It uses
matplotlib's object-oriented API with the Agg canvas (no display, no pyplot state, so it
is safe in worker processes), and every figure has the fixed pixel size
:func:`figure_size_px` gives for its kind.

Per kind (``runs`` are ``(sweep point, traces)`` pairs, as for :func:`harness.report.evaluate`):

- ``rigid_motion`` (Fig. 5): one row per excitation frequency ``f_init``: the loads'
  true angles and the rigid-motion estimate (Eq. 10) during experiment 2, and beside it
  the estimate minus each load, which shows where Eq. 10 stops being valid.
- ``identification`` (Table 2): ``k_hat`` per run with its 95 % confidence interval,
  the plant's true ``k``, the paper's Table 2 values and the paper's own regression
  (Eq. 15, gamma-corrected); ``B_hat`` per run likewise.
- ``flexible_estimation`` (Fig. 7): (a) the loads' true oscillation while forced
  through the resonances; (b..) per load, truth minus estimate of the Kalman and the
  recursive (Eq. 20) observers over a few seconds.
- ``setpoint`` (Fig. 8, 9): (a) every load's true angle, the controlled load's estimate
  and the reference during control; (b) the controlled load magnified near the set-point
  with the +-0.05 deg band; (c) the other loads, magnified likewise.
- ``tracking`` (Fig. 10): reference, the controlled load's true angle and estimate; the
  tracking error below.
- ``external_torque``: ``tau_ext_hat`` against the true ``tau_ext``; the controlled
  load's angle near its set-point.
- ``plant``: the true angles, each load relative to the motor, and the inputs.

A needed signal that was not recorded raises :class:`PlotError` naming the scenario,
the figure and the signal.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from harness import metrics as M
from harness.errors import HarnessError
from harness.scenarios import Scenario

Trace = Mapping[str, np.ndarray]
Runs = Sequence[tuple[dict, Trace]]

#: Resolution of every figure (dots per inch).
DPI = 100

#: Figure size (inches) per kind; ``rigid_motion`` grows by ROW_HEIGHT per sweep point.
FIGSIZE: dict[str, tuple[float, float]] = {
    "rigid_motion": (12.0, 0.0),
    "identification": (10.0, 7.5),
    "flexible_estimation": (11.0, 11.0),
    "setpoint": (11.0, 8.5),
    "tracking": (11.0, 7.5),
    "external_torque": (11.0, 7.5),
    "plant": (11.0, 8.5),
}
ROW_HEIGHT = 2.8          # inches per excitation frequency (rigid_motion)
RIGID_HEADER = 0.6        # inches of title above the rows (rigid_motion)
BAND_DEG = 0.05           # the set-point goal of NOTES.md: every load within 0.05 deg
ESTIMATION_WINDOW = 4.0   # s of the Fig. 7 error panels
SMOOTH = 0.2             # s, moving mean of the noisy estimates in the magnified views
PAPER_VALID_BELOW = 4.0   # rad/s, Sec. 4.1: Eq. 10 valid below this excitation frequency


class PlotError(HarnessError):
    """A figure cannot be drawn from the runs (a signal or a phase is missing)."""


# ---------------------------------------------------------------------------- helpers
def figure_size_px(kind: str, n_points: int = 1) -> tuple[int, int]:
    """``(width, height)`` in pixels of the PNG :func:`plot_scenario` writes for
    ``kind`` (``n_points``: sweep points, which set the rows of ``rigid_motion``)."""
    w, h = _figsize(kind, n_points)
    return round(w * DPI), round(h * DPI)


def _figsize(kind: str, n_points: int) -> tuple[float, float]:
    if kind not in FIGSIZE:
        raise PlotError(f"no figure for kind {kind!r} (kinds: {', '.join(FIGSIZE)})")
    w, h = FIGSIZE[kind]
    if kind == "rigid_motion":
        h = RIGID_HEADER + ROW_HEIGHT * max(1, n_points)
    return w, h


class _Ctx:
    """What a kind's plotter needs to name its errors: the scenario and the figure."""

    def __init__(self, scn: Scenario, figure: str) -> None:
        self.scn, self.figure = scn, figure

    def fail(self, what: str) -> PlotError:
        return PlotError(f"{self.scn.name} ({self.scn.kind}, {self.figure}): {what}")

    def sig(self, tr: Trace, name: str) -> np.ndarray:
        """The signal ``name``, or a :class:`PlotError` naming what was recorded."""
        if name not in tr:
            base = name.split(".")[-1].split("[")[0]
            near = sorted(k for k in tr if base in k)[:8]
            raise self.fail(f"signal {name!r} was not recorded, and the figure needs it "
                            f"(similar recorded signals: {near or 'none'}; add it to the "
                            "scenario's `record` list)")
        return np.asarray(tr[name], dtype=float)

    def phase_mask(self, tr: Trace, phase: int, label: str) -> np.ndarray:
        m = self.sig(tr, "controller.phase") == phase
        if not m.any():
            raise self.fail(f"the controller never entered phase {phase} ({label}) in the trace")
        return m

    def n_loads(self, tr: Trace) -> int:
        """Number of loads: ``plant.theta[1..n]`` must all be there."""
        idx = sorted(int(k[len("plant.theta["):-1]) for k in tr
                     if k.startswith("plant.theta[") and k.endswith("]"))
        if not idx:
            raise self.fail("no load angle plant.theta[i] was recorded")
        missing = [i for i in range(1, idx[-1] + 1) if i not in idx]
        if missing:
            raise self.fail(f"signal 'plant.theta[{missing[0]}]' was not recorded, and the "
                            "figure needs every load's angle")
        return idx[-1]


def _deg(x: np.ndarray) -> np.ndarray:
    return np.degrees(x)


def _moving_mean(t: np.ndarray, x: np.ndarray, span: float) -> np.ndarray:
    """Centred moving mean of ``x`` over ``span`` seconds (edges: the samples there are)."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else span
    k = max(1, int(round(span / dt)))
    if k <= 1 or x.size < k:
        return x
    c = np.cumsum(np.r_[0.0, x])
    lo = np.clip(np.arange(x.size) - k // 2, 0, x.size)
    hi = np.clip(lo + k, 0, x.size)
    return (c[hi] - c[lo]) / (hi - lo)


def _controller_value(scn: Scenario, name: str, default: float) -> float:
    return float(scn.controller.get(name, default))


def _figure(kind: str, n_points: int = 1) -> Any:
    """A new Agg figure of the kind's size (object-oriented API: nothing global)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=_figsize(kind, n_points), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _title(fig: Any, scn: Scenario, paper: str, extra: str = "") -> None:
    text = f"{scn.name}: {paper}" + (f" - {extra}" if extra else "")
    if scn.description:
        text += "\n" + scn.description
    fig.suptitle(text, fontsize=11)


def _style(ax: Any, ylabel: str, xlabel: str = "time (s)", legend: bool = True) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")


def _first_run(ctx: _Ctx, runs: Runs) -> tuple[dict, Trace, str]:
    point, tr = runs[0]
    note = f"run 1 of {len(runs)} ({point})" if len(runs) > 1 else ""
    return point, tr, note


LOAD_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink")


def _color(i: int) -> str:
    return LOAD_COLORS[(i - 1) % len(LOAD_COLORS)]


# ---------------------------------------------------------------------------- kinds
def _rigid_motion(ctx: _Ctx, runs: Runs, fig: Any) -> None:
    axes = fig.subplots(len(runs), 2, squeeze=False)
    for row, (point, tr) in enumerate(runs):
        f = float(point.get("controller.f_init", _controller_value(ctx.scn, "f_init", 1.0)))
        ctx.phase_mask(tr, 2, "experiment 2, the rigid-motion experiment")
        ctx.sig(tr, "controller.theta_hat_rigid")
        m, est = M.rigid_motion_fitted(tr)  # Eq. 10 with c1, c2 fitted
        n = ctx.n_loads(tr)
        t = ctx.sig(tr, "time")[m]
        a, b = axes[row]
        worst = 0.0
        for i in range(1, n + 1):
            th = ctx.sig(tr, f"plant.theta[{i}]")[m]
            a.plot(t, _deg(th), color=_color(i), lw=1.0, label=f"load {i} (true)")
            b.plot(t, _deg(est - th), color=_color(i), lw=1.0,
                   label=f"estimate - load {i}")
            worst = max(worst, M.rms(est - th))
        a.plot(t, _deg(est), "k--", lw=1.2, label="rigid-motion estimate (Eq. 10)")
        b.axhline(0.0, color="k", lw=0.6)
        verdict = ("quasi-rigid: Eq. 10 valid per the paper" if f < PAPER_VALID_BELOW
                   else "chain flexes: Eq. 10 not valid per the paper")
        a.set_title(f"f_init = {f:g} rad/s: angles during experiment 2 ({verdict})", fontsize=9)
        b.set_title(f"f_init = {f:g} rad/s: estimate minus truth "
                    f"(worst RMS {math.degrees(worst):.3g} deg)", fontsize=9)
        _style(a, "angle (deg)")
        _style(b, "error (deg)")


def _identification(ctx: _Ctx, runs: Runs, fig: Any) -> None:
    from harness.report import PAPER, plant_parameter

    ax_k, ax_b = fig.subplots(2, 1)
    x = np.arange(1, len(runs) + 1)
    k = np.array([ctx.sig(tr, "controller.k_hat")[-1] for _, tr in runs])
    k_ci = np.array([ctx.sig(tr, "controller.k_hat_ci")[-1] for _, tr in runs])
    B = np.array([ctx.sig(tr, "controller.B_hat")[-1] for _, tr in runs])
    B_ci = (np.array([ctx.sig(tr, "controller.B_hat_ci")[-1] for _, tr in runs])
            if all("controller.B_hat_ci" in tr for _, tr in runs) else None)
    k_true = [plant_parameter(ctx.scn, "k", p) for p, _ in runs]
    B_true = [plant_parameter(ctx.scn, "B", p) for p, _ in runs]
    labels = [", ".join(f"{kk}={v}" for kk, v in p.items()) or "run" for p, _ in runs]

    ax_k.step(np.r_[x - 0.5, x[-1] + 0.5], np.r_[k_true, k_true[-1]], where="post",
              color="k", lw=1.2, label="plant's true k")
    ax_k.errorbar(x, k, yerr=k_ci, fmt="o", color="tab:blue", capsize=4,
                  label="k_hat (this product) with its 95 % CI")
    if all("controller.k_hat_paper" in tr for _, tr in runs):
        kp = np.array([tr["controller.k_hat_paper"][-1] for _, tr in runs], dtype=float)
        ax_k.plot(x, kp, "s", color="tab:orange", mfc="none",
                  label="the paper's regression (Eq. 15), gamma-corrected")
    pk = np.asarray(PAPER["k_table2"], dtype=float)
    ax_k.plot(np.arange(1, pk.size + 1), pk, "x", color="tab:red", ms=8,
              label=f"paper Table 2 (mean {pk.mean():.4f})")
    ax_k.axhline(PAPER["k_theory"], color="tab:red", ls=":", lw=1,
                 label=f"paper Eq. 23 (theory) {PAPER['k_theory']:.4f}")
    ax_k.set_title(f"joint stiffness per run: mean k_hat {k.mean():.5f} N m/rad, "
                   f"error {100 * (k.mean() - np.mean(k_true)) / np.mean(k_true):+.3f} %",
                   fontsize=9)

    ax_b.step(np.r_[x - 0.5, x[-1] + 0.5], np.r_[B_true, B_true[-1]], where="post",
              color="k", lw=1.2, label="plant's true B")
    ax_b.errorbar(x, B, yerr=B_ci, fmt="o", color="tab:blue", capsize=4,
                  label="B_hat (this product)" + (" with its 95 % CI" if B_ci is not None else ""))
    pB = np.asarray(PAPER["B_table2"], dtype=float)
    ax_b.plot(np.arange(1, pB.size + 1), pB, "x", color="tab:red", ms=8,
              label=f"paper Table 2 (mean {pB.mean():.3g})")
    ax_b.set_title("joint damping per run (barely identifiable at these frequencies, "
                   "NOTES.md)", fontsize=9)
    for ax, unit in ((ax_k, "k (N m/rad)"), (ax_b, "B (N m s/rad)")):
        n_ticks = max(len(runs), pk.size)
        ax.set_xticks(np.arange(1, n_ticks + 1))
        ax.set_xticklabels([labels[i] if i < len(labels) else f"paper {i + 1}"
                            for i in range(n_ticks)], fontsize=8)
        _style(ax, unit, xlabel="run (sweep point); paper: experiment number", legend=False)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))


def _flexible_estimation(ctx: _Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = _first_run(ctx, runs)
    m = ctx.phase_mask(tr, 5, "the forcing test")
    n = ctx.n_loads(tr)
    t_all = ctx.sig(tr, "time")
    t5 = float(t_all[m][0])
    axes = fig.subplots(n + 1, 1)
    a = axes[0]
    t = t_all[m]
    # Past the first second's transient (as harness.report), a window of a few seconds.
    w0 = min(t5 + 1.0, float(t[-1]))
    w = (t_all >= w0 - 1e-12) & (t_all <= w0 + ESTIMATION_WINDOW + 1e-12) & m
    rest = (t_all >= w0 - 1e-12) & m
    for i in range(1, n + 1):
        a.plot(t, _deg(ctx.sig(tr, f"plant.theta[{i}]")[m]), color=_color(i), lw=0.9,
               label=f"load {i} (true)")
    a.axvspan(float(t_all[w][0]), float(t_all[w][-1]), color="0.92", zorder=0,
              label="window of (b)-(%s)" % chr(ord("a") + n))
    a.set_title("(a) the loads' true oscillation, forced through the resonances (phase 5)",
                fontsize=9)
    _style(a, "angle (deg)")
    for i in range(1, n + 1):
        ax = axes[i]
        th = ctx.sig(tr, f"plant.theta[{i}]")
        parts = []
        for obs, style, label, z in (("kalman", "-", "Kalman observer", 3),
                                     ("recursive", "--", "recursive observer (Eq. 20)", 2)):
            est = ctx.sig(tr, f"controller.theta_hat_{obs}[{i}]")
            e = th - est
            ax.plot(t_all[w], _deg(e[w]), style, lw=1.0, zorder=z,
                    label=f"{label}: truth - estimate")
            parts.append(f"{obs} RMS {math.degrees(M.rms(e[rest])):.3g} deg")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_title(f"({chr(ord('b') + i - 1)}) load {i}: estimation error "
                     f"({', '.join(parts)} over the forcing phase)", fontsize=9)
        _style(ax, "error (deg)")
    return note


def _control_window(ctx: _Ctx, tr: Trace) -> tuple[np.ndarray, np.ndarray, float]:
    m = ctx.phase_mask(tr, M.CONTROL_PHASE, "control")
    t = ctx.sig(tr, "time")
    t0 = float(t[m][0])
    return m, t[m] - t0, t0


def _setpoint(ctx: _Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = _first_run(ctx, runs)
    n = ctx.n_loads(tr)
    load = int(_controller_value(ctx.scn, "controlled_mass", 3))
    if not 1 <= load <= n:
        raise ctx.fail(f"controlled_mass {load} is not a load of the trace (1..{n})")
    ref = _controller_value(ctx.scn, "theta_ref", math.pi / 2)
    m, t, t0 = _control_window(ctx, tr)
    est = ctx.sig(tr, f"controller.theta_hat[{load}]")[m]
    traj = ctx.sig(tr, "controller.theta_ref_traj")[m]
    th = {i: ctx.sig(tr, f"plant.theta[{i}]")[m] for i in range(1, n + 1)}
    gs = fig.add_gridspec(2, 2)
    a = fig.add_subplot(gs[0, :])
    for i in range(1, n + 1):
        a.plot(t, _deg(th[i]), color=_color(i), lw=1.3 if i == load else 0.9,
               label=f"load {i} (true)")
    a.plot(t, _deg(traj), color="tab:red", lw=4.0, alpha=0.35, zorder=1, label="reference")
    a.plot(t, _deg(est), "k--", lw=0.8, label=f"load {load} estimate (fed back)")
    a.set_title(f"(a) set-point {math.degrees(ref):g} deg on load {load}, sensorless: "
                f"the loads during control (from t = {t0:.2f} s)", fontsize=9)
    _style(a, "angle (deg)", "time since the control phase began (s)")
    # Magnified: from when the controlled load first comes within 1 deg to the end.
    err = _deg(th[load] - ref)
    near = np.flatnonzero(np.abs(err) < 1.0)
    k0 = int(near[0]) if near.size else max(0, t.size - t.size // 3)
    z = slice(k0, None)
    final = float(np.mean(err[t >= t[-1] - 1.0]))
    for ax, loads, tag in ((fig.add_subplot(gs[1, 0]), [load], "b"),
                           (fig.add_subplot(gs[1, 1]), [i for i in range(1, n + 1) if i != load], "c")):
        ax.axhspan(-BAND_DEG, BAND_DEG, color="tab:green", alpha=0.15,
                   label=f"+-{BAND_DEG} deg band")
        ax.axhline(0.0, color="tab:red", ls=":", lw=1.0, label="set-point")
        ys, spreads = [BAND_DEG], []
        for i in loads:
            e_true = _deg(th[i] - ref)[z]
            e_est = _deg(ctx.sig(tr, f"controller.theta_hat[{i}]")[m] - ref)[z]
            ax.plot(t[z], _moving_mean(t[z], e_est, SMOOTH), "--", color=_color(i), lw=1.0,
                    zorder=2, label=f"load {i} estimate ({SMOOTH:g} s mean)")
            spreads.append(f"{i}: {np.std(e_est):.2g}")
            ax.plot(t[z], e_true, color=_color(i), lw=1.4, zorder=3, label=f"load {i} (true)")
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
        _style(ax, "angle - set-point (deg)", "time since the control phase began (s)",
               legend=False)
        ax.legend(fontsize=7, loc="upper center", ncol=2)
    return note


def _tracking(ctx: _Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = _first_run(ctx, runs)
    load = int(_controller_value(ctx.scn, "controlled_mass", 3))
    m, t, t0 = _control_window(ctx, tr)
    ref = ctx.sig(tr, "controller.theta_ref_traj")[m]
    th = ctx.sig(tr, f"plant.theta[{load}]")[m]
    est = ctx.sig(tr, f"controller.theta_hat[{load}]")[m]
    a, b = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    a.plot(t, _deg(ref), color="tab:red", lw=4.0, alpha=0.35, label="reference")
    a.plot(t, _deg(est), "k--", lw=0.7, alpha=0.6, label=f"load {load} estimate (fed back)")
    a.plot(t, _deg(th), color=_color(load), lw=1.2, label=f"load {load} (true)")
    a.set_title(f"(a) load {load} tracks the reference on its estimate (control from "
                f"t = {t0:.2f} s)", fontsize=9)
    _style(a, "angle (deg)", "")
    e = th - ref
    e_est = _deg(est - ref)
    b.plot(t, _moving_mean(t, e_est, SMOOTH), "k--", lw=0.9, zorder=2,
           label=f"estimate - reference (what the loop sees), {SMOOTH:g} s mean "
                 f"(raw spread {np.std(e_est):.2g} deg)")
    b.plot(t, _deg(e), color=_color(load), lw=1.3, zorder=3, label="true - reference")
    b.axhline(0.0, color="k", lw=0.6)
    lim = 1.5 * max(BAND_DEG, float(np.max(np.abs(_deg(e)))))
    b.set_ylim(-lim, lim)  # scaled to the true error; the noisier estimate may leave the view
    b.set_title(f"(b) tracking error: RMS {math.degrees(M.rms(e)):.3g} deg, peak "
                f"{math.degrees(float(np.max(np.abs(e)))):.3g} deg", fontsize=9)
    _style(b, "error (deg)", "time since the control phase began (s)")
    return note


def _external_torque(ctx: _Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = _first_run(ctx, runs)
    sig = ctx.scn.inputs.get("tau_ext")
    if sig is None:
        raise ctx.fail("the scenario has no tau_ext input (set `tau_ext` or [inputs.tau_ext])")
    load = int(_controller_value(ctx.scn, "controlled_mass", 3))
    ref = _controller_value(ctx.scn, "theta_ref", math.pi / 2)
    m, t, t0 = _control_window(ctx, tr)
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
    _style(a, "torque (mN m)", "")
    b.axhspan(-BAND_DEG, BAND_DEG, color="tab:green", alpha=0.15, label=f"+-{BAND_DEG} deg band")
    b.plot(t_abs, _deg(th - ref), color=_color(load), lw=1.1, label=f"load {load} (true)")
    b.plot(t_abs, _deg(est - ref), "k--", lw=0.8, label=f"load {load} estimate")
    settle = t_abs >= t_abs[0] + 0.3 * (t_abs[-1] - t_abs[0])
    lim = 1.3 * max(BAND_DEG, float(np.max(np.abs(_deg(th - ref)[settle]))),
                    float(np.max(np.abs(_deg(est - ref)[settle]))))
    b.set_ylim(-lim, lim)
    b.set_title(f"(b) load {load} near its set-point {math.degrees(ref):g} deg "
                f"(control from t = {t0:.2f} s)", fontsize=9)
    _style(b, "angle - set-point (deg)")
    return note


def _plant(ctx: _Ctx, runs: Runs, fig: Any) -> str:
    _, tr, note = _first_run(ctx, runs)
    n = ctx.n_loads(tr)
    t = ctx.sig(tr, "time")
    th_m = ctx.sig(tr, "plant.theta_m")
    i_ref = ctx.scn.inputs.get("i_ref")
    rows = 3 if i_ref is not None else 2
    axes = fig.subplots(rows, 1, sharex=True)
    a, d = axes[0], axes[1]
    a.plot(t, _deg(th_m), "k", lw=1.0, label="motor (true)")
    for i in range(1, n + 1):
        th = ctx.sig(tr, f"plant.theta[{i}]")
        a.plot(t, _deg(th), color=_color(i), lw=1.0, label=f"load {i} (true)")
        d.plot(t, _deg(th - th_m), color=_color(i), lw=1.0, label=f"load {i} - motor")
    a.set_title("(a) the plant's true angles", fontsize=9)
    d.axhline(0.0, color="k", lw=0.6)
    d.set_title("(b) the chain's flexing: each load's true angle relative to the motor",
                fontsize=9)
    _style(a, "angle (deg)", "")
    _style(d, "angle (deg)", "" if i_ref is not None else "time (s)")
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
        _style(b, "current (A)", legend=False)
        b.legend(handles, labels, fontsize=8, loc="best")
    return note


_KINDS: dict[str, tuple[Callable[[_Ctx, Runs, Any], Any], Callable[[Scenario], str]]] = {
    "rigid_motion": (_rigid_motion, lambda s: "cf. the paper's Fig. 5 (rigid-motion estimation)"),
    "identification": (_identification, lambda s: "cf. the paper's Table 2 (parameter estimation)"),
    "flexible_estimation": (_flexible_estimation,
                            lambda s: "cf. the paper's Fig. 7 (flexible-motion estimation)"),
    "setpoint": (_setpoint, lambda s: {1: "cf. the paper's Fig. 8 (sensorless control of load 1)",
                                       2: "cf. the paper's Fig. 9 (sensorless control of load 2)"}
                 .get(int(_controller_value(s, "controlled_mass", 3)),
                      "set-point as the paper's Fig. 8/9 (the paper shows loads 1, 2 only)")),
    "tracking": (_tracking, lambda s: "cf. the paper's Fig. 10 (trajectory tracking)"),
    "external_torque": (_external_torque,
                        lambda s: "external torque estimate (the paper's Sec. 5; no figure)"),
    "plant": (_plant, lambda s: "the plant alone (no figure in the paper)"),
}


def plot_scenario(scn: Scenario, runs: Sequence[tuple[dict, Mapping[str, np.ndarray]]],
                  path: str | Path) -> Path:
    """Draw the scenario's figure (by ``scn.kind``) from ``runs`` and write it to
    ``path`` as a PNG of :func:`figure_size_px` pixels; returns the path.

    Raises :class:`PlotError` if the runs lack a signal or phase the figure needs."""
    if scn.kind not in _KINDS:
        raise PlotError(f"{scn.name}: no figure for kind {scn.kind!r} "
                        f"(kinds: {', '.join(_KINDS)})")
    if not runs:
        raise PlotError(f"{scn.name}: no runs to plot")
    plotter, paper = _KINDS[scn.kind]
    figure = paper(scn)
    ctx = _Ctx(scn, figure)
    fig = _figure(scn.kind, len(runs))
    note = plotter(ctx, runs, fig)
    _title(fig, scn, figure, note or "")
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, format="png", dpi=DPI)
    except OSError as err:
        raise PlotError(f"{scn.name}: cannot write {out}: {err}") from err
    finally:
        fig.clear()
    return out
