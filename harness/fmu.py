"""One FMI 2.0 co-simulation FMU on fmpy: extracted once, one instance reused across runs.

:class:`FmuUnit` instantiates, sets, gets, steps and frees. It is the one place where an
FMI status becomes an exception: every call that fails raises :class:`CoSimulationError`
naming the unit's role, its file, the FMI function and the FMU's last log message (the
master adds the step and the time). The PythonFMU work-arounds it relies on are in
:mod:`flexdrive_common.pythonfmu_workarounds`.

FMUs are extracted once per file content (:mod:`harness.fmu_files`). After
fmi2Discard/fmi2Error an instance is reset on the next start; after fmi2Fatal it is
abandoned (never called again) and a new one is made. Start values are set by variable
name (Real, Integer, Boolean); an unknown name raises :class:`StartValueError` listing
near names. The FMU's log messages go to Python logging (``harness.fmu.<role>``) and are
kept (:attr:`FmuUnit.messages`).
"""
from __future__ import annotations

import collections
import logging
from ctypes import byref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from flexdrive_common import pythonfmu_workarounds as pfw
from harness.errors import CoSimulationError, FmuLoadError, HarnessError, StartValueError
from harness.fmu_files import (default_cache_dir, extract_cached, model_description, near_names,
                               settable_names)

log = logging.getLogger(__name__)

_STATUS_LEVEL = {0: logging.DEBUG, 1: logging.WARNING, 2: logging.WARNING,
                 3: logging.ERROR, 4: logging.CRITICAL, 5: logging.INFO}
FATAL = 4


@dataclass(frozen=True)
class FmuMessage:
    """One log message an FMU sent through its logger callback."""

    role: str
    status: int
    category: str
    text: str


class FmuUnit:
    """One FMU and its instance.

    Args:
        fmu: path of the ``.fmu`` file.
        role: ``"plant"`` or ``"controller"`` (prefix of recorded names, logger name).
        cache_dir: extraction cache (default :func:`default_cache_dir`).
        trace_calls: log every FMI call (fmpy's ``fmiCallLogger``) at DEBUG level to
            ``harness.fmi_calls.<role>`` (slow; for debugging).
    """

    def __init__(self, fmu: str | Path, role: str, cache_dir: str | Path | None = None,
                 trace_calls: bool = False) -> None:
        self.path = Path(fmu)
        self.role = role
        self.unzipdir = extract_cached(self.path, cache_dir)
        self.md = model_description(self.unzipdir)
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.messages: collections.deque[FmuMessage] = collections.deque(maxlen=1000)
        self._log = logging.getLogger(f"harness.fmu.{role}")
        self._call_log = logging.getLogger(f"harness.fmi_calls.{role}") if trace_calls else None
        self._fmu: Any = None
        self._initialised = False
        self._failed = 0  # worst FMI status of a failed call since the last start
        self.instance_name = role

    # -- variables -----------------------------------------------------------------
    def names(self, causality: str | None = None) -> list[str]:
        """Variable names in model-description order, optionally of one causality."""
        return [v.name for v in self.md.modelVariables
                if causality is None or v.causality == causality]

    def variable(self, name: str, what: str = "variable", choices: Iterable[str] | None = None) -> Any:
        """The model variable ``name``; an unknown name raises :class:`StartValueError`
        listing near names (from ``choices``, default all names)."""
        v = self.variables.get(name)
        pool = list(choices) if choices is not None else list(self.variables)
        if v is None or v.name not in pool:
            raise StartValueError(f"{self.role} FMU {self.md.modelName!r} has no {what} "
                                  f"{name!r} ({near_names(name, pool, what)})")
        return v

    def settable(self) -> list[str]:
        """Names a start value may be given to: parameters and inputs (not constants)."""
        return settable_names(self.md)

    # -- the one place a status becomes an exception ---------------------------------
    def failure(self, err: Any) -> CoSimulationError:
        """The exception for fmpy's ``FMICallException`` ``err`` of this unit's instance;
        the next :meth:`start` resets the instance, or after fmi2Fatal replaces it."""
        self._failed = max(self._failed, int(err.status))
        return CoSimulationError(self.role, err.function, int(err.status), None, None,
                                 self.last_message(), str(self.path))

    def last_message(self) -> str:
        """What the FMU said about its failure, on one line: its last (up to 3) messages
        of discard status or worse since the run started, joined by `` | ``; else its
        last warning; else its last message; "" if it said nothing."""
        bad = [m.text for m in self.messages if m.status >= 2][-3:]
        if not bad:
            warn = [m.text for m in self.messages if m.status == 1]
            bad = warn[-1:] or [m.text for m in self.messages][-1:]
        return " | ".join(" ".join(t.split()) for t in bad)

    # -- lifetime --------------------------------------------------------------------
    def _logger(self, _env: Any, inst: bytes | None, status: int, category: bytes | None,
                message: bytes | None) -> None:
        try:
            unit = pfw.ROUTER.owner((inst or b"").decode("utf-8", "replace"), self)
            text = (message or b"").decode("utf-8", "replace")
            msg = FmuMessage(unit.role, int(status),
                             (category or b"").decode("utf-8", "replace"), text)
            unit.messages.append(msg)
            unit._log.log(_STATUS_LEVEL.get(msg.status, logging.ERROR), "%s", text)
        except Exception:  # never let an exception cross the C callback
            log.exception("FMU log callback failed")

    def _callbacks(self) -> Any:
        from fmpy.fmi2 import (calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(self._logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:
            from fmpy.logging import addLoggerProxy  # formats the variadic message in C
            addLoggerProxy(byref(cb))
        except Exception:  # pragma: no cover - platform without fmpy's proxy library
            pass
        pfw.keep_alive(cb)
        return cb

    def _instantiate(self) -> None:
        from fmpy.fmi2 import FMU2Slave

        cb = self._callbacks()
        name = pfw.ROUTER.unique_name(self.role, self)
        self.instance_name = name
        kwargs: dict[str, Any] = {}
        if self._call_log is not None:
            kwargs["fmiCallLogger"] = lambda m: self._call_log.debug("%s", m)
        try:
            fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=str(self.unzipdir),
                            modelIdentifier=self.md.coSimulation.modelIdentifier,
                            instanceName=name, **kwargs)
            pfw.ROUTER.register(name, self)
            with pfw.own_script_first(self.unzipdir, self.role):
                fmu.instantiate(callbacks=cb, loggingOn=True)
        except Exception as err:
            said = self.last_message()
            raise FmuLoadError(f"cannot instantiate the {self.role} FMU {self.path}: {err}"
                               + (f" (the FMU said: {said})" if said else "")) from err
        self._fmu = fmu

    def free(self) -> None:
        """Terminate and free the instance (the next :meth:`start` instantiates again).

        After fmi2Fatal no FMI function may be called (FMI 2.0, 2.1.3): the instance is
        abandoned, not freed. After fmi2Error/Discard it is freed without fmi2Terminate."""
        if self._fmu is None:
            return
        fmu, self._fmu = self._fmu, None
        pfw.ROUTER.unregister(self.instance_name, self)
        failed, self._failed = self._failed, 0
        initialised, self._initialised = self._initialised, False
        if failed >= FATAL:
            pfw.keep_alive(fmu)
            log.info("%s: abandoning the instance after fmi2Fatal", self.role)
            return
        for call, wanted in ((fmu.terminate, initialised and not failed), (fmu.freeInstance, True)):
            try:
                if wanted:
                    call()
            except Exception as err:  # a failed instance may refuse to terminate
                log.debug("%s: %s failed: %s", self.role, call.__name__, err)

    def start(self, start_values: Mapping[str, float | int | bool] | None,
              start_time: float, stop_time: float) -> None:
        """Bring the instance to the start of a run: instantiate it (first run, or
        after fmi2Fatal) or ``fmi2Reset`` it, set the start values by name, then set
        up the experiment and initialise."""
        from fmpy.fmi1 import FMICallException

        values = dict(start_values or {})
        settable = self.settable()
        for name in values:
            self.variable(name, "parameter or input", settable)
        if self._fmu is not None and self._failed >= FATAL:
            self.free()  # abandoned: a new instance follows
        self.messages.clear()
        try:
            if self._fmu is None:
                self._instantiate()
            else:
                if self._initialised and not self._failed:
                    self._fmu.terminate()
                self._failed = 0
                self._fmu.reset()  # allowed after fmi2Error and fmi2Discard
            self._initialised = False
            for name, value in values.items():
                self.set_value(name, value)
            self._fmu.setupExperiment(startTime=start_time, stopTime=stop_time)
            self._fmu.enterInitializationMode()
            self._fmu.exitInitializationMode()
            self._initialised = True
        except FMICallException as err:
            raise self.failure(err) from err

    def set_value(self, name: str, value: float | int | bool) -> None:
        """Set one variable by name, converting to its FMI type (Integer must be integral)."""
        v = self.variable(name)
        try:
            if v.type == "Real":
                self._fmu.setReal([v.valueReference], [float(value)])
            elif v.type in ("Integer", "Enumeration"):
                if isinstance(value, bool) or float(value) != int(float(value)):
                    raise StartValueError(f"{self.role}.{name} is an Integer: {value!r} is not integral")
                self._fmu.setInteger([v.valueReference], [int(float(value))])
            elif v.type == "Boolean":
                self._fmu.setBoolean([v.valueReference], [bool(value)])
            else:
                raise StartValueError(f"{self.role}.{name} has type {v.type}, which the harness "
                                      "cannot set")
        except (TypeError, ValueError) as err:
            raise StartValueError(f"{self.role}.{name}: cannot use {value!r}: {err}") from err

    # -- pre-bound calls for the stepping loop ---------------------------------------
    def reader(self, names: Sequence[str]) -> Callable[[], list[float | int]]:
        """A function returning the current values of ``names`` (one FMI call per type)."""
        from fmpy.fmi1 import FMICallException
        from fmpy.fmi2 import fmi2Boolean, fmi2Integer, fmi2Real, fmi2ValueReference

        fmu = self._fmu
        groups: dict[str, list[tuple[int, int]]] = {}
        for pos, name in enumerate(names):
            v = self.variable(name)
            kind = "Integer" if v.type == "Enumeration" else v.type
            if kind not in ("Real", "Integer", "Boolean"):
                raise StartValueError(f"{self.role}.{name} has type {v.type}: not recordable")
            groups.setdefault(kind, []).append((pos, v.valueReference))
        calls = []
        for kind, items in groups.items():
            n = len(items)
            vr = (fmi2ValueReference * n)(*[r for _, r in items])
            ctype, func, conv = {"Real": (fmi2Real, fmu.fmi2GetReal, float),
                                 "Integer": (fmi2Integer, fmu.fmi2GetInteger, int),
                                 "Boolean": (fmi2Boolean, fmu.fmi2GetBoolean, lambda b: int(bool(b)))}[kind]
            calls.append((func, vr, n, (ctype * n)(), [p for p, _ in items], conv))
        comp, size = fmu.component, len(names)

        def read() -> list[float | int]:
            out: list[Any] = [0.0] * size
            try:
                for func, vr, n, buf, pos, conv in calls:
                    func(comp, vr, n, buf)
                    for p, x in zip(pos, buf):
                        out[p] = conv(x)
            except FMICallException as err:
                raise self.failure(err) from err
            return out

        if len(calls) == 1 and calls[0][5] is float:
            func, vr, n, buf, _, _ = calls[0]

            def read_reals() -> list[float]:  # the common case, without reordering
                try:
                    func(comp, vr, n, buf)
                except FMICallException as err:
                    raise self.failure(err) from err
                return buf[:]
            return read_reals
        return read

    def real_writer(self, names: Sequence[str]) -> Callable[[Sequence[float]], None]:
        """A function setting the Real variables ``names`` from a sequence of floats."""
        from fmpy.fmi1 import FMICallException
        from fmpy.fmi2 import fmi2Real, fmi2ValueReference

        vs = [self.variable(n) for n in names]
        for v in vs:
            if v.type != "Real":
                raise HarnessError(f"{self.role}.{v.name} is not a Real")
        n = len(vs)
        vr = (fmi2ValueReference * n)(*[v.valueReference for v in vs])
        buf = (fmi2Real * n)()
        func, comp = self._fmu.fmi2SetReal, self._fmu.component

        def write(values: Sequence[float]) -> None:
            buf[:] = values
            try:
                func(comp, vr, n, buf)
            except FMICallException as err:
                raise self.failure(err) from err
        return write

    def stepper(self) -> Callable[[float, float], None]:
        """``step(t, h)``: ``fmi2DoStep`` from ``t`` over ``h``."""
        from fmpy.fmi1 import FMICallException

        func, comp = self._fmu.fmi2DoStep, self._fmu.component

        def step(t: float, h: float) -> None:
            try:
                func(comp, t, h, 1)
            except FMICallException as err:
                raise self.failure(err) from err
        return step
