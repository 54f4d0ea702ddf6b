"""A robustness sweep's summary (pass rate, the worst points) and its map (PNG).

Both read the table's rows (:mod:`harness.sweep_table`) of the points of the current
sweep. "Worst" is along the chosen metric: the largest values when its target gives a
``max`` (or it has no target), the smallest when the target gives only a ``min``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from harness.errors import HarnessError
from harness.sweep_table import number


@dataclass
class SweepSummary:
    """Counts, pass rate and the worst points of a sweep."""

    scenario: str
    metric: str
    points: int
    completed: int
    passed: int
    failed_runs: list[tuple[str, str]] = field(default_factory=list)  # (index, error)
    worst: list[dict[str, str]] = field(default_factory=list)
    names: tuple[str, ...] = ()
    target_names: tuple[str, ...] = ()
    missing: int = 0

    @property
    def pass_rate(self) -> float:
        """Passed points over all points of the sweep (a failed run counts as not passed)."""
        return self.passed / self.points if self.points else math.nan

    def lines(self) -> list[str]:
        """The summary for a person."""
        out = [f"sweep {self.scenario}: {self.points} points, {self.completed} ran to the "
               f"end, {len(self.failed_runs)} failed to run"
               + (f", {self.missing} not run yet" if self.missing else ""),
               f"pass rate (every target met): {self.passed}/{self.points} = "
               f"{100 * self.pass_rate:.1f} %"]
        if self.worst:
            out.append(f"worst points by {self.metric}:")
            for r in self.worst:
                vals = ", ".join(f"{n}={r[n]}" for n in self.names)
                verdict = {"1": "pass", "0": "FAIL"}.get(r.get("passed", ""), "")
                failed = [t for t in self.target_names if r.get(f"target:{t}") == "0"]
                out.append(f"  #{r['index']}: {self.metric} = {number(r.get(self.metric, '')):.4g}"
                           f"  ({vals})  {verdict}"
                           + (f" ({', '.join(failed)})" if failed else ""))
        for idx, err in self.failed_runs[:5]:
            out.append(f"  #{idx} failed to run: {err}")
        if len(self.failed_runs) > 5:
            out.append(f"  ... and {len(self.failed_runs) - 5} more (see the table's error column)")
        return out


def worse_is_larger(scn_targets: Mapping[str, Mapping[str, Any]], metric: str) -> bool:
    """Whether larger values of ``metric`` are worse (see the module docstring)."""
    for t in scn_targets.values():
        if t["metric"] == metric:
            return "max" in t or "min" not in t
    return True


def summarize(scenario: str, rows: Sequence[Mapping[str, str]], names: Sequence[str],
              target_names: Sequence[str], metric: str, larger_worse: bool,
              points: int, n_worst: int = 5) -> SweepSummary:
    """The summary of ``rows`` (one per point of the sweep that has run) of a sweep of
    ``points`` points."""
    ok = [r for r in rows if r.get("status") == "ok"]
    failed = [(r["index"], r.get("error", "")) for r in rows if r.get("status") != "ok"]
    ranked = [r for r in ok if not math.isnan(number(r.get(metric, "")))]
    ranked.sort(key=lambda r: number(r[metric]), reverse=larger_worse)
    return SweepSummary(scenario, metric, points, len(ok),
                        sum(1 for r in ok if r.get("passed") == "1"), failed,
                        ranked[:n_worst], tuple(names), tuple(target_names),
                        missing=points - len(rows))


def plot_map(rows: Sequence[Mapping[str, str]], axes: Sequence[str], metric: str,
             title: str, path: Path) -> Path:
    """Two panels over the varied ``axes`` (one or two names): pass/fail of every point,
    and ``metric`` in colour (one axis: the metric against it). PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise HarnessError(f"no points to plot in {path}")
    fig, (a, b) = plt.subplots(1, 2, figsize=(11.0, 4.8), constrained_layout=True)
    x_name = axes[0]
    y_name = axes[1] if len(axes) > 1 else None
    groups = (("pass", lambda r: r.get("passed") == "1", "o", "tab:green"),
              ("target missed", lambda r: r.get("passed") == "0", "X", "tab:red"),
              ("run failed", lambda r: r.get("status") != "ok", "^", "black"))

    def xy(sel: Sequence[Mapping[str, str]]) -> tuple[list[float], list[float]]:
        xs = [number(r[x_name]) for r in sel]
        ys = [number(r[y_name]) if y_name else number(r.get(metric, "")) for r in sel]
        return xs, ys

    for label, pick, marker, colour in groups:
        sel = [r for r in rows if pick(r)]
        if sel:
            xs, ys = xy(sel)
            if not y_name and label == "run failed":
                ys = [0.0] * len(xs)  # no metric: drawn on the axis
            a.scatter(xs, ys, marker=marker, c=colour, s=36, label=f"{label} ({len(sel)})")
    a.set_title(f"(a) every target met? {title}", fontsize=9)
    ok = [r for r in rows if r.get("status") == "ok" and not math.isnan(number(r.get(metric, "")))]
    if ok:
        xs, ys = xy(ok)
        vals = [number(r[metric]) for r in ok]
        sc = b.scatter(xs, ys, c=vals, cmap="viridis", s=40)
        fig.colorbar(sc, ax=b, label=metric)
    b.set_title(f"(b) {metric} of the runs that ran to the end", fontsize=9)
    for ax in (a, b):
        ax.set_xlabel(x_name)
        ax.set_ylabel(y_name or metric)
        ax.grid(True, alpha=0.3)
    a.legend(fontsize=8)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format="png", dpi=100)
    except OSError as err:
        raise HarnessError(f"cannot write {path}: {err}") from err
    finally:
        plt.close(fig)
    return path
