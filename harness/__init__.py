"""The harness: couple the FMUs, run scenarios, record, compare, report (fmpy)."""
import logging

# A library logs, the application decides what to show: without this handler a Dask
# worker's FMU messages would go to stderr through logging's last resort.
logging.getLogger("harness").addHandler(logging.NullHandler())
