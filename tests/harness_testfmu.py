"""A small contract-following controller FMU for the harness's tests: a motor PD
position controller built with PythonFMU into a temporary folder (once per session).

It proves the harness runs any pair that follows INTERFACE.md's coupling, not only
ours: inputs ``i_a``, ``omega_m``; output ``i_ref`` (and ``theta_hat_m``, the count
angle); parameters ``kp`` (A/rad), ``kd`` (A s/rad), ``theta_ref`` (rad), and for the
failure tests ``fail_time`` (s, >= 0: ``do_step`` returns fmi2Discard with a log
message from that time on) and ``nan_time`` (s, >= 0: ``i_ref`` is NaN from then on,
which the plant refuses), and ``chatty`` (s, >= 0: a warning in its log at every
step from then on, to see whose messages reach whom).
"""
from __future__ import annotations

import atexit
import functools
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

SCRIPT = '''
import math
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Status


class HarnessTestPD(Fmi2Slave):
    """Motor PD: i_ref = kp (theta_ref - theta_m) - kd omega_m, theta_m = sum omega_m h."""

    description = "harness test controller: motor PD position control"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.i_a = 0.0
        self.omega_m = 0.0
        self.i_ref = 0.0
        self.theta_hat_m = 0.0
        self.kp = 0.5
        self.kd = 0.05
        self.theta_ref = 1.0
        self.fail_time = -1.0
        self.nan_time = -1.0
        self.chatty = -1.0
        for name in ("kp", "kd", "theta_ref", "fail_time", "nan_time", "chatty"):
            self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable))
        for name in ("i_a", "omega_m"):
            self.register_variable(Real(name, causality=Fmi2Causality.input))
        for name in ("i_ref", "theta_hat_m"):
            self.register_variable(Real(name, causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        if self.chatty >= 0 and current_time >= self.chatty - 1e-12:
            self.log(f"HarnessTestPD: step at t = {current_time!r}", Fmi2Status.warning)
        if self.fail_time >= 0 and current_time >= self.fail_time - 1e-12:
            self.log(f"HarnessTestPD: refusing the step at t = {current_time!r} "
                     f"(fail_time = {self.fail_time!r})", Fmi2Status.error)
            return False
        self.theta_hat_m += self.omega_m * step_size
        u = self.kp * (self.theta_ref - self.theta_hat_m) - self.kd * self.omega_m
        if self.nan_time >= 0 and current_time >= self.nan_time - 1e-12:
            u = math.nan
        self.i_ref = u
        return True
'''

_TMP: list[Path] = []


@functools.lru_cache(maxsize=None)
def build_pd_fmu() -> Path:
    """Build ``HarnessTestPD.fmu`` once per process; returns its path.

    The build runs in a subprocess: once a PythonFMU FMU is loaded in this process,
    ``import pythonfmu`` resolves to the copy bundled in that FMU's resources, which
    has no binaries, and an in-process build silently produces an FMU without them."""
    tmp = Path(tempfile.mkdtemp(prefix="harness_testfmu_"))
    _TMP.append(tmp)
    script = tmp / "harness_test_pd.py"   # module name unique across FMUs (sys.modules)
    script.write_text(SCRIPT)
    proc = subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", str(script),
                           "-d", str(tmp)], capture_output=True, text=True, cwd=tmp)
    fmu = tmp / "HarnessTestPD.fmu"
    if proc.returncode != 0 or not fmu.is_file():
        raise RuntimeError(f"building the test FMU failed: {proc.stdout}{proc.stderr}")
    with zipfile.ZipFile(fmu) as zf:
        if not any(n.startswith("binaries/") for n in zf.namelist()):
            raise RuntimeError("the test FMU has no binaries")
    return fmu


@atexit.register
def _cleanup() -> None:
    for p in _TMP:
        shutil.rmtree(p, ignore_errors=True)
