"""Fixed-step co-simulation master for the contract's plant/controller pair (fmpy).

The coupling of ``INTERFACE.md`` is resolved *by name* from the two model descriptions,
so any pair of FMI 2.0 co-simulation FMUs that follows the contract runs:

    plant.i_a      -> controller.i_a
    plant.omega_m  -> controller.omega_m
    controller.i_ref -> plant.i_ref

Without a controller (``controller=None``) the plant runs alone and every input comes
from ``inputs`` (e.g. a multi-sine ``i_ref``).

Stepping order (Jacobi, one communication step ``h``), at step ``k`` with
``t_k = t0 + k*h`` computed from the integer ``k`` (never by summing ``h``):

1. read the connected outputs of both FMUs at ``t_k``: ``y_k = plant.(i_a, omega_m)(t_k)``
   and ``u_k = controller.i_ref(t_k)``;
2. set ``plant.i_ref <- u_k``, the external inputs ``plant.<name> <- f(t_k)`` (e.g.
   ``tau_ext``, held over the step), and ``controller.(i_a, omega_m) <- y_k``;
3. read the recorded variables of both FMUs and write the row of ``t_k`` (so a recorded
   input shows the value applied over ``[t_k, t_{k+1}]``);
4. ``plant.doStep(t_k, h)``, then ``controller.doStep(t_k, h)``; both start from ``t_k``.

The controller's output after its step from ``t_k`` is the command computed from
``y_k``; the master reads it at ``t_{k+1}`` and the plant applies it over
``[t_{k+1}, t_{k+2}]``: one step of delay, like a real drive (``INTERFACE.md``). At
``k = 0`` the plant runs on the controller's initial ``i_ref`` (normally 0). The last
row is ``t_N`` (``N = duration/h``): ``N + 1`` rows, ``N`` steps.

FMUs are extracted once per file content (sha256) into a cache folder; each
:class:`FmuUnit` keeps one ``FMU2Slave`` instance and reuses it across runs with
``fmi2Reset`` and new start values (after fmi2Discard/fmi2Error it is reset too; after
fmi2Fatal it is abandoned, never called again, and a new instance is made). Before a
PythonFMU FMU is instantiated, a same-named script module of another FMU is dropped
from ``sys.modules`` (PythonFMU FMUs share this interpreter; see
:meth:`FmuUnit._evict_foreign_script`). Start values are set by variable name (Real, Integer, Boolean), an unknown
name raises :class:`StartValueError` listing near names. The FMUs' log messages go to
Python logging (``harness.fmu.plant`` / ``harness.fmu.controller``) and are kept, so
that a failing call raises :class:`CoSimulationError` naming the FMU, the step, the
time and the FMU's last message; everything recorded before the failing step stays in
the sinks (they are closed on the way out).
"""
from __future__ import annotations

import collections
import difflib
import hashlib
import logging
import math
import os
import shutil
import tempfile
import time as _time
import weakref
from ctypes import byref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Protocol, Sequence

from harness.errors import CoSimulationError, FmuLoadError, HarnessError, StartValueError

log = logging.getLogger(__name__)

#: plant output -> controller input (the measurements).
MEASUREMENTS: tuple[tuple[str, str], ...] = (("i_a", "i_a"), ("omega_m", "omega_m"))
#: controller output -> plant input (the command).
COMMAND: tuple[str, str] = ("i_ref", "i_ref")

#: live instances by FMI instance name. PythonFMU 0.7 FMUs loaded in one process send
#: every log message to the logger callback of the instance created last (whatever
#: FMU it belongs to), with the right ``instanceName``: messages are routed by that.
_LIVE: "weakref.WeakValueDictionary[str, FmuUnit]" = weakref.WeakValueDictionary()
#: every logger callback ever handed to an FMU, kept alive for the process: a PythonFMU
#: binary may still call the one it saw last after its own unit is gone.
_KEEPALIVE: list[Any] = []

_STATUS_LEVEL = {0: logging.DEBUG, 1: logging.WARNING, 2: logging.WARNING,
                 3: logging.ERROR, 4: logging.CRITICAL, 5: logging.INFO}


def default_cache_dir() -> Path:
    """Where FMUs are extracted: ``$FLEXDRIVE_CACHE`` or ``~/.cache/flexdrive/fmus``."""
    env = os.environ.get("FLEXDRIVE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "flexdrive" / "fmus"


def extract_cached(fmu: str | Path, cache_dir: str | Path | None = None) -> Path:
    """Extract ``fmu`` once into ``cache_dir/<stem>-<sha256[:16]>`` and return the folder.

    The key is the file's content, so a rebuilt FMU is extracted again and an unchanged
    one never is. Extraction goes to a temporary folder renamed into place (a crash
    leaves no half-extracted cache entry)."""
    import fmpy

    path = Path(fmu)
    if not path.is_file():
        raise FmuLoadError(f"FMU {path} does not exist")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    target = root / f"{path.stem}-{digest}"
    if (target / "modelDescription.xml").is_file():
        return target
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.stem}-", dir=root))
    try:
        fmpy.extract(str(path), unzipdir=str(tmp))
        try:
            tmp.rename(target)
        except OSError:  # another process won the race: use its copy
            shutil.rmtree(tmp, ignore_errors=True)
    except Exception as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise FmuLoadError(f"cannot extract {path}: {err}") from err
    log.info("extracted %s into %s", path, target)
    return target


@dataclass(frozen=True)
class FmuMessage:
    """One log message an FMU sent through its logger callback."""

    role: str
    status: int
    category: str
    text: str


class FmuUnit:
    """One FMI 2.0 co-simulation FMU: extracted once, one instance reused across runs.

    Args:
        fmu: path of the ``.fmu`` file.
        role: ``"plant"`` or ``"controller"`` (prefix of recorded names, logger name).
        cache_dir: extraction cache (default :func:`default_cache_dir`).
        trace_calls: log every FMI call (fmpy's ``fmiCallLogger``) at DEBUG level to
            ``harness.fmi_calls.<role>`` (slow; for debugging).
    """

    def __init__(self, fmu: str | Path, role: str, cache_dir: str | Path | None = None,
                 trace_calls: bool = False) -> None:
        from fmpy import read_model_description

        self.path = Path(fmu)
        self.role = role
        self.unzipdir = extract_cached(self.path, cache_dir)
        try:
            self.md = read_model_description(str(self.unzipdir), validate=False)
        except Exception as err:
            raise FmuLoadError(f"cannot read the model description of {self.path}: {err}") from err
        if self.md.fmiVersion != "2.0" or self.md.coSimulation is None:
            raise FmuLoadError(f"{self.path} is not an FMI 2.0 co-simulation FMU")
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.messages: collections.deque[FmuMessage] = collections.deque(maxlen=1000)
        self._log = logging.getLogger(f"harness.fmu.{role}")
        self._call_log = logging.getLogger(f"harness.fmi_calls.{role}") if trace_calls else None
        self._fmu: Any = None
        self._callbacks: Any = None
        self._initialised = False
        self._failed = 0  # FMI status of a failed call since the last start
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
            near = difflib.get_close_matches(name, pool, n=6, cutoff=0.4)
            hint = f"near names: {', '.join(near)}" if near else f"{what}s: {', '.join(pool[:20])}"
            raise StartValueError(f"{self.role} FMU {self.md.modelName!r} has no {what} "
                                  f"{name!r} ({hint})")
        return v

    def settable(self) -> list[str]:
        """Names a start value may be given to: parameters and inputs (not constants)."""
        return [v.name for v in self.md.modelVariables
                if v.causality in ("parameter", "input") and v.variability != "constant"
                and v.type in ("Real", "Integer", "Boolean", "Enumeration")]

    # -- lifetime --------------------------------------------------------------------
    def _logger(self, _env: Any, inst: bytes | None, status: int, category: bytes | None,
                message: bytes | None) -> None:
        try:
            unit = _LIVE.get((inst or b"").decode("utf-8", "replace"), self)
            text = (message or b"").decode("utf-8", "replace")
            msg = FmuMessage(unit.role, int(status),
                             (category or b"").decode("utf-8", "replace"), text)
            unit.messages.append(msg)
            unit._log.log(_STATUS_LEVEL.get(msg.status, logging.ERROR), "%s", text)
        except Exception:  # never let an exception cross the C callback
            log.exception("FMU log callback failed")

    def _instantiate(self) -> None:
        from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                               fmi2CallbackLoggerTYPE, free)

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(self._logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:
            from fmpy.logging import addLoggerProxy  # formats the variadic message in C
            addLoggerProxy(byref(cb))
        except Exception:  # pragma: no cover - platform without fmpy's proxy library
            pass
        self._evict_foreign_script()
        name, i = self.role, 1
        while _LIVE.get(name) not in (None, self):
            i += 1
            name = f"{self.role}{i}"
        self.instance_name = name
        kwargs: dict[str, Any] = {}
        if self._call_log is not None:
            kwargs["fmiCallLogger"] = lambda m: self._call_log.debug("%s", m)
        try:
            fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=str(self.unzipdir),
                            modelIdentifier=self.md.coSimulation.modelIdentifier,
                            instanceName=name, **kwargs)
            _LIVE[name] = self
            try:
                fmu.instantiate(callbacks=cb, loggingOn=True)
            finally:
                self._restore_path()
        except Exception as err:
            raise FmuLoadError(f"cannot instantiate the {self.role} FMU {self.path}: {err}"
                               f"{self._said()}") from err
        self._fmu, self._callbacks = fmu, cb
        _KEEPALIVE.append(cb)

    def _evict_foreign_script(self) -> None:
        """Make a PythonFMU FMU import its *own* script.

        A PythonFMU FMU runs in this interpreter and imports its script by module name
        (``resources/slavemodule.txt``); build options such as ``n_loads`` are baked
        into that script. If another FMU with the same module name (the same model
        built for another ``n``, or an older build) was loaded before, ``sys.modules``
        already holds its script and this FMU would instantiate the wrong class. The
        stale entry is dropped (instances made from it keep their class) and this
        FMU's resources folder is put first on ``sys.path`` while it is instantiated."""
        import sys

        res = (self.unzipdir / "resources").resolve()
        marker = res / "slavemodule.txt"
        if not marker.is_file():
            return  # not a PythonFMU FMU
        module = marker.read_text(encoding="utf-8").strip()
        loaded = sys.modules.get(module)
        where = getattr(loaded, "__file__", None) if loaded is not None else None
        if loaded is not None and (where is None or not Path(where).resolve().is_relative_to(res)):
            log.info("%s: dropping the foreign module %s (%s) from sys.modules", self.role,
                     module, where)
            del sys.modules[module]
        sys.path.insert(0, str(res))

    def _restore_path(self) -> None:
        """Undo :meth:`_evict_foreign_script`'s ``sys.path`` entry (PythonFMU keeps its own)."""
        import sys

        res = str((self.unzipdir / "resources").resolve())
        if sys.path and sys.path[0] == res:
            del sys.path[0]

    def _said(self) -> str:
        m = self.last_message()
        return f" (the FMU said: {m})" if m else ""

    def free(self) -> None:
        """Terminate and free the instance (the next :meth:`start` instantiates again).

        After fmi2Fatal no FMI function may be called (FMI 2.0, 2.1.3): the instance is
        abandoned, not freed (freeing a fatally failed PythonFMU instance can crash the
        host). After fmi2Error/Discard it is freed without fmi2Terminate."""
        if self._fmu is None:
            return
        fmu, self._fmu = self._fmu, None
        if _LIVE.get(self.instance_name) is self:
            del _LIVE[self.instance_name]
        failed, self._failed = self._failed, 0
        initialised, self._initialised = self._initialised, False
        if failed >= 4:
            _KEEPALIVE.append(fmu)
            log.info("%s: abandoning the instance after fmi2Fatal", self.role)
            return
        try:
            if initialised and not failed:
                fmu.terminate()
        except Exception as err:  # a failed instance may refuse to terminate
            log.debug("%s: terminate failed: %s", self.role, err)
        try:
            fmu.freeInstance()
        except Exception as err:
            log.debug("%s: freeInstance failed: %s", self.role, err)

    def start(self, start_values: Mapping[str, float | int | bool] | None,
              start_time: float, stop_time: float) -> None:
        """Bring the instance to the start of a run: instantiate it (first run, or
        after a failure) or ``fmi2Reset`` it, set the start values by name, then
        set up the experiment and initialise."""
        from fmpy.fmi1 import FMICallException

        values = dict(start_values or {})
        settable = self.settable()
        for name in values:
            self.variable(name, "parameter or input", settable)
        if self._fmu is not None and self._failed >= 4:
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
            self._failed = err.status
            raise CoSimulationError(self.role, err.function, err.status, None, None,
                                    self.last_message()) from err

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

    def last_message(self) -> str:
        """What the FMU said about its failure, on one line: its last (up to 3) messages
        of discard status or worse since the run started, joined by `` | ``; else its
        last warning; else its last message; "" if it said nothing."""
        bad = [m.text for m in self.messages if m.status >= 2][-3:]
        if not bad:
            warn = [m.text for m in self.messages if m.status == 1]
            bad = warn[-1:] or [m.text for m in self.messages][-1:]
        return " | ".join(" ".join(t.split()) for t in bad)

    def mark_failed(self, status: int) -> None:
        """After a call returned ``status`` (2 discard, 3 error, 4 fatal): the next
        :meth:`start` resets the instance, or after fatal replaces it."""
        self._failed = max(self._failed, int(status))

    # -- fast access for the stepping loop ----------------------------------------------
    def reader(self, names: Sequence[str]) -> Callable[[], list[float | int]]:
        """A function returning the current values of ``names`` (one FMI call per type)."""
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
            buf = (ctype * n)()
            calls.append((func, vr, n, buf, [p for p, _ in items], conv))
        comp = fmu.component
        size = len(names)
        if len(calls) == 1 and calls[0][5] is float:
            func, vr, n, buf, _, _ = calls[0]

            def read_reals() -> list[float]:
                func(comp, vr, n, buf)
                return buf[:]
            return read_reals

        def read() -> list[float | int]:
            out: list[Any] = [0.0] * size
            for func, vr, n, buf, pos, conv in calls:
                func(comp, vr, n, buf)
                for p, x in zip(pos, buf):
                    out[p] = conv(x)
            return out
        return read

    def real_writer(self, names: Sequence[str]) -> Callable[[Sequence[float]], None]:
        """A function setting the Real variables ``names`` from a sequence of floats."""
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
            func(comp, vr, n, buf)
        return write

    def stepper(self) -> Callable[[float, float], None]:
        """``step(t, h)``: ``fmi2DoStep`` from ``t`` over ``h`` (raises FMICallException)."""
        func, comp = self._fmu.fmi2DoStep, self._fmu.component

        def step(t: float, h: float) -> None:
            func(comp, t, h, 1)
        return step


class TraceSink(Protocol):
    """Where the master writes rows (see :mod:`harness.recording`)."""

    def begin(self, names: Sequence[str]) -> None: ...
    def write(self, row: Sequence[float | int]) -> None: ...
    def close(self) -> None: ...


@dataclass
class RunResult:
    """What a run did.

    Attributes:
        names: recorded column names (``time`` first).
        n_steps: planned steps ``N``; ``steps_done``: steps taken (``N`` when complete).
        rows: rows written (``steps_done + 1`` when complete).
        wall_time: seconds of wall-clock time for the stepping loop.
    """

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


def split_name(name: str) -> tuple[str, str]:
    """``"plant.theta[3]"`` -> ``("plant", "theta[3]")``; the role prefix is required."""
    role, dot, var = name.partition(".")
    if not dot or role not in ("plant", "controller"):
        raise StartValueError(f"signal {name!r} must start with 'plant.' or 'controller.'")
    return role, var


class CoSimulation:
    """The closed loop (or the plant alone) on a fixed communication step.

    Args:
        plant: the plant ``.fmu`` (or an :class:`FmuUnit` to share its instance).
        controller: the controller ``.fmu``, an :class:`FmuUnit`, or None (plant alone).
        cache_dir: FMU extraction cache.
        trace_calls: log every FMI call at DEBUG level.

    Use as a context manager (or call :meth:`close`) to free the instances.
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

    def _check_contract(self) -> None:
        p, c = self.plant, self.controller
        assert c is not None
        missing = []
        for src, dst in MEASUREMENTS:
            if p.variables.get(src) is None or p.variables[src].causality != "output":
                missing.append(f"plant output {src}")
            if c.variables.get(dst) is None or c.variables[dst].causality != "input":
                missing.append(f"controller input {dst}")
        if c.variables.get(COMMAND[0]) is None or c.variables[COMMAND[0]].causality != "output":
            missing.append(f"controller output {COMMAND[0]}")
        if p.variables.get(COMMAND[1]) is None or p.variables[COMMAND[1]].causality != "input":
            missing.append(f"plant input {COMMAND[1]}")
        for role, u, name in [("plant", p, s) for s, _ in MEASUREMENTS] + [
                ("controller", c, d) for _, d in MEASUREMENTS] + [
                ("controller", c, COMMAND[0]), ("plant", p, COMMAND[1])]:
            v = u.variables.get(name)
            if v is not None and v.type != "Real":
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
            inputs: Mapping[str, Callable[[float], float]] | None = None,
            record: Sequence[str] | None = None,
            sinks: Sequence[TraceSink] = (),
            progress: bool = True,
            start_time: float = 0.0,
            record_every: int = 1) -> RunResult:
        """Run ``duration`` seconds on steps of ``step`` and write rows to ``sinks``.

        Args:
            duration: simulated time (s); must be an integer number of steps.
            step: communication step ``h`` (s), 1e-3 by default.
            plant_start, controller_start: start values by variable name.
            inputs: plant input name (``tau_ext``, or ``i_ref`` without controller) ->
                function of ``t_k`` giving the value held over ``[t_k, t_{k+1}]``.
            record: signals ``role.name`` to record (default :meth:`default_signals`).
            sinks: receive ``begin(["time", *record])`` then one row per ``t_k``.
            progress: show a tqdm bar if the run takes more than about 1.5 s.
            start_time: ``t0``.
            record_every: write a row every this many steps (and at the last step):
                decimated traces for long runs and compact reference files.

        Raises:
            CoSimulationError: an FMU failed (the sinks hold every row before it).
            StartValueError, HarnessError: bad names or arguments.
        """
        from fmpy.fmi1 import FMICallException

        if not (step > 0 and math.isfinite(step)):
            raise HarnessError(f"the step must be finite and > 0, got {step!r}")
        n_steps = round(duration / step)
        if n_steps < 1 or abs(n_steps * step - duration) > 1e-9 * max(1.0, abs(duration)):
            raise HarnessError(f"duration {duration!r} s is not a positive whole number of "
                               f"steps of {step!r} s")
        if int(record_every) != record_every or record_every < 1:
            raise HarnessError(f"record_every must be a whole number >= 1, got {record_every!r}")
        record_every = int(record_every)
        names = list(record) if record is not None else self.default_signals()
        per_role: dict[str, list[tuple[int, str]]] = {"plant": [], "controller": []}
        for pos, name in enumerate(names):
            role, var = split_name(name)
            if role == "controller" and self.controller is None:
                raise StartValueError(f"cannot record {name!r}: this run has no controller")
            per_role[role].append((pos, var))
        ext = dict(inputs or {})
        ext = {k.removeprefix("plant."): f for k, f in ext.items()}
        plant_inputs = self.plant.names("input")
        for name in ext:
            self.plant.variable(name, "input", plant_inputs)
            if self.controller is not None and name == COMMAND[1]:
                raise HarnessError(f"plant.{name} is driven by the controller; give it no "
                                   "external input in a closed-loop run")
        if self.controller is None and controller_start:
            raise StartValueError("controller start values given, but this run has no controller")
        header = ["time"] + names
        for s in sinks:          # begun first: a failed start leaves a header-only file
            s.begin(header)
        try:
            stop = start_time + n_steps * step
            for u, sv in ((self.plant, plant_start), (self.controller, controller_start)):
                if u is not None:
                    u.start(sv, start_time, stop)

            # Pre-bound FMI calls (the loop below is the hot path).
            p_step = self.plant.stepper()
            ext_names = list(ext)
            ext_funcs = [ext[n] for n in ext_names]
            if self.controller is not None:
                c_step = self.controller.stepper()
                read_y = self.plant.reader([s for s, _ in MEASUREMENTS])
                read_u = self.controller.reader([COMMAND[0]])
                set_p = self.plant.real_writer([COMMAND[1]] + ext_names)
                set_c = self.controller.real_writer([d for _, d in MEASUREMENTS])
            else:
                set_p = self.plant.real_writer(ext_names) if ext_names else None
            rec_p = self.plant.reader([v for _, v in per_role["plant"]]) if per_role["plant"] else None
            rec_c = (self.controller.reader([v for _, v in per_role["controller"]])
                     if per_role["controller"] else None)
            # Row layout: time, then the recorded names in the order asked.
            order = [pos for pos, _ in per_role["plant"]] + [pos for pos, _ in per_role["controller"]]
            identity = order == list(range(len(names)))
            inverse = [0] * len(names)
            for i, pos in enumerate(order):
                inverse[pos] = i
        except BaseException:
            for s in sinks:
                s.close()
            raise
        bar = None
        role, k, t, rows = "plant", 0, start_time, 0
        wall0 = _time.perf_counter()
        try:
            if progress:  # shown only once the run has taken 1.5 s
                from tqdm import tqdm
                bar = tqdm(total=n_steps, delay=1.5, unit="step", leave=False, dynamic_ncols=True,
                           desc=f"{self.plant.md.modelName}" + (
                               f"+{self.controller.md.modelName}" if self.controller else ""))
            for k in range(n_steps + 1):
                t = start_time + k * step
                # 1-2: exchange at t_k (Jacobi: both read before either steps)
                role = "plant"
                if self.controller is not None:
                    y = read_y()
                    role = "controller"
                    u = read_u()
                    role = "plant"
                    set_p(u + [f(t) for f in ext_funcs])
                    role = "controller"
                    set_c(y)
                elif set_p is not None:
                    set_p([f(t) for f in ext_funcs])
                # 3: record the row of t_k (every record_every-th step, and the last)
                if k % record_every == 0 or k == n_steps:
                    role = "plant"
                    vals = rec_p() if rec_p is not None else []
                    if rec_c is not None:
                        role = "controller"
                        vals = vals + rec_c()
                    if not identity:
                        vals = [vals[i] for i in inverse]
                    row = [t] + vals
                    for s in sinks:
                        s.write(row)
                    rows += 1
                if k == n_steps:
                    break
                # 4: both step from t_k
                role = "plant"
                p_step(t, step)
                if self.controller is not None:
                    role = "controller"
                    c_step(t, step)
                if bar is not None and k % 200 == 199:
                    bar.update(200)
        except FMICallException as err:
            unit = self.plant if role == "plant" else self.controller
            assert unit is not None
            unit.mark_failed(err.status)
            raise CoSimulationError(role, err.function, err.status, k, t,
                                    unit.last_message()) from err
        finally:
            wall = _time.perf_counter() - wall0
            if bar is not None:
                bar.close()
            for s in sinks:
                s.close()
        log.info("ran %d steps of %g s in %.3f s (%.1f us/step)", n_steps, step, wall,
                 1e6 * wall / n_steps)
        warnings = {u.role: sum(1 for m in u.messages if m.status >= 1) for u in self.units}
        return RunResult(header, n_steps, n_steps, rows, wall, step, start_time,
                         {"fmu_warnings": warnings})

    def close(self) -> None:
        """Free both instances."""
        for u in self.units:
            u.free()

    def __enter__(self) -> "CoSimulation":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
