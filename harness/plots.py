"""Figures of a scenario's runs in the manner of the paper's Sec. 4 (Fig. 5-10, Table 2).

:func:`plot_scenario` draws the figure of the scenario's kind (each kind's ``plot`` in
:mod:`harness.kinds`) and writes one PNG of the fixed pixel size
:func:`figure_size_px` gives: the controller's estimates over the plant's ground truth,
angles in degrees. :func:`draw_scenario` returns the figure itself (what it shows can
be read back from its axes). A needed signal that was not recorded raises
:class:`PlotError` naming the scenario, the figure and the signal.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from harness.figures import DPI, Ctx, PlotError, new_figure, title
from harness.kinds import KINDS

if TYPE_CHECKING:
    from harness.scenarios import Scenario

__all__ = ["DPI", "PlotError", "draw_scenario", "figure_size_px", "plot_scenario"]


def _kind(name: str, scn_name: str = "") -> Any:
    if name not in KINDS:
        raise PlotError(f"{scn_name + ': ' if scn_name else ''}no figure for kind {name!r} "
                        f"(kinds: {', '.join(KINDS)})")
    return KINDS[name]


def figure_size_px(kind: str, n_points: int = 1) -> tuple[int, int]:
    """``(width, height)`` in pixels of the PNG :func:`plot_scenario` writes for
    ``kind`` (``n_points``: sweep points, which set the rows of ``rigid_motion``)."""
    w, h = _kind(kind).figure_size(n_points)
    return round(w * DPI), round(h * DPI)


def draw_scenario(scn: "Scenario", runs: Sequence[tuple[dict, Mapping[str, np.ndarray]]]) -> Any:
    """The scenario's figure (a matplotlib ``Figure``), drawn from ``runs``."""
    kind = _kind(scn.kind, scn.name)
    if not runs:
        raise PlotError(f"{scn.name}: no runs to plot")
    paper = all(scn.on_paper_rig(p) for p, _ in runs)
    caption = kind.caption(scn) if paper else f"{kind.name}, on a drive other than the paper's rig"
    fig = new_figure(kind.figure_size(len(runs)))
    note = kind.plot(Ctx(scn, caption, paper), runs, fig)
    title(fig, scn, caption, note or "")
    return fig


def plot_scenario(scn: "Scenario", runs: Sequence[tuple[dict, Mapping[str, np.ndarray]]],
                  path: str | Path) -> Path:
    """Draw the scenario's figure and write it to ``path`` as a PNG of
    :func:`figure_size_px` pixels; returns the path."""
    fig = draw_scenario(scn, runs)
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, format="png", dpi=DPI)
    except OSError as err:
        raise PlotError(f"{scn.name}: cannot write {out}: {err}") from err
    finally:
        fig.clear()
    return out
