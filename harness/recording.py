"""Named traces: CSV files in the FMI cross-check style, and in-memory traces.

Format (what :class:`CsvTraceWriter` writes and :func:`read_trace` reads)::

    "time","plant.i_a","plant.theta[1]",...,"controller.i_ref"
    0,0,0,...,0
    0.001,1.2e-05,3.4000000000000001e-09,...

- the first row is the header, every name double-quoted (a ``"`` inside a name is
  doubled, CSV style), ``time`` first;
- then one row per communication point, unquoted numbers separated by ``,``, lines
  ending in ``\\n``;
- a Real is written with ``repr`` (Python's shortest string that reads back to the
  same double), an Integer as an integer, non-finite values as ``nan``, ``inf``,
  ``-inf``: reading gives the exact doubles back, and two runs that compute the same
  doubles write byte-identical files.

The writer flushes every ``flush_every`` rows (and on close), so a run that fails, or a
process that dies, leaves a readable file of every row up to the last flush; the
master closes its sinks on the way out of a failing run, so a failure reported by an
FMU loses nothing.
"""
from __future__ import annotations

import csv
import io
import logging
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from harness.errors import RecordingError

log = logging.getLogger(__name__)


def format_value(x: float | int) -> str:
    """Exact, deterministic text of one value (``repr`` of a float, ``str`` of an int)."""
    if isinstance(x, float):
        return repr(x) if math.isfinite(x) else ("nan" if x != x else ("inf" if x > 0 else "-inf"))
    return str(int(x))


class CsvTraceWriter:
    """Write rows to ``path`` incrementally (a :class:`harness.coupling.TraceSink`).

    Args:
        path: the CSV file (its folder is created).
        flush_every: rows between flushes to the operating system.
    """

    def __init__(self, path: str | Path, flush_every: int = 100) -> None:
        self.path = Path(path)
        self.flush_every = max(1, int(flush_every))
        self._f: io.TextIOWrapper | None = None
        self._n = 0
        self._width = 0

    def begin(self, names: Sequence[str]) -> None:
        if not names or names[0] != "time":
            raise RecordingError(f"{self.path}: the first column must be 'time', got {names[:1]}")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "w", encoding="utf-8", newline="\n")
        except OSError as err:
            raise RecordingError(f"cannot write {self.path}: {err}") from err
        self._width = len(names)
        self._f.write(",".join('"' + n.replace('"', '""') + '"' for n in names) + "\n")
        self._f.flush()
        self._n = 0

    def write(self, row: Sequence[float | int]) -> None:
        if self._f is None:
            raise RecordingError(f"{self.path}: write before begin or after close")
        self._f.write(",".join(map(format_value, row)) + "\n")
        self._n += 1
        if self._n % self.flush_every == 0:
            self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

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

    def begin(self, names: Sequence[str]) -> None:
        self.names = list(names)
        self.rows = []

    def write(self, row: Sequence[float | int]) -> None:
        self.rows.append(list(row))

    def close(self) -> None:
        pass

    def arrays(self) -> dict[str, np.ndarray]:
        """Column name -> float64 array (time first)."""
        data = np.array(self.rows, dtype=float).reshape(len(self.rows), len(self.names))
        return {n: data[:, i].copy() for i, n in enumerate(self.names)}


def read_trace(path: str | Path) -> dict[str, np.ndarray]:
    """Read a trace CSV (the format above, or any CSV with a header of names and a
    ``time`` column first) into ``{name: float64 array}``, in file order.

    A last line without its newline (a writer killed mid-line, possibly mid-number)
    is dropped with a warning; any other malformed row raises :class:`RecordingError`
    naming the line."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise RecordingError(f"cannot read {p}: {err}") from err
    lines = text.split("\n")
    if not lines or not lines[0].strip():
        raise RecordingError(f"{p}: empty file, no header")
    names = next(csv.reader([lines[0]]))
    names = [n.strip() for n in names]
    if not names or names[0] != "time":
        raise RecordingError(f"{p}: the first column must be 'time', got {names[:1]}")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise RecordingError(f"{p}: duplicate column names {dup}")
    body = lines[1:]
    if body and body[-1] == "":
        body.pop()
    elif body:  # no final newline: the writer was cut mid-line (even mid-number)
        log.warning("%s: dropping the unterminated last line %d", p, len(body) + 1)
        body.pop()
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
    return {n: data[:, j].copy() for j, n in enumerate(names)}
