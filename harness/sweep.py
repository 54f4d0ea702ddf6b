"""Parameter sweeps of a scenario, scaled out on Dask.

Two kinds: :func:`run_map` evaluates the points of a robustness sweep (``flexdrive
sweep``, :mod:`harness.sweep_space`) on a ``dask.distributed`` cluster, one task per
point, each returning its metrics and targets (:class:`harness.sweep_table.PointResult`)
as it finishes; :func:`run_sweep` runs a scenario's own ``[sweep]`` and keeps the traces.

:func:`run_map` starts a local cluster (processes, one worker per core, one thread
each: PythonFMU FMUs run inside the worker's interpreter, so two co-simulations must
never share a process at the same time) and stops it at the end, or uses an existing
one at ``scheduler`` (``tcp://host:port``) unchanged. Each worker process opens the FMUs
once and resets the same instances for every later point (:func:`worker_cosimulation`):
the client reads the FMU files and sends their bytes to every worker once
(:class:`FmuFile`), each worker copies them into its machine's cache and extracts them
there. A point that fails returns its error text; the sweep goes on. A worker process
that ran FMUs in its task thread frees their instances when it exits
(:func:`close_worker_cosimulations`, the first exit handler).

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

import atexit
import hashlib
import logging
import os
import socket
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from flexdrive_common.errors import FlexDriveError
from harness.errors import ControllerFault, HarnessError, describe
from harness.naming import point_label, trace_path
from harness.runner import run_scenario
from harness.scenario_check import check_scenario, descriptions
from harness.scenarios import Scenario
from harness.sweep_table import PointResult

log = logging.getLogger(__name__)


@dataclass
class SweepRun:
    """One point of a sweep: its overrides, its CSV (if written) and its traces, or
    the error that stopped it (the CSV then holds everything before)."""

    point: dict[str, Any]
    csv_path: Path | None
    traces: dict[str, np.ndarray]
    error: str = ""
    fault: str = ""  # the run completed, but the controller faulted (harness.runner)


def _run_point(scn: Scenario, point: dict[str, Any], csv_path: Path | None) -> SweepRun:
    try:
        run = run_scenario(scn.with_overrides(point), csv_path, progress=False)
    except FlexDriveError as err:  # returned, not raised: the caller names the point
        return SweepRun(point, csv_path, {}, describe(err))
    return SweepRun(point, csv_path, run.traces, fault=run.result.extra["fault"])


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


# ------------------------------------------------------------- robustness maps
#: The co-simulation each worker process keeps open: (pid, plant, controller, the
#: files' versions) -> CoSimulation. The pid keeps a forked child off its parent's.
_WORKER_SIMS: dict[tuple[Any, ...], Any] = {}
_EXIT_HOOKED = False


@dataclass(frozen=True)
class FmuFile:
    """An FMU's bytes as the client read them, sent once to every worker (the workers
    need no shared file system, and a sweep runs one version even if dist/ is rebuilt
    meanwhile)."""

    stem: str
    digest: str  # sha256 of data
    data: bytes

    @classmethod
    def read(cls, path: str | Path) -> "FmuFile":
        p = Path(path)
        try:
            data = p.read_bytes()
        except OSError as err:
            raise HarnessError(f"cannot read the FMU {p}: {err}") from err
        return cls(p.stem, hashlib.sha256(data).hexdigest(), data)

    def local_copy(self) -> Path:
        """The file in this machine's cache (``<cache>/sweep/<stem>-<digest>.fmu``),
        written once (to a temporary name, then renamed: processes may race)."""
        from harness.fmu_files import default_cache_dir

        root = default_cache_dir() / "sweep"
        path = root / f"{self.stem}-{self.digest[:16]}.fmu"
        if not path.is_file():
            root.mkdir(parents=True, exist_ok=True)
            tmp = root / f".{path.name}.{os.getpid()}.tmp"
            tmp.write_bytes(self.data)
            tmp.replace(path)
        return path


def worker_cosimulation(plant: FmuFile, controller: FmuFile | None) -> tuple[Any, bool]:
    """This process's open co-simulation of ``plant`` and ``controller`` (copied into
    the cache, extracted and instantiated on the first call; again only for other
    FMU contents); ``(sim, opened_now)``."""
    from harness.master import CoSimulation

    global _EXIT_HOOKED
    key = (os.getpid(), plant.digest, controller.digest if controller else None)
    sim = _WORKER_SIMS.get(key)
    if sim is not None:
        return sim, False
    for old in [k for k in _WORKER_SIMS if k[0] == key[0]]:
        _WORKER_SIMS.pop(old).close()  # other FMUs now: free the older instances
    for old in [k for k in _WORKER_SIMS if k[0] != key[0]]:
        _WORKER_SIMS.pop(old)  # a parent's, inherited by fork: never touched here
    sim = CoSimulation(plant.local_copy(), controller.local_copy() if controller else None)
    if not _EXIT_HOOKED and threading.current_thread() is not threading.main_thread():
        atexit.register(close_worker_cosimulations)
        _EXIT_HOOKED = True
    _WORKER_SIMS[key] = sim
    return sim, True


def close_worker_cosimulations() -> int:
    """Free this process's open co-simulations (before the worker exits: PythonFMU
    instances left to the interpreter's shutdown crash it); how many were open."""
    n = 0
    for key in [k for k in _WORKER_SIMS if k[0] == os.getpid()]:
        _WORKER_SIMS.pop(key).close()
        n += 1
    return n


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def evaluate_point(scn: Scenario, index: int, point: dict[str, Any], plant: FmuFile,
                   controller: FmuFile | None) -> PointResult:
    """Run ``scn`` at ``point`` on this worker's FMUs and evaluate its kind's metrics
    and targets; any failure is returned as the result's ``error``, not raised."""
    from harness.report import evaluate

    t0 = time.perf_counter()
    res = PointResult(index, dict(point), worker=f"{socket.gethostname()}:{os.getpid()}")
    try:
        s = scn.with_overrides(point)
        sim, res.fresh = worker_cosimulation(plant, controller)
        run = run_scenario(s, None, sim=sim, progress=False)
        if run.result.extra["fault"]:
            raise ControllerFault(run.result.extra["fault"])
        rep = evaluate(s, [({}, run.traces)])
        res.metrics = {r.metric: float(r.value) for r in rep.rows}
        for name, tgt in s.targets.items():
            res.targets[name] = next(r.passed for r in rep.rows if r.metric == tgt["metric"])
    except Exception as err:  # noqa: BLE001 - a failed point is a row, not the end
        res.error = describe(err) if isinstance(err, FlexDriveError) else (
            f"{type(err).__name__}: {err}")
        res.metrics, res.targets = {}, {}
    res.wall_s = time.perf_counter() - t0
    res.peak_rss_mb = _peak_rss_mb()
    return res


@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: of the cluster at ``scheduler``, or of a local cluster
    of ``workers`` processes (default one per core) with one thread each, stopped at
    the end."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as err:
        raise HarnessError("a sweep needs the `distributed` package "
                           "(pip install distributed)") from err
    if scheduler is not None:
        if not scheduler.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
            raise HarnessError(f"--scheduler {scheduler!r}: give an address like tcp://host:8786")
        try:
            client = Client(scheduler, timeout=20)
        except (OSError, TimeoutError) as err:
            raise HarnessError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from err
        with client:
            yield client
        return
    n = workers if workers is not None else (os.cpu_count() or 1)
    if n < 1:
        raise HarnessError(f"--workers {n}: must be >= 1")
    # Dask's own INFO lines (cluster start and stop) only with -v.
    dlog = logging.getLogger("distributed")
    saved = dlog.level
    if not log.isEnabledFor(logging.INFO):
        dlog.setLevel(logging.WARNING)
    try:
        # dashboard ":0": a free port (the scheduler's HTTP server runs even without a
        # dashboard, on 8787 unless told, warning when another cluster holds it).
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                          dashboard_address=":0") as cluster, Client(cluster) as client:
            yield client
            # Our workers, all idle now: free the FMUs before they exit (not after an
            # interrupt: a task thread may still be stepping them).
            client.run(close_worker_cosimulations)
    finally:
        dlog.setLevel(saved)


def run_map(scn: Scenario, todo: Sequence[tuple[int, dict[str, Any]]],
            on_result: Callable[[PointResult], None], *, workers: int | None = None,
            scheduler: str | None = None, plant: str | Path | None = None,
            controller: str | Path | None = None, client: Any = None) -> None:
    """Evaluate every ``(index, point)`` of ``todo`` on Dask (``client``, else a
    :func:`dask_client` of ``workers``/``scheduler``), handing each result to
    ``on_result`` as it arrives (in this process)."""
    from harness.naming import CONTROLLER_FMU, PLANT_FMU

    if not todo:
        return
    p = FmuFile.read(plant or scn.plant_fmu or PLANT_FMU)
    c = (FmuFile.read(controller or scn.controller_fmu or CONTROLLER_FMU) if scn.closed_loop
         else None)
    if client is not None:
        _gather(client, scn, todo, on_result, p, c)
        return
    with dask_client(workers, scheduler) as own:
        _gather(own, scn, todo, on_result, p, c)


def _gather(client: Any, scn: Scenario, todo: Sequence[tuple[int, dict[str, Any]]],
            on_result: Callable[[PointResult], None], p: FmuFile, c: FmuFile | None) -> None:
    from distributed import as_completed

    # Once to every worker, not with every task. Keys of their own (hash=False): a
    # second sweep on the same cluster scattering under the same content keys while
    # the first one's are being released hung its tasks.
    sent = client.scatter([f for f in (p, c) if f is not None], broadcast=True, hash=False)
    fmus = [*sent, None][:2]
    futures = {client.submit(evaluate_point, scn, i, point, *fmus, pure=False): (i, point)
               for i, point in todo}
    log.info("sweep %s: %d points on %s", scn.name, len(todo), client.scheduler.address)
    for fut in as_completed(futures):
        try:
            res = fut.result()
        except Exception as err:  # noqa: BLE001 - e.g. the worker died (KilledWorker)
            i, point = futures[fut]
            res = PointResult(i, dict(point), error=f"{type(err).__name__}: {err}")
        fut.release()
        on_result(res)


__all__ = ["FmuFile", "SweepRun", "close_worker_cosimulations", "dask_client", "evaluate_point",
           "point_label", "run_map", "run_sweep", "worker_cosimulation"]
