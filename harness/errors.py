"""Errors the harness raises (all derive from :class:`FlexDriveError`, so the CLI turns
them into exit code 2 with a one-line reason)."""
from __future__ import annotations

from flexdrive_common.errors import FlexDriveError


class HarnessError(FlexDriveError):
    """Base of the harness's errors: a run, a file or a scenario cannot be used."""


class FmuLoadError(HarnessError):
    """An FMU cannot be read, extracted, instantiated or does not follow the contract."""


class StartValueError(HarnessError):
    """A start value names no settable variable of the FMU, or has the wrong type."""


class CoSimulationError(HarnessError):
    """An FMU failed during a run (raised by :mod:`harness.fmu`, the one place that turns
    an FMI status into an exception; the master adds the step with :meth:`at`).

    Attributes:
        role: ``"plant"`` or ``"controller"``.
        function: the FMI function that failed (``fmi2DoStep`` ...).
        status: its FMI status (2 discard, 3 error, 4 fatal).
        step: the step index ``k`` (None: during initialisation).
        time: ``t_k`` (None: during initialisation).
        fmu_message: the FMU's last log message ("" if it logged none).
        fmu: the FMU file ("" if not known).
    """

    def __init__(self, role: str, function: str, status: int, step: int | None,
                 time: float | None, fmu_message: str, fmu: str = "") -> None:
        self.role, self.function, self.status = role, function, status
        self.step, self.time, self.fmu_message, self.fmu = step, time, fmu_message, fmu
        label = {2: "discard", 3: "error", 4: "fatal"}.get(status, str(status))
        where = ("during initialisation" if step is None
                 else f"at step {step} (t = {time!r} s)")
        said = f": the FMU said: {fmu_message}" if fmu_message else " (the FMU logged nothing)"
        super().__init__(f"{role} FMU failed {where}: {function} returned {label}{said}")

    def at(self, step: int, time: float) -> "CoSimulationError":
        """The same failure, located at step ``step`` (time ``time``) of a run."""
        return CoSimulationError(self.role, self.function, self.status, step, time,
                                 self.fmu_message, self.fmu)

    def __reduce__(self):  # picklable with its context (Dask returns it from workers)
        return (type(self), (self.role, self.function, self.status, self.step, self.time,
                             self.fmu_message, self.fmu))


class RunInterrupted(HarnessError):
    """The process was asked to stop (SIGTERM) while a run was going on."""

    def __init__(self, signal_name: str) -> None:
        self.signal_name = signal_name
        super().__init__(f"stopped by {signal_name}")

    def __reduce__(self):
        return (type(self), (self.signal_name,))


class ControllerFault(HarnessError):
    """The run completed, but the controller stopped itself (``fault``, phase 9) or
    never reached the phase the scenario expects: the message says which and why
    (the CLI's exit code 3)."""


def is_fault(text: str) -> bool:
    """Whether an error text (a sweep row's) is a :class:`ControllerFault`'s."""
    return text.startswith(("fault: ", "the controller never entered"))


class RecordingError(HarnessError):
    """A trace file cannot be written or read."""


class ScenarioError(HarnessError):
    """A scenario file is missing or invalid (the message names the file and the key)."""


def describe(err: BaseException) -> str:
    """One line: the error's message and its notes (``add_note``: where a partial trace
    went, which sweep point failed)."""
    text = "interrupted (SIGINT)" if isinstance(err, KeyboardInterrupt) else (
        str(err) or type(err).__name__)
    return "; ".join([text, *getattr(err, "__notes__", [])])
