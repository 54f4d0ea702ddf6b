"""Cost per step of the plant, before and after, in one run: the plain model and the
plant FMU through FMPy, each of the working tree and of a baseline revision (taken from
git: the model file and the committed dist/FlexibleDrive.fmu), next to a pass-through
PythonFMU FMU (one input copied to one output), the floor every PythonFMU FMU pays per
step in FMPy.

Run: ``python benchmarks/bench_plant.py [--steps N] [--repeat R] [--baseline REV]``.
Prints us/step (best of R runs, before and after alternating, instantiation included),
the ratio to the pass-through FMU and the speed-up.  Each FMU runs in its own subprocess: PythonFMU FMUs share the host's
``sys.modules``, so a baseline FMU in this process would run the working tree's modules.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

ROOT = Path(__file__).resolve().parent.parent

H = 1e-3
#: the model before the load friction and the deterministic per-step path
DEFAULT_BASELINE = "71d3024"
REALISTIC = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4,
                 current_bandwidth=2000.0, seed=1)
LOAD_FRICTION = dict(tau_coulomb_load=(1e-4, 1e-4, 2e-4), b_visc_load=(1e-6, 1e-6, 1e-6),
                     tau_load=(0.0, 0.0, 1e-4))
#: cases: name -> (plain-model parameters, FMU parameters by FMI name, excitation)
CASES: dict[str, tuple[dict[str, Any], dict[str, Any], str]] = {
    "ideal": ({}, {}, "multisine"),
    "realistic, reversing": (REALISTIC, REALISTIC, "multisine"),
    "realistic, one way": (REALISTIC, REALISTIC, "one_way"),
    "realistic, held by friction": (REALISTIC, REALISTIC, "held"),
    "realistic + load friction": (
        {**REALISTIC, **LOAD_FRICTION},
        {**REALISTIC, **{f"{k}[{i + 1}]": v for k, vals in LOAD_FRICTION.items()
                         for i, v in enumerate(vals)}}, "multisine"),
}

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


def excitation(kind: str, N: int) -> list[float]:
    """Current command (A): ``multisine`` reverses the motor (friction events),
    ``one_way`` drives it steadily forward, ``held`` stays below the motor's friction."""
    import math

    if kind == "multisine":
        return [0.2 * math.sin(6.0 * k * H) + 0.05 * math.sin(17.0 * k * H)
                + 0.03 * math.sin(95.0 * k * H) for k in range(N)]
    if kind == "one_way":
        return [0.05 + 0.01 * math.sin(3.0 * k * H) for k in range(N)]
    if kind == "held":
        return [0.5 * REALISTIC["tau_coulomb"] / 0.0406 * math.sin(2.0 * k * H) for k in range(N)]
    raise ValueError(kind)


def best_of(repeat: int, run: Callable[[], None]) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return min(times)


def git_show(rev: str, path: str) -> bytes:
    return subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True,
                          capture_output=True).stdout


def baseline_model(rev: str) -> ModuleType:
    """The plain model file of revision ``rev``, imported under its own module name."""
    with tempfile.NamedTemporaryFile("wb", suffix=".py", delete=False) as f:
        f.write(git_show(rev, "plant_models/flexible_drive_model.py"))
    spec = importlib.util.spec_from_file_location("baseline_flexible_drive_model", f.name)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def plain_runner(mod: ModuleType, params: dict[str, Any], kind: str, N: int
                 ) -> Callable[[], None] | None:
    try:
        p = mod.DriveParameters(**params)
    except TypeError:  # a parameter the revision does not have
        return None
    u = excitation(kind, N)

    def run() -> None:
        m = mod.FlexibleDriveModel(p)
        for k in range(N):
            m.step(u[k], 0.0, H)
    return run


def fmu_time(fmu: Path, params: dict[str, Any], kind: str, N: int, repeat: int,
             outputs: list[str]) -> float | None:
    """us/step of ``fmu`` in a fresh interpreter (this script with ``--fmu``)."""
    res = subprocess.run([sys.executable, __file__, "--fmu", str(fmu), "--params",
                          json.dumps(params), "--kind", kind, "--steps", str(N),
                          "--repeat", str(repeat), "--outputs", json.dumps(outputs)],
                         capture_output=True, text=True, cwd=tempfile.gettempdir())
    words = res.stdout.split()
    if res.returncode != 0:
        if "has no variable" in res.stdout + res.stderr:
            return None  # a parameter the baseline FMU does not have
        if not words:
            raise RuntimeError(f"timing {fmu} failed:\n{res.stdout}{res.stderr}")
        # the timing was printed and the process died afterwards (seen twice in about
        # 100 worker processes: glibc's "corrupted double-linked list" at exit)
        print(f"warning: the process timing {fmu.name} exited with {res.returncode} after "
              f"the run: {res.stderr.strip()[-200:]}", file=sys.stderr)
    return float(words[-1])


def interleaved(repeat: int, *runs: Callable[[], float | None]) -> list[float | None]:
    """Best of ``repeat`` rounds of each run (seconds per step), the runs alternating
    within each round so that a change in the machine's load hits them alike."""
    best: list[float | None] = [None] * len(runs)
    for _ in range(repeat):
        for i, run in enumerate(runs):
            t = run()
            if t is not None:
                best[i] = t if best[i] is None else min(best[i], t)
    return best


def run_fmu(fmu: str, params: dict[str, Any], kind: str, N: int, repeat: int,
            outputs: list[str]) -> float:
    """Instantiate, initialise and step ``fmu`` N times, reading ``outputs`` after every
    step (what a master does); best of ``repeat``, seconds per step."""
    import fmpy
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave

    with tempfile.TemporaryDirectory(prefix="bench_plant_") as tmp:
        unzipdir = fmpy.extract(fmu, unzipdir=tmp)
        md = read_model_description(unzipdir)
        var = {v.name: v for v in md.modelVariables}
        for name in params:
            if name not in var:
                raise SystemExit(f"{fmu} has no variable {name}")
        u = excitation(kind, N)
        inputs = [n for n in ("i_ref", "u") if n in var][:1]

        def run(N: int = N) -> None:
            s = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                          modelIdentifier=md.coSimulation.modelIdentifier, instanceName="b")
            s.instantiate()
            s.setupExperiment(startTime=0.0)
            s.enterInitializationMode()
            for k, v in params.items():
                (s.setInteger if var[k].type == "Integer" else s.setReal)(
                    [var[k].valueReference], [v])
            s.exitInitializationMode()
            vr_in = [var[n].valueReference for n in inputs]
            vr_out = [var[n].valueReference for n in outputs]
            for k in range(N):
                s.setReal(vr_in, [u[k]])
                s.doStep(k * H, H)
                s.getReal(vr_out)
            s.terminate()
            s.freeInstance()

        run(10)  # untimed: the first instance imports numpy, scipy, ... into the process
        return best_of(repeat, run) / N


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline", default=DEFAULT_BASELINE,
                    help=f"git revision to compare with (default {DEFAULT_BASELINE})")
    ap.add_argument("--fmu", help=argparse.SUPPRESS)  # worker mode: time one FMU
    ap.add_argument("--params", default="{}", help=argparse.SUPPRESS)
    ap.add_argument("--kind", default="multisine", help=argparse.SUPPRESS)
    ap.add_argument("--outputs", default="[]", help=argparse.SUPPRESS)
    args = ap.parse_args()
    N = args.steps
    if args.fmu:
        print(run_fmu(args.fmu, json.loads(args.params), args.kind, N, args.repeat,
                      json.loads(args.outputs)))
        return

    # (not in worker mode: a baseline FMU must import its own bundled modules)
    sys.path.insert(0, str(ROOT))
    from plant_models import flexible_drive_model as current

    base = baseline_model(args.baseline)
    plant_out = ["i_a", "omega_m", "theta_m", "omega_m_true", "theta[1]", "theta[2]",
                 "theta[3]", "omega[1]", "omega[2]", "omega[3]", "tau_ref"]
    rows: list[tuple[str, float | None, float | None]] = []
    with tempfile.TemporaryDirectory(prefix="bench_plant_") as tmp:
        tmp = Path(tmp)
        script = tmp / "BenchPassThrough.py"
        script.write_text(PASS_THROUGH)
        import pythonfmu.builder  # noqa: F401  (the installed PythonFMU, NOTES.md)
        from pythonfmu.builder import FmuBuilder

        saved = list(sys.path)
        pt_fmu = FmuBuilder.build_FMU(script, dest=tmp / "out")
        sys.path[:] = saved
        base_fmu = tmp / "FlexibleDrive_baseline.fmu"
        base_fmu.write_bytes(git_show(args.baseline, "dist/FlexibleDrive.fmu"))
        floor = fmu_time(pt_fmu, {}, "multisine", N, args.repeat, ["y"])
        rows.append(("pass-through FMU (fmpy)", None, floor))
        for name, (params, fmu_params, kind) in CASES.items():
            runs = [plain_runner(mod, params, kind, N) for mod in (base, current)]
            rows.append((f"plain model, {name}", *interleaved(
                args.repeat, *[(lambda r=r: r and best_of(1, r) / N) for r in runs])))
        for name, (params, fmu_params, kind) in CASES.items():
            rows.append((f"plant FMU (fmpy), {name}", *interleaved(
                args.repeat, *[(lambda f=f: fmu_time(f, fmu_params, kind, N, 1, plant_out))
                               for f in (base_fmu, ROOT / "dist" / "FlexibleDrive.fmu")])))

    print(f"{N} steps of h = {H * 1e3:g} ms, best of {args.repeat} (instantiation included); "
          f"before = {args.baseline}, after = the working tree and dist/")
    print(f"{'case':44s} {'before':>8s} {'after':>8s} {'x floor':>8s} {'speed-up':>9s}")

    def us(t: float | None) -> str:
        return f"{t * 1e6:8.1f}" if t else "     n/a"

    for name, before, after in rows:
        ratio = f"{after / floor:8.2f}" if after and floor else "     n/a"
        gain = f"{before / after:8.2f}x" if before and after else "      n/a"
        print(f"{name:44s} {us(before)} {us(after)} {ratio} {gain}")


if __name__ == "__main__":
    main()
