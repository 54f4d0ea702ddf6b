"""Reports: each scenario's metrics against the plant's ground truth, beside the paper.

:func:`evaluate` turns a scenario's runs (one per sweep point) into a
:class:`ScenarioReport`: rows of (metric, paper's figure, this run's value, target,
pass) from the scenario's kind (:mod:`harness.kinds`); :func:`to_markdown` writes the
table and :mod:`harness.plots` the figures. Targets in the scenario file name a metric
of the kind (the ``metric`` key, checked when the file is read) and give ``min`` and/or
``max``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

from harness.errors import HarnessError
from harness.kinds import get_kind
from harness.kinds.base import Row, plant_parameter

if TYPE_CHECKING:
    from harness.scenarios import Scenario

Trace = Mapping[str, np.ndarray]

__all__ = ["Row", "ScenarioReport", "evaluate", "plant_parameter", "to_markdown", "to_text"]


@dataclass
class ScenarioReport:
    """The metrics of one scenario."""

    scenario: "Scenario"
    rows: list[Row] = field(default_factory=list)
    fault: str = ""  # the controller faulted or never reached its phase (harness.runner)

    @property
    def passed(self) -> bool:
        """No fault, and no target failed."""
        return not self.fault and all(r.passed is not False for r in self.rows)

    @property
    def verdict(self) -> str:
        """``fault: ...`` (or why the controller stopped short), ``FAIL``, ``no targets``
        or ``pass``."""
        if self.fault:
            return self.fault if self.fault.startswith("fault: ") else f"fault: {self.fault}"
        if not self.passed:
            return "FAIL"
        return "pass" if self.scenario.targets else "no targets"

    def value(self, metric: str) -> float:
        """The value of ``metric`` (the first row of that name)."""
        for r in self.rows:
            if r.metric == metric:
                return r.value
        raise HarnessError(f"{self.scenario.name}: no metric {metric!r} "
                           f"(has {[r.metric for r in self.rows]})")


def evaluate(scn: "Scenario", runs: Sequence[tuple[dict, Trace]], fault: str = "") -> ScenarioReport:
    """Metrics of ``runs`` (``(sweep point, traces)`` pairs) and the scenario's targets;
    a ``fault`` (the controller's, :func:`harness.runner.controller_verdict`) stands in
    for them. The paper's figures are kept only for the paper's experiment on its rig
    (:meth:`Scenario.on_paper_rig`)."""
    if fault:
        return ScenarioReport(scn, [], fault)
    rows = get_kind(scn.kind).rows(scn, runs)
    if not all(scn.on_paper_rig(p) for p, _ in runs):
        for r in rows:
            r.paper = ""
    report = ScenarioReport(scn, rows)
    for name, tgt in scn.targets.items():
        try:
            row = next(r for r in rows if r.metric == tgt["metric"])
        except StopIteration:
            raise HarnessError(f"{scn.name}: target {name!r} names metric {tgt['metric']!r}, "
                               f"which a {scn.kind!r} scenario does not compute "
                               f"({', '.join(r.metric for r in rows)})") from None
        lo, hi = tgt.get("min"), tgt.get("max")
        row.passed = (lo is None or row.value >= lo) and (hi is None or row.value <= hi)
        row.target = " ".join(s for s in ((f">= {lo:g}" if lo is not None else ""),
                                          (f"<= {hi:g}" if hi is not None else "")) if s)
    return report


def _fmt(x: float) -> str:
    if math.isinf(x):
        return "never"
    return f"{x:.4g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.3e}"


def to_markdown(reports: Sequence[ScenarioReport], figures: Mapping[str, Path] | None = None) -> str:
    """The reports as Markdown: one table per scenario, beside the paper's figures."""
    lines = ["# Sensorless flexible drive: report", ""]
    for rep in reports:
        scn = rep.scenario
        verdict = "**FAIL**" if rep.verdict == "FAIL" else rep.verdict
        lines += [f"## {scn.name} ({verdict})", "", scn.description, "",
                  "| metric | this product | unit | paper | target | |",
                  "|---|---|---|---|---|---|"]
        for r in rep.rows:
            mark = "" if r.passed is None else ("ok" if r.passed else "**fail**")
            lines.append(f"| {r.metric} | {_fmt(r.value)} | {r.unit} | {r.paper} | {r.target} | {mark} |")
        if figures and scn.name in figures:
            lines += ["", f"![{scn.name}]({figures[scn.name].name})"]
        lines.append("")
    return "\n".join(lines)


def to_text(reports: Sequence[ScenarioReport]) -> str:
    """A plain-text table for the terminal."""
    out = []
    for rep in reports:
        out.append(f"{rep.scenario.name}: {rep.verdict}")
        w = max((len(r.metric) for r in rep.rows), default=10)
        for r in rep.rows:
            mark = "" if r.passed is None else ("  ok" if r.passed else "  FAIL")
            tgt = f"  target {r.target}" if r.target else ""
            pap = f"  paper: {r.paper}" if r.paper else ""
            out.append(f"  {r.metric:<{w}}  {_fmt(r.value):>10} {r.unit:<9}{pap}{tgt}{mark}")
    return "\n".join(out)
