"""Named traces: CSV files in the FMI cross-check style, and in-memory traces.

Format (what :class:`CsvTraceWriter` writes and :func:`read_trace` reads)::

    # versions: numpy 2.4.6, scipy 1.16.3, fmpy 0.3.32, pythonfmu 0.7.0
    "time","plant.i_a","plant.theta[1]",...,"controller.i_ref"
    0,0,0,...,0
    0.001,1.2e-05,3.4000000000000001e-09,...

- the first line is a comment with the versions of the packages that compute a trace
  (:func:`package_versions`): the same scenario, seed and versions give the same bytes
  on any CPU, other versions may not (a comparison says so, :mod:`harness.comparison`);
  a reader skips leading ``#`` lines (:func:`read_trace_versions` reads this one);
- then the header, every name double-quoted (a ``"`` inside a name is
  doubled, CSV style), ``time`` first;
- then one row per communication point, unquoted numbers separated by ``,``, lines
  ending in ``\\n``;
- a Real is written with ``repr`` (Python's shortest string that reads back to the
  same double), an Integer as an integer, non-finite values as ``nan``, ``inf``,
  ``-inf``: reading gives the exact doubles back, and two runs that compute the same
  doubles write byte-identical files.

Nothing lost, and marked: the writer writes ``x.partial.csv`` (:func:`partial_path`)
and renames it to ``x.csv`` only when the run completes. A run that fails or is
stopped (an FMU failure, SIGINT, SIGTERM) ends its file with one marker line::

    # partial trace: stopped at step 250 of 1000 (t = 0.25 s), last row t = 0.25 s: <why>

and leaves it under the partial name. Rows are flushed every ``flush_every`` rows, so
a process killed outright (SIGKILL) leaves ``x.partial.csv`` readable up to the last
flush, without a marker: the name says it is partial. :func:`read_trace_info` reads a
trace and says whether it is partial and why; :func:`harness.comparison.compare_files`
fails on a partial trace. A complete file has no marker (the reference files are
complete files).
"""
from __future__ import annotations

import csv
import io
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from harness.errors import RecordingError
from harness.naming import PARTIAL_SUFFIX, partial_path

log = logging.getLogger(__name__)

#: First characters of the marker line of a partial trace.
PARTIAL_MARK = "# partial trace:"
#: First characters of the versions line at the top of a trace.
VERSIONS_MARK = "# versions:"
#: The packages whose versions a trace records (they compute it).
VERSIONED_PACKAGES = ("numpy", "scipy", "fmpy", "pythonfmu")


def package_versions() -> dict[str, str]:
    """``{package: version}`` of :data:`VERSIONED_PACKAGES` installed here ("absent" if not)."""
    from importlib import metadata

    out = {}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def versions_line(versions: dict[str, str] | None = None) -> str:
    """The comment line (without its newline) naming ``versions`` (default: these)."""
    v = package_versions() if versions is None else versions
    return VERSIONS_MARK + " " + ", ".join(f"{k} {v[k]}" for k in v)


def parse_versions_line(line: str) -> dict[str, str]:
    """Inverse of :func:`versions_line` (``{}`` if ``line`` is not one)."""
    if not line.startswith(VERSIONS_MARK):
        return {}
    out = {}
    for part in line[len(VERSIONS_MARK):].split(","):
        name, _, version = part.strip().partition(" ")
        if name:
            out[name] = version.strip()
    return out


def read_trace_versions(path: str | Path) -> dict[str, str]:
    """The versions a trace file records in its first line (``{}``: none, an older file)."""
    try:
        with open(path, encoding="utf-8") as f:
            return parse_versions_line(f.readline().rstrip("\n"))
    except OSError as err:
        raise RecordingError(f"cannot read {path}: {err}") from err


@dataclass(frozen=True)
class Stop:
    """Where a run stopped before its end: step ``step`` of ``n_steps`` at ``time``
    (both None: before the first step, at the FMUs' start), and why."""

    step: int | None
    time: float | None
    n_steps: int
    reason: str

    def marker(self, last_time: float | None = None) -> str:
        """The marker line (without its newline); ``last_time``: the time of the last
        row written (None: no row)."""
        where = ("during initialisation, before step 0" if self.step is None
                 else f"at step {self.step} of {self.n_steps} (t = {self.time!r} s)")
        rows = f"last row t = {last_time!r} s" if last_time is not None else "no rows"
        return f"{PARTIAL_MARK} stopped {where}, {rows}: {' '.join(self.reason.split())}"


def format_value(x: float | int) -> str:
    """Exact, deterministic text of one value (``repr`` of a float, ``str`` of an int)."""
    if isinstance(x, float):
        return repr(x) if math.isfinite(x) else ("nan" if x != x else ("inf" if x > 0 else "-inf"))
    return str(int(x))


class CsvTraceWriter:
    """Write rows incrementally to :func:`partial_path` of ``path``, renamed to ``path``
    when closed complete (a :class:`harness.observers.TraceSink`): an older complete
    trace at ``path`` stays until the new one replaces it.

    Args:
        path: the CSV file of the complete trace (its folder is created).
        flush_every: rows between flushes to the operating system.
    """

    def __init__(self, path: str | Path, flush_every: int = 100) -> None:
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self.flush_every = max(1, int(flush_every))
        self._f: io.TextIOWrapper | None = None
        self._n = 0
        self._last: float | None = None
        self.stop: Stop | None = None

    def begin(self, names: Sequence[str]) -> None:
        if not names or names[0] != "time":
            raise RecordingError(f"{self.path}: the first column must be 'time', got {names[:1]}")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.partial, "w", encoding="utf-8", newline="\n")
        except OSError as err:
            raise RecordingError(f"cannot write {self.partial}: {err}") from err
        self._f.write(versions_line() + "\n")
        self._f.write(",".join('"' + n.replace('"', '""') + '"' for n in names) + "\n")
        self._f.flush()
        self._n, self.stop, self._last = 0, None, None

    def write(self, row: Sequence[float | int]) -> None:
        if self._f is None:
            raise RecordingError(f"{self.path}: write before begin or after close")
        self._f.write(",".join(map(format_value, row)) + "\n")
        self._n += 1
        self._last = row[0]
        if self._n % self.flush_every == 0:
            self._f.flush()

    def close(self, stop: Stop | None = None) -> None:
        """Complete (``stop`` None: rename to ``path``) or mark the trace partial."""
        if self._f is None:
            return
        f, self._f, self.stop = self._f, None, stop
        try:
            if stop is not None:
                f.write(stop.marker(self._last) + "\n")
            f.close()
            if stop is None:
                os.replace(self.partial, self.path)
        except OSError as err:
            raise RecordingError(f"cannot finish {self.partial}: {err}") from err

    @property
    def rows(self) -> int:
        """Data rows written so far."""
        return self._n


class MemoryTrace:
    """Keep rows in memory (a :class:`harness.coupling.TraceSink`); :meth:`arrays`
    gives the same dict as :func:`read_trace`."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.rows: list[list[float | int]] = []
        self.stop: Stop | None = None

    def begin(self, names: Sequence[str]) -> None:
        self.names = list(names)
        self.rows = []

    def write(self, row: Sequence[float | int]) -> None:
        self.rows.append(list(row))

    def close(self, stop: Stop | None = None) -> None:
        self.stop = stop

    def arrays(self) -> dict[str, np.ndarray]:
        """Column name -> float64 array (time first)."""
        data = np.array(self.rows, dtype=float).reshape(len(self.rows), len(self.names))
        return {n: data[:, i].copy() for i, n in enumerate(self.names)}


def read_trace(path: str | Path) -> dict[str, np.ndarray]:
    """Read a trace CSV (the format above, or any CSV with a header of names and a
    ``time`` column first) into ``{name: float64 array}``, in file order; a partial
    trace is read too (with a warning; :func:`read_trace_info` says why it is partial)."""
    traces, partial = read_trace_info(path)
    if partial:
        log.warning("%s: %s", path, partial)
    return traces


def read_trace_info(path: str | Path) -> tuple[dict[str, np.ndarray], str]:
    """The trace and ``""`` if it is complete, else what makes it partial (its marker,
    or its partial name without a marker: the writer was killed or is still running).

    A last line without its newline (a writer killed mid-line, possibly mid-number) is
    dropped; any other malformed row raises :class:`RecordingError` naming the line."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise RecordingError(f"cannot read {p}: {err}") from err
    lines = text.split("\n")
    while lines and lines[0].startswith("#"):  # the versions line (and any comment before the header)
        lines.pop(0)
    if not lines or not lines[0].strip():
        raise RecordingError(f"{p}: empty file, no header")
    names = [n.strip() for n in next(csv.reader([lines[0]]))]
    if not names or names[0] != "time":
        raise RecordingError(f"{p}: the first column must be 'time', got {names[:1]}")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise RecordingError(f"{p}: duplicate column names {dup}")
    body = lines[1:]
    partial = ""
    if body and body[-1] == "":
        body.pop()
    elif body:  # no final newline: the writer was cut mid-line (even mid-number)
        partial = f"the last line ({len(body) + 1}) is cut off"
        body.pop()
    if body and body[-1].startswith(PARTIAL_MARK):
        partial = "partial trace: " + body.pop()[len(PARTIAL_MARK):].strip()
    elif p.stem.endswith(PARTIAL_SUFFIX) or partial:
        partial = ("partial trace: no end marker (the writer was killed or is still "
                   "running)" + (f"; {partial}" if partial else ""))
    rows: list[list[float]] = []
    for i, line in enumerate(body, start=2):
        parts = line.split(",")
        try:
            if len(parts) != len(names):
                raise ValueError(f"{len(parts)} fields, header has {len(names)}")
            rows.append([float(x) for x in parts])
        except ValueError as err:
            raise RecordingError(f"{p}, line {i}: {err}") from err
    data = np.array(rows, dtype=float).reshape(len(rows), len(names))
    return {n: data[:, j].copy() for j, n in enumerate(names)}, partial
