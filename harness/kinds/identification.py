"""The off-line identification, repeated (the paper's Table 2): k_hat and B_hat per run,
their spread, beside the paper's five experiments."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from harness import metrics as M
from harness.figures import Ctx, style
from harness.kinds.base import K_METRICS, Kind, Row, Runs, k_error_pct, plant_parameter

if TYPE_CHECKING:
    from harness.scenarios import Scenario

#: The paper's numbers (SI; the stiffness in N m/rad at the 10 mm lever arm of NOTES.md).
PAPER = {
    "k_theory": 0.1627,            # Eq. (23): 1.627 kN/m
    "k_table2": (0.1579, 0.1533, 0.1645, 0.1511, 0.1562),   # Table 2, 1.579 ... kN/m
    "B_table2": (8.8e-6, 8.7e-6, 8.8e-6, 8.9e-6, 8.9e-6),   # Table 2, 0.088 ... N s/m
}


def rows(scn: "Scenario", runs: Runs) -> list[Row]:
    """k_hat per run beside Table 2, the spread and mean of k_hat and B_hat, the worst
    k_hat error, the paper's own regression."""
    ks = [M.final_value(tr, "controller.k_hat") for _, tr in runs]
    Bs = [M.final_value(tr, "controller.B_hat") for _, tr in runs]
    kp = [M.final_value(tr, "controller.k_hat_paper") for _, tr in runs]
    errs = [k_error_pct(scn, tr, p) for p, tr in runs]
    k_mean, k_sd = M.spread(ks)
    B_mean, B_sd = M.spread(Bs)
    kp_mean, kp_sd = M.spread(kp)
    pk_mean, pk_sd = M.spread(PAPER["k_table2"])
    pB_mean, pB_sd = M.spread(PAPER["B_table2"])
    out = [Row(f"k_hat[run {i + 1}]", k, "N.m/rad", f"{PAPER['k_table2'][i]:.4f}")
           for i, k in enumerate(ks)]
    B_true = [plant_parameter(scn, "B", p) for p, _ in runs]
    if all("controller.B_hat_ci" in tr for _, tr in runs):
        inside = sum(abs(M.final_value(tr, "controller.B_hat") - b) <= M.final_value(tr, "controller.B_hat_ci")
                     for (_, tr), b in zip(runs, B_true))
        out.append(Row("B_true_inside_ci_runs", float(inside), f"of {len(runs)}", "no interval given"))
    out += [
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
    return out


def plot(ctx: Ctx, runs: Runs, fig: Any) -> None:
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
    pk = np.asarray(PAPER["k_table2"] if ctx.paper else (), dtype=float)
    if ctx.paper:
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
    if ctx.paper:
        pB = np.asarray(PAPER["B_table2"], dtype=float)
        ax_b.plot(np.arange(1, pB.size + 1), pB, "x", color="tab:red", ms=8,
                  label=f"paper Table 2 (mean {pB.mean():.3g})")
    ax_b.set_title("joint damping per run (barely identifiable at these frequencies)",
                   fontsize=9)
    for ax, unit in ((ax_k, "k (N m/rad)"), (ax_b, "B (N m s/rad)")):
        n_ticks = max(len(runs), pk.size)
        ax.set_xticks(np.arange(1, n_ticks + 1))
        ax.set_xticklabels([labels[i] if i < len(labels) else f"paper {i + 1}"
                            for i in range(n_ticks)], fontsize=8)
        style(ax, unit, xlabel="run (sweep point)" + ("; paper: experiment number" if ctx.paper
                                                       else ""), legend=False)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))


KIND = Kind("identification",
            ("k_hat[run {}]", "B_true_inside_ci_runs", "B_hat_error_mean", "k_hat_mean",
             "k_hat_spread", *K_METRICS, "k_hat_paper_method_mean", "B_hat_mean", "B_hat_spread"),
            rows, plot, lambda s: "cf. the paper's Table 2 (parameter estimation)", (10.0, 7.5))
