"""A test helper shared by the FMU tests: an FMI 2.0 instance in initialisation mode
with name lookup (the plant's and the controller's test drivers derive from it)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from fmpy import read_model_description


class FmuInstance:
    """``make_slave(unzipdir, name)`` (the conftest fixture) instantiated, set up at
    t = 0 and put in initialisation mode with ``params`` set by name."""

    def __init__(self, make_slave: Callable[..., Any], unzipdir: Path, name: str,
                 params: dict[str, float | int] | None = None) -> None:
        self.md = read_model_description(str(unzipdir))
        self.vars = {v.name: v for v in self.md.modelVariables}
        self.slave, self.log = make_slave(unzipdir, name)
        self.slave.setupExperiment(startTime=0.0)
        self.slave.enterInitializationMode()
        for var, value in (params or {}).items():
            self.set(var, value)

    def set(self, name: str, value: float | int) -> None:
        """Set a Real or Integer variable by name."""
        v = self.vars[name]
        if v.type == "Integer":
            self.slave.setInteger([v.valueReference], [int(value)])
        else:
            self.slave.setReal([v.valueReference], [float(value)])
