"""The results of a robustness sweep: one CSV row per point, written as results arrive.

Columns: ``index`` (the point's place in the sweep, :mod:`harness.sweep_space`), the
varied values (``repr``: exact), ``status`` (``ok`` or ``failed``), ``passed`` (every
target met: 1/0, empty for a failed run), ``target:<name>`` per target (1/0), every
metric of the scenario's kind, then ``worker``, ``wall_s``, ``peak_rss_mb`` and
``error`` (a failed run's reason). The metric columns are those of the first run that
completes; rows of failed runs that arrive before it wait for the header.

Each row is flushed when written, so a stopped sweep keeps every finished point; a
restarted one reads the file (:func:`read_table`) and skips the points it holds, keyed
by their values. A manifest (``sweep.json``) holds what else decides the results (the
scenario file's digest, ``--set``, the varied names): a restart with others is refused.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterator, Mapping, Sequence

from harness.errors import HarnessError, RecordingError
from harness.naming import SWEEP_FIGURE, SWEEP_LOCK, SWEEP_MANIFEST, SWEEP_SUMMARY, SWEEP_TABLE

# The files of a sweep in its --out folder (names built in harness.naming).
TABLE_NAME, SUMMARY_NAME, FIGURE_NAME, MANIFEST_NAME, LOCK_NAME = (
    SWEEP_TABLE, SWEEP_SUMMARY, SWEEP_FIGURE, SWEEP_MANIFEST, SWEEP_LOCK)
_TAIL = ("worker", "wall_s", "peak_rss_mb", "error")


@dataclass
class PointResult:
    """One point's outcome: its metrics and targets, or the error that stopped it."""

    index: int
    point: dict[str, Any]
    metrics: dict[str, float] = field(default_factory=dict)
    targets: dict[str, bool] = field(default_factory=dict)
    error: str = ""
    worker: str = ""
    wall_s: float = 0.0
    peak_rss_mb: float = 0.0
    fresh: bool = False  # this run opened its worker's FMUs (extracted, instantiated)

    @property
    def passed(self) -> bool | None:
        return None if self.error else all(self.targets.values())


def manifest(scn_source: Path | None, scn_name: str, sets: Mapping[str, Any],
             names: Sequence[str]) -> dict[str, Any]:
    """What a restart must share with the run that wrote the table."""
    digest = hashlib.sha256(scn_source.read_bytes()).hexdigest()[:16] if scn_source else ""
    return {"scenario": scn_name, "scenario_sha256": digest,
            "sets": {k: repr(v) for k, v in sets.items()}, "varied": list(names)}


def check_manifest(out_dir: Path, wanted: dict[str, Any]) -> None:
    """Write ``sweep.json`` in a new folder; refuse a folder holding another sweep."""
    path = out_dir / MANIFEST_NAME
    if path.is_file():
        try:
            have = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise RecordingError(f"{path}: cannot read the sweep's manifest: {err}") from err
        diff = [k for k in wanted if have.get(k) != wanted[k]]
        if diff:
            raise HarnessError(f"{out_dir} holds a sweep with other {', '.join(diff)} "
                               f"({', '.join(f'{k}={have.get(k)!r}' for k in diff)}); "
                               "use another --out")
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(wanted, indent=1) + "\n", encoding="utf-8")


@contextlib.contextmanager
def exclusive(out_dir: Path) -> Iterator[None]:
    """Hold ``out_dir``'s lock while a sweep writes there: a second sweep on the same
    folder at the same time would run the same points and write them twice."""
    import fcntl

    out_dir.mkdir(parents=True, exist_ok=True)
    with (out_dir / LOCK_NAME).open("a+", encoding="utf-8") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            raise HarnessError(f"another flexdrive sweep (pid {f.read().strip() or '?'}) is "
                               f"writing {out_dir}: wait for it or use another --out") from None
        f.truncate(0)
        f.write(str(os.getpid()))
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def read_table(path: Path, names: Sequence[str]) -> tuple[list[str], list[dict[str, str]]]:
    """``(header, rows)`` of an existing table (``[], []`` if there is none). A last
    line cut short by a killed process is dropped from the file."""
    if not path.is_file():
        return [], []
    text = path.read_text(encoding="utf-8")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
        path.write_text(text, encoding="utf-8")
    lines = text.splitlines()
    if not lines:
        return [], []
    header = next(csv.reader([lines[0]]))
    missing = [n for n in ("index", *names) if n not in header]
    if missing:
        raise HarnessError(f"{path} has no column {missing[0]!r}: it is of another sweep "
                           "(use another --out)")
    rows = [r for r in csv.DictReader(lines) if None not in r and len(r) == len(header)]
    return header, rows


def row_key(row: Mapping[str, str], names: Sequence[str]) -> tuple[str, ...]:
    """A table row's key: its varied values as written."""
    return tuple(row[n] for n in names)


def _cell(x: Any) -> str:
    if isinstance(x, bool):
        return "1" if x else "0"
    return repr(x) if isinstance(x, float) else str(x)


class TableWriter:
    """Appends :class:`PointResult` rows to ``path`` (flushed per row)."""

    def __init__(self, path: Path, names: Sequence[str], targets: Sequence[str],
                 header: Sequence[str] = ()) -> None:
        self.path, self.names, self.target_names = path, list(names), list(targets)
        self.header = list(header)
        self._pending: list[PointResult] = []
        self._file: IO[str] | None = None
        self._writer: Any = None
        if self.header:
            self._open()

    def _open(self) -> None:
        new = not self.path.is_file() or self.path.stat().st_size == 0
        try:
            self._file = self.path.open("a", encoding="utf-8", newline="")
        except OSError as err:
            raise RecordingError(f"cannot write {self.path}: {err}") from err
        self._writer = csv.writer(self._file, lineterminator="\n")
        if new:
            self._writer.writerow(self.header)
            self._file.flush()

    def _fixed(self) -> list[str]:
        return ["index", *self.names, "status", "passed",
                *(f"target:{t}" for t in self.target_names)]

    def write(self, res: PointResult) -> None:
        """Write ``res`` (a failed run before any completed one waits for the header)."""
        if not self.header:
            if res.error:
                self._pending.append(res)
                return
            self.header = [*self._fixed(), *res.metrics, *_TAIL]
            self._open()
            for r in self._pending:
                self._row(r)
            self._pending.clear()
        self._row(res)

    def _row(self, res: PointResult) -> None:
        cells = {"index": str(res.index), "status": "failed" if res.error else "ok",
                 "passed": "" if res.passed is None else _cell(res.passed),
                 "worker": res.worker, "wall_s": f"{res.wall_s:.3f}",
                 "peak_rss_mb": f"{res.peak_rss_mb:.1f}", "error": res.error}
        cells.update({n: repr(res.point[n]) for n in self.names})
        cells.update({f"target:{t}": _cell(v) for t, v in res.targets.items()})
        cells.update({m: _cell(v) for m, v in res.metrics.items() if m in self.header})
        self._writer.writerow([cells.get(h, "") for h in self.header])
        self._file.flush()

    def close(self) -> None:
        """Write what waits (a header without metric columns if no run completed)."""
        if self._pending:
            self.header = self.header or [*self._fixed(), *_TAIL]
            if self._file is None:
                self._open()
            for r in self._pending:
                self._row(r)
            self._pending.clear()
        if self._file is not None:
            self._file.close()
            self._file = None


def number(cell: str) -> float:
    """A table cell as a float (NaN if empty or not a number)."""
    try:
        return float(cell)
    except (TypeError, ValueError):
        return math.nan
