"""What every scenario kind declares, and the helpers the kinds share.

A kind (one module of :mod:`harness.kinds`) is a :class:`Kind`: the names of its
metrics (templates: ``{}`` stands for a label such as a load number or ``f=1``), the
function computing its report rows from the runs, the function drawing its figure and
the figure's size. ``runs`` are ``(sweep point, traces)`` pairs; a trace maps
``time`` and ``role.variable`` names to arrays.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np

from harness import metrics as M
from harness.fmu_files import model_description
from harness.naming import CONTROLLER_FMU, PLANT_FMU

if TYPE_CHECKING:
    from harness.figures import Ctx
    from harness.scenarios import Scenario

Trace = Mapping[str, np.ndarray]
Runs = Sequence[tuple[dict, Trace]]


@dataclass
class Row:
    """One line of a report: a metric, the paper's figure, ours, the target."""

    metric: str
    value: float
    unit: str = ""
    paper: str = ""
    target: str = ""
    passed: bool | None = None


@dataclass(frozen=True)
class Kind:
    """One kind of experiment: its metrics, report rows and figure.

    Attributes:
        name: the scenario files' ``kind``.
        metrics: templates of the metric names :attr:`rows` computes (``{}``: a label).
        rows: ``rows(scenario, runs) -> [Row]``.
        plot: ``plot(ctx, runs, figure) -> note for the title or None``.
        caption: ``caption(scenario)``: which figure of the paper it corresponds to.
        figsize: ``(width, height)`` inches; ``row_height`` > 0: the height is
            ``height + row_height * sweep points`` instead.
        options: keys the scenario's ``[report]`` table may give (:func:`kind_option`).
    """

    name: str
    metrics: tuple[str, ...]
    rows: Callable[["Scenario", Runs], list[Row]]
    plot: Callable[["Ctx", Runs, Any], str | None]
    caption: Callable[["Scenario"], str]
    figsize: tuple[float, float]
    row_height: float = 0.0
    options: tuple[str, ...] = ()

    def figure_size(self, n_points: int = 1) -> tuple[float, float]:
        w, h = self.figsize
        return (w, h + self.row_height * max(1, n_points)) if self.row_height else (w, h)

    def knows(self, metric: str) -> bool:
        """Whether ``metric`` is one of :attr:`metrics` (optionally with a sweep point's
        ``[label]`` after it)."""
        return any(re.fullmatch(_pattern(m) + r"(\[[^\]]+\])?", metric) for m in self.metrics)


def _pattern(template: str) -> str:
    return "".join(r"[^\]]+" if part == "{}" else re.escape(part)
                   for part in re.split(r"(\{\})", template))


# ------------------------------------------------------------------ shared helpers
def plant_parameter(scn: "Scenario", name: str, point: Mapping[str, Any] | None = None) -> float:
    """The plant's true ``name`` in this run: the sweep point's, the scenario's, or the
    default of the plant FMU it runs on (read from its model description)."""
    point = point or {}
    if f"plant.{name}" in point:
        return float(point[f"plant.{name}"])
    if name in scn.plant:
        return float(scn.plant[name])
    md = model_description(scn.plant_fmu or PLANT_FMU)
    return float(next(v.start for v in md.modelVariables if v.name == name))


def controller_value(scn: "Scenario", name: str, default: float,
                     point: Mapping[str, Any] | None = None) -> float:
    """A controller start value of the run: the sweep point's, the scenario's, or
    ``default``."""
    point = point or {}
    return float(point.get(f"controller.{name}", scn.controller.get(name, default)))


def kind_option(scn: "Scenario", name: str, point: Mapping[str, Any] | None = None) -> float:
    """A number a kind needs about the experiment: the run's controller value ``name``
    (sweep point, scenario, the controller FMU's default) if the controller has such a
    parameter, else the scenario's ``[report]`` table."""
    point = point or {}
    if f"controller.{name}" in point or name in scn.controller:
        return controller_value(scn, name, 0.0, point)
    fmu = scn.controller_fmu or CONTROLLER_FMU
    if fmu.is_file():
        md = model_description(fmu)
        start = next((v.start for v in md.modelVariables if v.name == name), None)
        if start is not None:
            return float(start)
    if name in scn.report:
        return float(scn.report[name])
    raise M.MetricError(f"{scn.name}: the report needs {name!r}: the controller has no such "
                        "parameter; give it in the scenario's [report] table")


def controlled_load(scn: "Scenario", point: Mapping[str, Any] | None = None) -> int:
    """The load the controller feeds back (``controlled_mass``, default 3)."""
    return int(controller_value(scn, "controlled_mass", 3, point))


def set_point(scn: "Scenario", point: Mapping[str, Any] | None = None) -> float:
    """The controlled load's set-point ``theta_ref`` (rad, default pi/2)."""
    return controller_value(scn, "theta_ref", math.pi / 2, point)


def n_loads(tr: Trace) -> int:
    """How many ``plant.theta[i]`` the trace holds."""
    return sum(1 for k in tr if k.startswith("plant.theta["))


def k_error_pct(scn: "Scenario", tr: Trace, point: Mapping[str, Any] | None = None) -> float:
    """``k_hat``'s relative error against the plant's true ``k`` (%)."""
    return 100.0 * M.relative_error(M.final_value(tr, "controller.k_hat"),
                                    plant_parameter(scn, "k", point))


def k_rows(scn: "Scenario", tr: Trace, point: Mapping[str, Any] | None = None) -> list[Row]:
    """The two ``k_hat`` rows of a closed-loop run."""
    e = k_error_pct(scn, tr, point)
    return [Row("k_hat_error_pct", e, "%", "-3.7 (Table 2 mean vs Eq. 23)"),
            Row("k_hat_abs_error_pct", abs(e), "%", "3.7")]


K_METRICS = ("k_hat_error_pct", "k_hat_abs_error_pct")
