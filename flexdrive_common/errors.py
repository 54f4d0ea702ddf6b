"""The project's one exception hierarchy.

Every error raised by the physics, the estimator or the harness derives from
:class:`FlexDriveError` and carries the context a user needs to act on it.
"""
from __future__ import annotations

from typing import Any


class FlexDriveError(Exception):
    """Base of every error the project raises on purpose."""


class ParameterError(FlexDriveError, ValueError):
    """A parameter is outside its valid range.

    Attributes:
        name: the FMI variable name of the parameter (``J[2]``, ``k`` ...).
        value: the value that was refused.
        reason: what the value must satisfy.
    """

    def __init__(self, name: str, value: Any, reason: str) -> None:
        self.name = name
        self.value = value
        self.reason = reason
        super().__init__(f"invalid parameter {name} = {value!r}: {reason}")

    def __reduce__(self):  # picklable with its context (Dask returns it from workers)
        return (type(self), (self.name, self.value, self.reason))


class IdentificationError(ParameterError):
    """A value the controller identified (not one it was given) is outside physical
    sense: the off-line experiments do not fit the drive.

    Attributes as :class:`ParameterError`, and ``unit``: the value's unit.
    """

    def __init__(self, name: str, value: Any, reason: str, unit: str = "") -> None:
        ParameterError.__init__(self, name, value, reason)
        self.unit = unit
        shown = f"{value:.4g}" if isinstance(value, float) else repr(value)
        self.args = (f"the identified {name} = {shown}{' ' + unit if unit else ''} {reason}",)

    def __str__(self) -> str:
        return self.args[0]

    def __reduce__(self):
        return (type(self), (self.name, self.value, self.reason, self.unit))


class InputError(FlexDriveError, ValueError):
    """An input value cannot be used (not finite, out of range)."""

    def __init__(self, name: str, value: Any, reason: str = "must be finite") -> None:
        self.name = name
        self.value = value
        self.reason = reason
        super().__init__(f"invalid input {name} = {value!r}: {reason}")

    def __reduce__(self):
        return (type(self), (self.name, self.value, self.reason))


def require_positive(name: str, value: float) -> None:
    """Raise :class:`ParameterError` unless ``value`` is finite and > 0."""
    if not (isinstance(value, (int, float)) and value == value and abs(value) != float("inf") and value > 0):
        raise ParameterError(name, value, "must be finite and > 0")


def require_non_negative(name: str, value: float) -> None:
    """Raise :class:`ParameterError` unless ``value`` is finite and >= 0."""
    if not (isinstance(value, (int, float)) and value == value and abs(value) != float("inf") and value >= 0):
        raise ParameterError(name, value, "must be finite and >= 0")


def require_identified(name: str, value: float, unit: str, positive: bool, why: str) -> None:
    """Raise :class:`IdentificationError` unless the identified ``value`` is finite and
    > 0 (``positive``) or >= 0; ``why``: what it means that it is not."""
    finite = isinstance(value, (int, float)) and value == value and abs(value) != float("inf")
    if not (finite and (value > 0 if positive else value >= 0)):
        raise IdentificationError(name, value, ("is not positive" if positive else "is not >= 0")
                                  + f": {why}", unit)


def require_finite_input(name: str, value: float) -> None:
    """Raise :class:`InputError` unless ``value`` is a finite number."""
    if not (value == value and abs(value) != float("inf")):
        raise InputError(name, value)
