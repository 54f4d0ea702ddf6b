"""Fixed-step co-simulation master for the contract's plant/controller pair.

The coupling of ``INTERFACE.md`` is resolved *by name* from the two model descriptions,
so any pair of FMI 2.0 co-simulation FMUs that follows the contract runs:

    plant.i_a      -> controller.i_a
    plant.omega_m  -> controller.omega_m
    controller.i_ref -> plant.i_ref

Without a controller the plant runs alone and every input comes from ``inputs``.

The algorithm (Jacobi, one communication step ``h``), at step ``k`` with
``t_k = t0 + k*h`` computed from the integer ``k`` (never by summing ``h``):

1. read the connected outputs of both FMUs at ``t_k``: ``y_k = plant.(i_a, omega_m)``
   and ``u_k = controller.i_ref``;
2. set ``plant.i_ref <- u_k``, the external inputs ``plant.<name> <- f(t_k)`` (held over
   the step), and ``controller.(i_a, omega_m) <- y_k``;
3. the observers see ``t_k`` (the recorder writes its row, so a recorded input shows
   the value applied over ``[t_k, t_{k+1}]``);
4. ``plant.doStep(t_k, h)``, then ``controller.doStep(t_k, h)``.

The controller's command computed from ``y_k`` is read at ``t_{k+1}`` and applied over
``[t_{k+1}, t_{k+2}]``: one step of delay, like a real drive. ``N = duration/h`` steps
give ``N + 1`` rows. A failing FMU raises :class:`CoSimulationError` with the step and
the time; the observers are ended with where the run stopped, so the recorded rows are
kept and a trace file is marked partial (:mod:`harness.recording`).
"""
from __future__ import annotations

import logging
import math
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from harness.errors import CoSimulationError, FmuLoadError, HarnessError, StartValueError, describe
from harness.fmu import FmuUnit
from harness.observers import Observer, Progress, Recorder, TraceSink, split_name
from harness.recording import Stop

#: how the controller FMU starts a note in its log (fmu_src/SensorlessPID.py's NOTE)
NOTE = "note: "

log = logging.getLogger(__name__)

#: plant output -> controller input (the measurements).
MEASUREMENTS: tuple[tuple[str, str], ...] = (("i_a", "i_a"), ("omega_m", "omega_m"))
#: controller output -> plant input (the command).
COMMAND: tuple[str, str] = ("i_ref", "i_ref")

Inputs = Mapping[str, Callable[[float], float]]


@dataclass
class RunResult:
    """What a run did: recorded ``names`` (``time`` first), planned ``n_steps``, steps
    taken, ``rows`` written, ``wall_time`` (s) of the stepping loop."""

    names: list[str]
    n_steps: int
    steps_done: int
    rows: int
    wall_time: float
    step: float
    start_time: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def us_per_step(self) -> float:
        """Wall time per communication step (both FMUs and the master), in µs."""
        return 1e6 * self.wall_time / max(self.steps_done, 1)


def steps_of(duration: float, step: float) -> int:
    """``duration / step`` as a whole number of steps, or :class:`HarnessError`."""
    if not (step > 0 and math.isfinite(step)):
        raise HarnessError(f"the step must be finite and > 0, got {step!r}")
    n = round(duration / step)
    if n < 1 or abs(n * step - duration) > 1e-9 * max(1.0, abs(duration)):
        raise HarnessError(f"duration {duration!r} s is not a positive whole number of "
                           f"steps of {step!r} s")
    return n


class CoSimulation:
    """The closed loop (or the plant alone) on a fixed communication step.

    ``plant``/``controller``: ``.fmu`` paths or :class:`FmuUnit` (to share an instance);
    ``controller=None`` runs the plant alone. Use as a context manager (or call
    :meth:`close`) to free the instances.
    """

    def __init__(self, plant: str | Path | FmuUnit, controller: str | Path | FmuUnit | None = None,
                 *, cache_dir: str | Path | None = None, trace_calls: bool = False) -> None:
        def unit(x: Any, role: str) -> FmuUnit:
            return x if isinstance(x, FmuUnit) else FmuUnit(x, role, cache_dir, trace_calls)

        self.plant = unit(plant, "plant")
        self.controller = unit(controller, "controller") if controller is not None else None
        self.units = [u for u in (self.plant, self.controller) if u is not None]
        if self.controller is not None:
            self._check_contract()

    def unit(self, role: str) -> FmuUnit | None:
        """The unit of ``role`` (None: no controller in this run)."""
        return self.plant if role == "plant" else self.controller

    def _check_contract(self) -> None:
        wanted = ([("plant", s, "output") for s, _ in MEASUREMENTS]
                  + [("controller", d, "input") for _, d in MEASUREMENTS]
                  + [("controller", COMMAND[0], "output"), ("plant", COMMAND[1], "input")])
        missing = []
        for role, name, causality in wanted:
            v = self.unit(role).variables.get(name)
            if v is None or v.causality != causality:
                missing.append(f"{role} {causality} {name}")
            elif v.type != "Real":
                missing.append(f"{role}.{name} as a Real (it is {v.type})")
        if missing:
            raise FmuLoadError("the pair does not follow the coupling contract (INTERFACE.md): "
                               f"missing {', '.join(missing)}")

    def default_signals(self) -> list[str]:
        """Every output of both FMUs, prefixed: ``plant.i_a`` ... ``controller.i_ref`` ..."""
        return [f"{u.role}.{n}" for u in self.units for n in u.names("output")
                if u.variables[n].type in ("Real", "Integer", "Boolean", "Enumeration")]

    def run(self, duration: float, step: float = 1e-3, *,
            plant_start: Mapping[str, Any] | None = None,
            controller_start: Mapping[str, Any] | None = None,
            inputs: Inputs | None = None, record: Sequence[str] | None = None,
            sinks: Sequence[TraceSink] = (), progress: bool = True,
            start_time: float = 0.0, record_every: int = 1,
            observers: Sequence[Observer] = ()) -> RunResult:
        """Run ``duration`` s on steps of ``step`` s, recording ``record`` (default
        :meth:`default_signals`) every ``record_every`` steps into ``sinks``; further
        ``observers`` (:mod:`harness.observers`) watch the run too.

        ``inputs``: plant input name (``tau_ext``; ``i_ref`` without a controller) ->
        function of ``t_k``. ``progress``: a tqdm bar for runs longer than 1.5 s.
        Raises :class:`CoSimulationError` (the sinks keep every row before it),
        :class:`StartValueError` or :class:`HarnessError` for bad names or arguments."""
        if int(record_every) != record_every or record_every < 1:
            raise HarnessError(f"record_every must be a whole number >= 1, got {record_every!r}")
        recorder = Recorder(record if record is not None else self.default_signals(), sinks,
                            int(record_every))
        watching: list[Observer] = [recorder, *observers]
        if progress:
            watching.append(Progress("+".join(u.md.modelName for u in self.units)))
        res = self.execute(steps_of(duration, step), step, {"plant": plant_start,
                           "controller": controller_start}, inputs or {}, watching, start_time)
        res.names, res.rows = recorder.header, recorder.rows
        return res

    def execute(self, n_steps: int, step: float, starts: Mapping[str, Mapping[str, Any] | None],
                inputs: Inputs, observers: Sequence[Observer], start_time: float = 0.0) -> RunResult:
        """The stepping algorithm of the module docstring, ``n_steps`` steps, watched by
        ``observers`` (the result's ``names`` and ``rows`` are left to the recorder's
        owner: :meth:`run` fills them)."""
        ext = self._external_inputs(inputs)
        if self.controller is None and starts.get("controller"):
            raise StartValueError("controller start values given, but this run has no controller")
        for u in self.units:
            for name in starts.get(u.role) or {}:
                u.variable(name, "parameter or input", u.settable())
        k: int | None = None
        t: float | None = None
        stop: Stop | None = None
        wall0 = _time.perf_counter()
        try:
            for o in observers:
                o.setup(self)
            for u in self.units:
                u.start(starts.get(u.role), start_time, start_time + n_steps * step)
            exchange = self._exchange(ext)
            steppers = [u.stepper() for u in self.units]
            for o in observers:
                o.bind(n_steps)
            wall0 = _time.perf_counter()
            for k in range(n_steps + 1):
                t = start_time + k * step
                exchange(t)
                for o in observers:
                    o.observe(k, t)
                if k == n_steps:
                    break
                for s in steppers:
                    s(t, step)
        except CoSimulationError as err:
            located = err if k is None else err.at(k, t)
            stop = Stop(k, t, n_steps, describe(located))
            raise located from err
        except BaseException as err:
            stop = Stop(k, t, n_steps, describe(err))
            raise
        finally:
            wall = _time.perf_counter() - wall0
            for o in observers:
                o.end(stop)
        log.info("ran %d steps of %g s in %.3f s (%.1f us/step)", n_steps, step, wall,
                 1e6 * wall / n_steps)
        warnings = {u.role: sum(1 for m in u.messages if m.status >= 1) for u in self.units}
        notes = [m.text.split(NOTE, 1)[1] for u in self.units for m in u.messages
                 if m.status == 0 and NOTE in m.text]
        return RunResult([], n_steps, n_steps, 0, wall, step, start_time,
                         {"fmu_warnings": warnings, "fmu_notes": notes})

    def _external_inputs(self, inputs: Inputs) -> dict[str, Callable[[float], float]]:
        ext = {k.removeprefix("plant."): f for k, f in inputs.items()}
        plant_inputs = self.plant.names("input")
        for name in ext:
            self.plant.variable(name, "input", plant_inputs)
            if self.controller is not None and name == COMMAND[1]:
                raise HarnessError(f"plant.{name} is driven by the controller; give it no "
                                   "external input in a closed-loop run")
        return ext

    def _exchange(self, ext: Mapping[str, Callable[[float], float]]) -> Callable[[float], None]:
        """Steps 1-2 of the algorithm as one pre-bound function of ``t_k``."""
        funcs = list(ext.values())
        if self.controller is None:
            if not funcs:
                return lambda t: None
            set_p = self.plant.real_writer(list(ext))

            def drive(t: float) -> None:
                set_p([f(t) for f in funcs])
            return drive
        read_y = self.plant.reader([s for s, _ in MEASUREMENTS])
        read_u = self.controller.reader([COMMAND[0]])
        set_p = self.plant.real_writer([COMMAND[1]] + list(ext))
        set_c = self.controller.real_writer([d for _, d in MEASUREMENTS])

        def exchange(t: float) -> None:  # Jacobi: both read before either is set
            y = read_y()
            u = read_u()
            set_p(u + [f(t) for f in funcs])
            set_c(y)
        return exchange

    def close(self) -> None:
        """Free both instances."""
        for u in self.units:
            u.free()

    def __enter__(self) -> "CoSimulation":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


__all__ = ["COMMAND", "MEASUREMENTS", "CoSimulation", "RunResult", "split_name", "steps_of"]
