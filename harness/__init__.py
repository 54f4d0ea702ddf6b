"""The harness: couple the FMUs, run scenarios, record, compare, report (fmpy).

Where things are (read in this order):

- :mod:`harness.fmu` one FMU (instantiate, set, get, step, free; the one place where an
  FMI status becomes an exception), :mod:`harness.fmu_files` (extraction cache, model
  descriptions read without loading), PythonFMU's defects in
  :mod:`flexdrive_common.pythonfmu_workarounds`;
- :mod:`harness.master` the stepping algorithm; :mod:`harness.observers` what watches
  it (recording, progress); :mod:`harness.recording` trace files (complete, or partial
  and marked); :mod:`harness.comparison` tolerance tubes;
- :mod:`harness.scenarios` the scenario files (:mod:`harness.scenario_fields` their
  fields, tolerance profiles), :mod:`harness.scenario_check` checked against the FMUs,
  :mod:`harness.runner` one run, :mod:`harness.sweep` a scenario's sweep points and the
  robustness maps on Dask (:mod:`harness.sweep_space` the points,
  :mod:`harness.sweep_table` the results file, :mod:`harness.sweep_report` summary and
  map);
- :mod:`harness.kinds` one module per kind of experiment (metrics, report rows, figure),
  :mod:`harness.report`, :mod:`harness.plots`, :mod:`harness.metrics`;
- :mod:`harness.workflows` what the commands do, :mod:`harness.cli` and
  :mod:`harness.commands` the command line; :mod:`harness.naming` every file name.
"""
import logging

# A library logs, the application decides what to show: without this handler a Dask
# worker's FMU messages would go to stderr through logging's last resort.
logging.getLogger("harness").addHandler(logging.NullHandler())
