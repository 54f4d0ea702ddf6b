"""The co-simulation's public names in one import (kept for the code that uses them).

The roles live apart: :mod:`harness.fmu` (one FMU: instantiate, set, get, step, free;
where an FMI status becomes an exception), :mod:`harness.master` (the stepping
algorithm), :mod:`harness.observers` (recording, progress) and
:mod:`flexdrive_common.pythonfmu_workarounds` (PythonFMU's defects, each explained).
"""
from harness.fmu import FmuMessage, FmuUnit, default_cache_dir, extract_cached
from harness.master import COMMAND, MEASUREMENTS, CoSimulation, RunResult, split_name
from harness.observers import TraceSink

__all__ = ["COMMAND", "MEASUREMENTS", "CoSimulation", "FmuMessage", "FmuUnit", "RunResult",
           "TraceSink", "default_cache_dir", "extract_cached", "split_name"]
