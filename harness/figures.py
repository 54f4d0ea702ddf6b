"""Drawing helpers the kinds' figures share (matplotlib's object-oriented API on the Agg
canvas: no display, no pyplot state, safe in worker processes)."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from harness import metrics as M
from harness.errors import HarnessError

if TYPE_CHECKING:
    from harness.scenarios import Scenario

Trace = Mapping[str, np.ndarray]
Runs = Sequence[tuple[dict, Trace]]

#: Resolution of every figure (dots per inch).
DPI = 100
BAND_DEG = 0.05           # the set-point goal of NOTES.md: every load within 0.05 deg
SMOOTH = 0.2              # s, moving mean of the noisy estimates in the magnified views
LOAD_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink")


class PlotError(HarnessError):
    """A figure cannot be drawn from the runs (a signal or a phase is missing)."""


class Ctx:
    """What a kind's plotter needs: the scenario, the figure (to name its errors) and
    whether the paper's own figures belong beside the run's."""

    def __init__(self, scn: "Scenario", figure: str, paper: bool = True) -> None:
        self.scn, self.figure = scn, figure
        self.paper = paper  # the paper's experiment on its rig: draw the paper's figures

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

    def control_window(self, tr: Trace) -> tuple[np.ndarray, np.ndarray, float]:
        """Mask of the control phase, its time from its start (s), and that start (s)."""
        m = self.phase_mask(tr, M.CONTROL_PHASE, "control")
        t = self.sig(tr, "time")
        t0 = float(t[m][0])
        return m, t[m] - t0, t0


def deg(x: np.ndarray) -> np.ndarray:
    return np.degrees(x)


def moving_mean(t: np.ndarray, x: np.ndarray, span: float) -> np.ndarray:
    """Centred moving mean of ``x`` over ``span`` seconds (edges: the samples there are)."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else span
    k = max(1, int(round(span / dt)))
    if k <= 1 or x.size < k:
        return x
    c = np.cumsum(np.r_[0.0, x])
    lo = np.clip(np.arange(x.size) - k // 2, 0, x.size)
    hi = np.clip(lo + k, 0, x.size)
    return (c[hi] - c[lo]) / (hi - lo)


def new_figure(size: tuple[float, float]) -> Any:
    """A new Agg figure of ``size`` inches (object-oriented API: nothing global)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def title(fig: Any, scn: "Scenario", paper: str, extra: str = "") -> None:
    text = f"{scn.name}: {paper}" + (f" - {extra}" if extra else "")
    if scn.description:
        text += "\n" + scn.description
    fig.suptitle(text, fontsize=11)


def style(ax: Any, ylabel: str, xlabel: str = "time (s)", legend: bool = True) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")


def first_run(runs: Runs) -> tuple[dict, Trace, str]:
    """The first run, and a note for the title when there are others."""
    point, tr = runs[0]
    note = f"run 1 of {len(runs)} ({point})" if len(runs) > 1 else ""
    return point, tr, note


def color(i: int) -> str:
    return LOAD_COLORS[(i - 1) % len(LOAD_COLORS)]
