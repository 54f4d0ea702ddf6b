"""Parameter sweeps of a scenario, scaled out on Dask.

A scenario's ``[sweep]`` table lists values per start value (zipped columns); each
point is an independent co-simulation, run as one ``dask.delayed`` task.  The default
scheduler is Dask's ``processes``: every worker is its own interpreter, which the
PythonFMU FMUs need (they run inside the host's interpreter and share its modules, so
two co-simulations must not share a process at the same time).  ``sync`` runs the
points one after the other in this process (for tests and debugging); a
``dask.distributed`` cluster is used when ``scheduler`` is its address
(``tcp://host:8786``, with the ``distributed`` package installed).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flexdrive_common.errors import FlexDriveError
from harness.errors import HarnessError, describe
from harness.naming import point_label, trace_path
from harness.runner import run_scenario
from harness.scenario_check import check_scenario, descriptions
from harness.scenarios import Scenario

log = logging.getLogger(__name__)


@dataclass
class SweepRun:
    """One point of a sweep: its overrides, its CSV (if written) and its traces, or
    the error that stopped it (the CSV then holds everything before)."""

    point: dict[str, Any]
    csv_path: Path | None
    traces: dict[str, np.ndarray]
    error: str = ""


def _run_point(scn: Scenario, point: dict[str, Any], csv_path: Path | None) -> SweepRun:
    try:
        run = run_scenario(scn.with_overrides(point), csv_path, progress=False)
    except FlexDriveError as err:  # returned, not raised: the caller names the point
        return SweepRun(point, csv_path, {}, describe(err))
    return SweepRun(point, csv_path, run.traces)


def run_sweep(scn: Scenario, out_dir: str | Path | None = None, *,
              scheduler: str = "processes", workers: int | None = None) -> list[SweepRun]:
    """Run every point of ``scn``'s sweep; CSVs go to ``out_dir`` (:func:`harness.naming.trace_path`).

    Raises :class:`HarnessError` for an unknown scheduler, or naming the first point
    that failed and why (every point's CSV is kept).
    """
    import dask

    points = scn.sweep_points()
    check_scenario(scn, descriptions(scn))  # every point, before any process starts
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    tasks = [dask.delayed(_run_point)(
        scn, point, trace_path(out, scn.name, point) if out is not None else None)
        for point in points]
    log.info("sweep %s: %d points on %s", scn.name, len(points), scheduler)
    if scheduler.startswith("tcp://"):
        try:
            from distributed import Client
        except ImportError as err:
            raise HarnessError("a cluster scheduler needs the `distributed` package") from err
        with Client(scheduler) as client:
            return _checked(scn, list(client.gather(client.compute(tasks))))
    if scheduler not in ("processes", "sync"):
        # Not "threads": PythonFMU FMUs of several co-simulations would then run in one
        # interpreter at once.
        raise HarnessError(f"unknown scheduler {scheduler!r}: use processes, sync or tcp://...")
    kwargs: dict[str, Any] = {"scheduler": scheduler}
    if workers is not None and scheduler == "processes":
        kwargs["num_workers"] = workers
    return _checked(scn, list(dask.compute(*tasks, **kwargs)))


def _checked(scn: Scenario, runs: list[SweepRun]) -> list[SweepRun]:
    failed = [r for r in runs if r.error]
    if failed:
        raise HarnessError(f"sweep {scn.name}: {len(failed)} of {len(runs)} points failed; "
                           f"first {failed[0].point}: {failed[0].error}")
    return runs


__all__ = ["SweepRun", "point_label", "run_sweep"]
