"""fmpy's command line (``fmpy.cli.main``, what the ``fmpy`` script runs) in this
process, ending without the interpreter's finalisation, where glibc now and then aborts
a process that ran PythonFMU FMUs after all its work (README, "Known problems").

    python tests/fmpy_cli_child.py simulate dist/FlexibleDrive.fmu --stop-time 20
"""
from __future__ import annotations

import sys

from fmpy.cli import main

from flexdrive_common.pythonfmu_workarounds import exit_skipping_finalisation

if __name__ == "__main__":
    sys.argv[0] = "fmpy"
    try:
        code = main()
    except SystemExit as stop:  # fmpy's argparse and validate exit this way
        code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
    exit_skipping_finalisation(code or 0)
