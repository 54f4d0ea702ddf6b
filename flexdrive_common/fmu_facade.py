"""FMI glue shared by the two FMUs' ``Fmi2Slave`` facades (the only module here that
imports pythonfmu; PythonFMU's defects are worked around in
:mod:`flexdrive_common.pythonfmu_workarounds`).

It registers variables with their unit and description (PythonFMU's XML has no
units: the build adds ``<UnitDefinitions>`` from :attr:`FacadeBase.units`), turns the
project's errors into an FMI error status with a log message that names the variable
and the value, and keeps the FMU state a plain JSON-able dict.
"""
from __future__ import annotations

from typing import Any, Callable, Optional

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from flexdrive_common.errors import FlexDriveError
from flexdrive_common.pythonfmu_workarounds import survive_fatal

#: SI units of the contract, as FMI ``<BaseUnit>`` exponents.
UNIT_DEFINITIONS: dict[str, dict[str, int]] = {
    "s": {"s": 1},
    "Hz": {"s": -1},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "A": {"A": 1},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "kg.m2": {"kg": 1, "m": 2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
    "N.m/A": {"kg": 1, "m": 2, "s": -2, "A": -1},
    "A/rad": {"A": 1, "rad": -1},
    "A/(rad.s)": {"A": 1, "rad": -1, "s": -1},
    "A.s/rad": {"A": 1, "s": 1, "rad": -1},
}


class FacadeBase(Fmi2Slave):
    """Common part of the FMUs' facades."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        #: variable name -> unit, read by the build to write ``<UnitDefinitions>``.
        self.units: dict[str, str] = {}
        # value reference -> getter / setter of every Real, for get_real / set_real
        self._real_get: dict[int, Callable[[], float]] = {}
        self._real_set: dict[int, Callable[[float], None]] = {}

    def add_real(self, name: str, causality: Fmi2Causality, description: str,
                 unit: Optional[str], getter: Callable[[], float],
                 setter: Optional[Callable[[float], None]] = None) -> None:
        """Register a Real; parameters are ``fixed``, inputs and outputs continuous."""
        variability = (Fmi2Variability.fixed if causality == Fmi2Causality.parameter
                       else Fmi2Variability.continuous)
        initial = Fmi2Initial.exact if causality == Fmi2Causality.output else None
        var = Real(name, causality=causality, variability=variability,
                   description=description, initial=initial, getter=getter, setter=setter)
        self.register_variable(var)
        self._real_get[var.value_reference] = getter
        if setter is not None:
            self._real_set[var.value_reference] = setter
        if unit is not None:
            if unit not in UNIT_DEFINITIONS:
                raise KeyError(f"unit {unit!r} of {name} has no definition")
            self.units[name] = unit

    def add_integer(self, name: str, causality: Fmi2Causality, description: str,
                    getter: Callable[[], int],
                    setter: Optional[Callable[[int], None]] = None) -> None:
        """Register an Integer (parameters ``fixed``, outputs ``discrete``)."""
        variability = (Fmi2Variability.fixed if causality == Fmi2Causality.parameter
                       else Fmi2Variability.discrete)
        initial = Fmi2Initial.exact if causality == Fmi2Causality.output else None
        self.register_variable(Integer(name, causality=causality, variability=variability,
                                       description=description, initial=initial,
                                       getter=getter, setter=setter))

    # fmi2GetReal/fmi2SetReal come here every step (the coupling): PythonFMU's versions
    # look each variable up and check its type per value; these look the Reals'
    # functions up directly, and leave anything else (an error) to PythonFMU's.
    def get_real(self, vrs: list[int]) -> list[float]:
        try:
            return [float(self._real_get[vr]()) for vr in vrs]
        except KeyError:
            return super().get_real(vrs)

    def set_real(self, vrs: list[int], values: list[float]) -> None:
        try:
            for vr, value in zip(vrs, values):
                self._real_set[vr](value)
        except KeyError:
            super().set_real(vrs, values)

    def fail(self, err: FlexDriveError, where: str) -> None:
        """Log ``err`` with error status and raise it.

        PythonFMU 0.7 turns any exception into fmi2Fatal: used where the instance
        cannot go on (an invalid parameter at initialisation).
        """
        survive_fatal(self)
        self.log(f"{self.instance_name}: {where}: {err}", Fmi2Status.error)
        raise err

    def refuse(self, err: FlexDriveError, where: str) -> bool:
        """Log ``err`` with error status and return False, i.e. fmi2Discard from
        ``fmi2DoStep``: the step is not taken and the state stays as it was."""
        self.log(f"{self.instance_name}: {where}: {err}", Fmi2Status.error)
        return False
