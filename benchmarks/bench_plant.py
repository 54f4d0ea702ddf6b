"""Cost per step of the plant: plain model, plant FMU through FMPy (ideal and realistic
sensors), next to a pass-through PythonFMU FMU (one input copied to one output), which
is the floor every PythonFMU FMU pays per step in FMPy.

Run: ``python benchmarks/bench_plant.py [--steps N] [--repeat R]``.  Prints us/step
(best of R runs) and the ratio to the pass-through FMU.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Callable

# the installed PythonFMU first (an FMU's own bundled copy would shadow it, NOTES.md)
import pythonfmu.builder  # noqa: F401
import fmpy
import numpy as np
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel  # noqa: E402

H = 1e-3
REALISTIC = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4,
                 current_bandwidth=2000.0, seed=1)

PASS_THROUGH = textwrap.dedent('''\
    from pythonfmu import Fmi2Causality, Fmi2Slave, Real


    class BenchPassThrough(Fmi2Slave):
        """One input copied to one output."""

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.u = 0.0
            self.y = 0.0
            self.register_variable(Real("u", causality=Fmi2Causality.input))
            self.register_variable(Real("y", causality=Fmi2Causality.output))

        def do_step(self, current_time, step_size):
            self.y = self.u
            return True
    ''')


def excitation(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Multi-sine current (the motor reverses, friction sticks at times)."""
    t = np.arange(N) * H
    return 0.2 * np.sin(6.0 * t) + 0.05 * np.sin(17.0 * t) + 0.03 * np.sin(95.0 * t), 0 * t


def best_of(repeat: int, run: Callable[[], None]) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return min(times)


def fmu_runner(unzipdir: str, name: str, params: dict, inputs: list[str],
               outputs: list[str], N: int) -> Callable[[], None]:
    """A closure that instantiates, initialises and steps the FMU N times, reading
    ``outputs`` after every step (what a master does)."""
    md = read_model_description(unzipdir)
    var = {v.name: v for v in md.modelVariables}
    u, d = excitation(N)

    def run() -> None:
        s = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        for k, v in params.items():
            (s.setInteger if var[k].type == "Integer" else s.setReal)([var[k].valueReference], [v])
        s.exitInitializationMode()
        vr_in = [var[n].valueReference for n in inputs]
        vr_out = [var[n].valueReference for n in outputs]
        for k in range(N):
            s.setReal(vr_in, [float(u[k]), float(d[k])][:len(vr_in)])
            s.doStep(k * H, H)
            s.getReal(vr_out)
        s.terminate()
        s.freeInstance()

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    N = args.steps

    with tempfile.TemporaryDirectory(prefix="bench_plant_") as tmp:
        tmp = Path(tmp)
        script = tmp / "BenchPassThrough.py"
        script.write_text(PASS_THROUGH)
        from pythonfmu.builder import FmuBuilder

        saved = list(sys.path)
        pt_fmu = FmuBuilder.build_FMU(script, dest=tmp / "out")
        sys.path[:] = saved
        pt_dir = fmpy.extract(str(pt_fmu), unzipdir=str(tmp / "pt"))
        plant_dir = fmpy.extract(str(ROOT / "dist" / "FlexibleDrive.fmu"), unzipdir=str(tmp / "plant"))

        plant_out = ["i_a", "omega_m", "theta_m", "omega_m_true", "theta[1]", "theta[2]",
                     "theta[3]", "tau_ref"]
        rows: list[tuple[str, float]] = []
        u, d = excitation(N)

        def plain(p: DriveParameters) -> Callable[[], None]:
            def run() -> None:
                m = FlexibleDriveModel(p)
                for k in range(N):
                    m.step(float(u[k]), float(d[k]), H)
            return run

        rows.append(("plain model, ideal", best_of(args.repeat, plain(DriveParameters()))))
        rows.append(("plain model, realistic",
                     best_of(args.repeat, plain(DriveParameters(**REALISTIC)))))
        rows.append(("pass-through FMU (fmpy)", best_of(args.repeat, fmu_runner(
            str(pt_dir), "pt", {}, ["u"], ["y"], N))))
        rows.append(("plant FMU (fmpy), ideal", best_of(args.repeat, fmu_runner(
            str(plant_dir), "ideal", {}, ["i_ref", "tau_ext"], plant_out, N))))
        rows.append(("plant FMU (fmpy), realistic", best_of(args.repeat, fmu_runner(
            str(plant_dir), "real", REALISTIC, ["i_ref", "tau_ext"], plant_out, N))))

    base = dict(rows)["pass-through FMU (fmpy)"]
    print(f"{N} steps of h = {H * 1e3:g} ms, best of {args.repeat} (instantiation included)")
    print(f"{'case':32s} {'us/step':>9s} {'x pass-through':>15s}")
    for name, t in rows:
        print(f"{name:32s} {t / N * 1e6:9.1f} {t / base:15.2f}")


if __name__ == "__main__":
    main()
