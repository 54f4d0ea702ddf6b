"""Observers attached to the master (:mod:`harness.master`): recording and progress.

The master calls, in this order: ``setup(sim)`` before the FMUs start (validate, open
files: a run that fails at its start still leaves a marked trace), ``bind(n_steps)``
once the instances exist (pre-bind the FMI reads), ``observe(k, t)`` after the exchange
at every ``t_k`` (``k = 0 .. N``), and ``end(stop)`` on the way out, with ``stop`` None
when the run completed, else where and why it stopped (:class:`harness.recording.Stop`).
"""
from __future__ import annotations

import contextlib
import signal
import threading
from typing import TYPE_CHECKING, Any, Callable, Iterator, Protocol, Sequence

from harness.errors import RunInterrupted, StartValueError
from harness.recording import Stop

if TYPE_CHECKING:
    from harness.master import CoSimulation


class Observer(Protocol):
    """What the master calls (see the module docstring)."""

    def setup(self, sim: "CoSimulation") -> None: ...
    def bind(self, n_steps: int) -> None: ...
    def observe(self, k: int, t: float) -> None: ...
    def end(self, stop: Stop | None) -> None: ...


class TraceSink(Protocol):
    """Where a :class:`Recorder` writes rows (see :mod:`harness.recording`)."""

    def begin(self, names: Sequence[str]) -> None: ...
    def write(self, row: Sequence[float | int]) -> None: ...
    def close(self, stop: Stop | None = None) -> None: ...


def split_name(name: str) -> tuple[str, str]:
    """``"plant.theta[3]"`` -> ``("plant", "theta[3]")``; the role prefix is required."""
    role, dot, var = name.partition(".")
    if not dot or role not in ("plant", "controller"):
        raise StartValueError(f"signal {name!r} must start with 'plant.' or 'controller.'")
    return role, var


class Recorder:
    """Reads ``names`` (``role.variable``) at every ``every``-th ``t_k`` (and the last)
    and writes ``[t_k, *values]`` to every sink.

    Attributes:
        rows: rows written so far.
    """

    def __init__(self, names: Sequence[str], sinks: Sequence[TraceSink], every: int = 1) -> None:
        self.names = list(names)
        self.sinks = list(sinks)
        self.every = every
        self.rows = 0
        self._read: Callable[[], list[Any]] = list
        self._n = 0
        self._sim: Any = None

    @property
    def header(self) -> list[str]:
        return ["time"] + self.names

    def setup(self, sim: "CoSimulation") -> None:
        for name in self.names:
            role, var = split_name(name)
            unit = sim.unit(role)
            if unit is None:
                raise StartValueError(f"cannot record {name!r}: this run has no controller")
            unit.variable(var)
        self._sim = sim
        for s in self.sinks:
            s.begin(self.header)

    def bind(self, n_steps: int) -> None:
        self._n, self.rows = n_steps, 0
        per_role: dict[str, list[tuple[int, str]]] = {"plant": [], "controller": []}
        for pos, name in enumerate(self.names):
            role, var = split_name(name)
            per_role[role].append((pos, var))
        readers = [self._sim.unit(role).reader([v for _, v in items])
                   for role, items in per_role.items() if items]
        order = [pos for items in per_role.values() for pos, _ in items]
        inverse = [0] * len(order)
        for i, pos in enumerate(order):
            inverse[pos] = i
        if len(readers) == 1 and order == sorted(order):
            self._read = readers[0]
            return
        if order == sorted(order):
            def read() -> list[Any]:
                return [x for r in readers for x in r()]
        else:
            def read() -> list[Any]:
                vals = [x for r in readers for x in r()]
                return [vals[i] for i in inverse]
        self._read = read

    def observe(self, k: int, t: float) -> None:
        if k % self.every == 0 or k == self._n:
            row = [t] + self._read()
            for s in self.sinks:
                s.write(row)
            self.rows += 1

    def end(self, stop: Stop | None) -> None:
        for s in self.sinks:
            s.close(stop)


class Progress:
    """A tqdm bar, shown only once the run has taken 1.5 s."""

    def __init__(self, label: str, every: int = 200) -> None:
        self.label, self.every = label, every
        self._bar: Any = None

    def setup(self, sim: "CoSimulation") -> None:
        pass

    def bind(self, n_steps: int) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=n_steps, delay=1.5, unit="step", leave=False,
                         dynamic_ncols=True, desc=self.label)

    def observe(self, k: int, t: float) -> None:
        if k % self.every == self.every - 1:
            self._bar.update(self.every)

    def end(self, stop: Stop | None) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class StopOnSignal:
    """Stops the run between two steps once SIGINT or SIGTERM has come (see
    :func:`stop_on_signals`): the FMUs run Python in this interpreter, so an exception
    raised by a signal handler inside an FMU's code would make that FMU fail fatally;
    the handler only notes the signal, and this observer raises :class:`RunInterrupted`
    at ``t_k``, after the row of ``t_k`` is recorded."""

    def __init__(self) -> None:
        self.signal_name = ""

    def setup(self, sim: "CoSimulation") -> None:
        pass

    def bind(self, n_steps: int) -> None:
        pass

    def observe(self, k: int, t: float) -> None:
        if self.signal_name:
            raise RunInterrupted(self.signal_name)

    def end(self, stop: Stop | None) -> None:
        pass


@contextlib.contextmanager
def stop_on_signals() -> Iterator[StopOnSignal]:
    """While the block runs, SIGINT and SIGTERM ask the :class:`StopOnSignal` it yields
    to stop the run; a second signal raises at once. Main thread only (elsewhere the
    observer never fires); the previous handlers come back afterwards."""
    stopper = StopOnSignal()
    if threading.current_thread() is not threading.main_thread():
        yield stopper
        return

    def handler(signum: int, _frame: Any) -> None:
        name = signal.Signals(signum).name
        if stopper.signal_name:          # asked twice: stop now, wherever we are
            raise RunInterrupted(name)
        stopper.signal_name = name

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stopper
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
