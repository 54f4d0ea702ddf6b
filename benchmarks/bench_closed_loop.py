"""Cost per step of the closed loop, in one run, four ways, and sweep throughput on Dask.

- **fmpy**: both FMUs of dist/ on the harness's master (:class:`harness.master.CoSimulation`,
  what ``flexdrive run`` uses), one signal recorded every 1000 steps, no file;
- **floor**: two pass-through PythonFMU FMUs with the contract's variables
  (``i_ref -> i_a, omega_m``; ``i_a, omega_m -> i_ref``) on the same master: what any
  PythonFMU pair costs per step there;
- **plain**: the plant model and :class:`sensorless.supervisor.SensorlessController`
  called in one process (no FMI);
- **libcosim**: dist/ClosedLoop.ssp stepped by libcosim (libcosimpy), as tests/test_ssp.py
  runs it.

Each on the default scenario's conditions (``setpoint_load3``: realistic sensors, seed
11): mode 2 (control only: a 90 deg move of load 3, then holding; told no friction, the
motor hunts once arrived and the dither at rest starts: timed too with ``dither`` 0, so
its cost is a ratio in the same run) and mode 0 (both
off-line experiments, the identification, then control: 44 s). Every timing runs in a
fresh child process (PythonFMU FMUs share the host's modules), the cases alternating
within each round; best of ``--repeat`` rounds. Instantiation is outside the timing;
the first instance of each child warms up untimed.

Then a small robustness sweep (``harness.sweep.run_map``: the mode-2 set-point of
tests/test_sweep.py, ``--sweep-duration`` s per point, ``--sweep-points`` points over
plant.k) on a local Dask cluster of 1 and of 2 workers, both up, rounds alternating:
runs per second on a warm cluster (each worker has opened its FMUs on an untimed first
round), best of ``--repeat``; and each worker's peak RSS (``ru_maxrss``, read in the worker).

Run: ``python benchmarks/bench_closed_loop.py [--repeat R] [--mode2-seconds S]``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

H = 1e-3
SCENARIO = "setpoint_load3"
PASS_PLANT = textwrap.dedent('''\
    from pythonfmu import Fmi2Causality, Fmi2Slave, Real


    class BenchPassPlant(Fmi2Slave):
        """The plant's coupling variables: i_ref copied to i_a and omega_m."""

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.i_ref = 0.0
            self.i_a = 0.0
            self.omega_m = 0.0
            self.register_variable(Real("i_ref", causality=Fmi2Causality.input))
            self.register_variable(Real("i_a", causality=Fmi2Causality.output))
            self.register_variable(Real("omega_m", causality=Fmi2Causality.output))

        def do_step(self, current_time, step_size):
            self.i_a = self.i_ref
            self.omega_m = self.i_ref
            return True
    ''')
PASS_CTRL = textwrap.dedent('''\
    from pythonfmu import Fmi2Causality, Fmi2Slave, Real


    class BenchPassCtrl(Fmi2Slave):
        """The controller's coupling variables: i_a copied to i_ref."""

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.i_a = 0.0
            self.omega_m = 0.0
            self.i_ref = 0.0
            self.register_variable(Real("i_a", causality=Fmi2Causality.input))
            self.register_variable(Real("omega_m", causality=Fmi2Causality.input))
            self.register_variable(Real("i_ref", causality=Fmi2Causality.output))

        def do_step(self, current_time, step_size):
            self.i_ref = 0.5 * self.i_a
            return True
    ''')


def conditions(mode: int, extra: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """The default scenario's plant and controller start values (seed given), in ``mode``,
    with the controller parameters ``extra`` on top."""
    from harness.scenarios import load_scenario

    scn = load_scenario(SCENARIO)
    plant = dict(scn.plant)
    plant.setdefault("seed", scn.seed)
    return plant, {**scn.controller, "mode": mode, **(extra or {})}


def scenario_duration() -> float:
    from harness.scenarios import load_scenario

    return load_scenario(SCENARIO).duration


# ------------------------------------------------------------------ child modes
def child_fmpy(plant: str, controller: str, mode: int, seconds: float,
               extra: dict[str, Any] | None = None) -> float:
    """Seconds per step of the stepping loop on the harness master."""
    from harness.master import CoSimulation

    p_start, c_start = conditions(mode, extra) if mode >= 0 else ({}, {})
    with CoSimulation(plant, controller) as sim:
        sim.run(0.2, plant_start=p_start, controller_start=c_start,
                record=["plant.i_a"], progress=False)  # untimed: imports, first instance
        res = sim.run(seconds, plant_start=p_start, controller_start=c_start,
                      record=["plant.i_a"], record_every=1000, progress=False)
    return res.wall_time / res.steps_done


def child_plain(mode: int, seconds: float, extra: dict[str, Any] | None = None) -> float:
    from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
    from sensorless.config import ControllerConfig
    from sensorless.supervisor import SensorlessController

    p_start, c_start = conditions(mode, extra)
    n = round(seconds / H)

    def run(n: int) -> float:
        plant = FlexibleDriveModel(DriveParameters(**p_start))
        ctrl = SensorlessController(ControllerConfig.from_parameters(c_start))
        y, u = plant.outputs, 0.0
        t0 = time.perf_counter()
        for _ in range(n):  # Jacobi, one step of delay, as the master
            o = ctrl.step(y.i_a, y.omega_m)
            y = plant.step(u, 0.0, H)
            u = o.i_ref
        return (time.perf_counter() - t0) / n

    run(200)
    return run(n)


def child_libcosim(mode: int, seconds: float) -> float:
    from fmpy import read_model_description
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level

    log_output_level(CosimLogLevel.WARNING)
    p_start, c_start = conditions(mode)
    n = round(seconds / H)

    def run(n: int) -> float:
        ex = CosimExecution.from_ssp_file(str(ROOT / "dist" / "ClosedLoop.ssp"))
        index = {s.name.decode(): s.index for s in ex.slave_infos()}
        for comp, values in (("FlexibleDrive", p_start), ("SensorlessPID", c_start)):
            refs = {v.name.decode(): v.reference for v in ex.slave_variables(index[comp])}
            md = {v.name: v for v in read_model_description(
                str(ROOT / "dist" / f"{comp}.fmu")).modelVariables}
            for var, value in values.items():
                if md[var].type == "Integer":
                    ex.integer_initial_value(index[comp], refs[var], int(value))
                else:
                    ex.real_initial_value(index[comp], refs[var], float(value))
        ex.step(1)  # initialisation outside the timing
        t0 = time.perf_counter()
        if not ex.step(n):
            raise RuntimeError("libcosim failed to step")
        return (time.perf_counter() - t0) / n

    run(200)
    return run(n)


def in_child(case: dict[str, Any]) -> float | None:
    """Run ``case`` in a fresh interpreter (this script with ``--child``); seconds per
    step, or None (with a warning) if the child failed."""
    res = subprocess.run([sys.executable, __file__, "--child", json.dumps(case)],
                         capture_output=True, text=True, cwd=ROOT, timeout=900)
    words = res.stdout.split()
    if words and words[-1].startswith("RESULT="):
        if res.returncode != 0:  # printed its timing, then failed at exit
            print(f"warning: {case['kind']} child exited {res.returncode} after its timing",
                  file=sys.stderr)
        return float(words[-1].removeprefix("RESULT="))
    print(f"warning: {case['kind']} child failed ({res.returncode}): "
          f"{(res.stderr or res.stdout).strip()[-400:]}", file=sys.stderr)
    return None


def run_child(case: dict[str, Any]) -> None:
    kind = case["kind"]
    if kind == "fmpy":
        t = child_fmpy(case["plant"], case["controller"], case["mode"], case["seconds"],
                       case.get("extra"))
    elif kind == "floor":
        t = child_fmpy(case["plant"], case["controller"], -1, case["seconds"])
    elif kind == "plain":
        t = child_plain(case["mode"], case["seconds"], case.get("extra"))
    elif kind == "libcosim":
        t = child_libcosim(case["mode"], case["seconds"])
    else:
        raise SystemExit(f"unknown child kind {kind!r}")
    print(f"RESULT={t!r}", flush=True)


# --------------------------------------------------------------------- floor FMUs
def build_floor(tmp: Path) -> tuple[Path, Path]:
    """The two pass-through FMUs (PythonFMU's builder), in ``tmp``."""
    from pythonfmu.builder import FmuBuilder

    out = []
    saved = list(sys.path)
    for name, text in (("BenchPassPlant", PASS_PLANT), ("BenchPassCtrl", PASS_CTRL)):
        script = tmp / f"{name}.py"
        script.write_text(text)
        out.append(Path(FmuBuilder.build_FMU(script, dest=tmp / "out")))
        sys.path[:] = saved
    return out[0], out[1]


# -------------------------------------------------------------------------- sweep
def sweep_throughput(points: int, duration: float, tmp: Path, repeat: int
                     ) -> dict[int, tuple[float, dict[str, float], int]]:
    """Per cluster size (1 and 2 workers): best runs/s on a warm cluster, peak RSS MB
    per worker, failed points. Both clusters stay up and the rounds alternate between
    them, so that a change in the machine's load hits both alike."""
    from contextlib import ExitStack

    from harness.scenarios import load_scenario
    from harness.sweep import dask_client, run_map
    from harness.sweep_space import parse_vary, sample_points

    sys.path.insert(0, str(ROOT / "tests"))
    from test_sweep import SCENARIO as SWEEP_SCENARIO  # the sweep tests' short set-point

    toml = tmp / "sweep_short.toml"
    toml.write_text(SWEEP_SCENARIO)
    scn = load_scenario(toml).with_overrides({"duration": duration})
    todo = list(enumerate(sample_points(scn, parse_vary(["plant.k=0.14:0.19"]), points, 0)))
    sizes = (1, 2)
    results: dict[int, list[Any]] = {w: [] for w in sizes}
    best = {w: math.inf for w in sizes}
    with ExitStack() as stack:
        clients = {w: stack.enter_context(dask_client(workers=w)) for w in sizes}
        for w, client in clients.items():
            client.wait_for_workers(w)
            run_map(scn, todo[:w], results[w].append, client=client)  # each opens its FMUs
        for _ in range(repeat):
            for w, client in clients.items():
                t0 = time.perf_counter()
                run_map(scn, todo, results[w].append, client=client)
                best[w] = min(best[w], time.perf_counter() - t0)
    out = {}
    for w in sizes:
        rss: dict[str, float] = {}
        for r in results[w]:
            rss[r.worker] = max(rss.get(r.worker, 0.0), r.peak_rss_mb)
        out[w] = (points / best[w], rss, sum(1 for r in results[w] if r.error))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="rounds; the best counts (default 3)")
    ap.add_argument("--mode2-seconds", type=float, default=10.0,
                    help="simulated seconds of the mode-2 timing (default 10)")
    ap.add_argument("--mode0-seconds", type=float, default=None,
                    help="simulated seconds of the mode-0 timing (default: the scenario's)")
    ap.add_argument("--floor-seconds", type=float, default=10.0)
    ap.add_argument("--sweep-points", type=int, default=12)
    ap.add_argument("--sweep-repeat", type=int, default=5,
                    help="rounds of the sweep timing (default 5)")
    ap.add_argument("--sweep-duration", type=float, default=4.0,
                    help="simulated seconds per sweep point (default 4)")
    ap.add_argument("--parts", default="steps,sweep",
                    help="what to measure: steps, sweep or both (default steps,sweep)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        run_child(json.loads(args.child))
        return

    mode0 = args.mode0_seconds or scenario_duration()
    plant, ctrl = str(ROOT / "dist" / "FlexibleDrive.fmu"), str(ROOT / "dist" / "SensorlessPID.fmu")
    with tempfile.TemporaryDirectory(prefix="bench_closed_loop_") as tmp:
        tmp = Path(tmp)
        parts = set(args.parts.split(","))
        fp, fc = build_floor(tmp) if "steps" in parts else (tmp, tmp)
        cases = {"floor": {"kind": "floor", "plant": str(fp), "controller": str(fc),
                           "seconds": args.floor_seconds}}
        for mode in (2, 0):
            secs = args.mode2_seconds if mode == 2 else mode0
            cases[f"fmpy, mode {mode}"] = {"kind": "fmpy", "plant": plant, "controller": ctrl,
                                           "mode": mode, "seconds": secs}
            cases[f"plain, mode {mode}"] = {"kind": "plain", "mode": mode, "seconds": secs}
            cases[f"libcosim, mode {mode}"] = {"kind": "libcosim", "mode": mode, "seconds": secs}
        # what the dither at rest costs when it runs (mode 2 is told no friction: the motor
        # hunts once arrived and the dither starts): the same run with it off
        for kind in ("fmpy", "plain"):
            cases[f"{kind}, mode 2, dither 0"] = {**cases[f"{kind}, mode 2"], "extra": {"dither": 0.0}}
        best: dict[str, float] = {}
        for _ in range(args.repeat if "steps" in parts else 0):  # cases alternate per round
            for name, case in cases.items():
                t = in_child(case)
                if t is not None:
                    best[name] = min(best.get(name, math.inf), t)
        load0 = os.getloadavg()[0]
        sweeps = (sweep_throughput(args.sweep_points, args.sweep_duration, tmp,
                                   args.sweep_repeat) if "sweep" in parts else {})
        load = (load0, os.getloadavg()[0])

    if best:
        print_steps(best, list(cases), args.mode2_seconds, mode0, args.repeat)
    if sweeps:
        print_sweeps(sweeps, args.sweep_points, args.sweep_duration, args.sweep_repeat, load)


def print_steps(best: dict[str, float], names: list[str], mode2: float, mode0: float,
                repeat: int) -> None:
    floor = best.get("floor")
    print(f"closed loop per 1 ms step, {SCENARIO}'s conditions (mode 2: {mode2:g} s of "
          f"control; mode 0: {mode0:g} s from the start), best of {repeat}")
    print(f"{'case':26s} {'us/step':>9s} {'x floor':>8s}")
    for name in names:
        t = best.get(name)
        us = f"{t * 1e6:9.1f}" if t else "      n/a"
        ratio = f"{t / floor:8.2f}" if t and floor else "     n/a"
        print(f"{name:26s} {us} {ratio}")
    for mode in (2, 0):
        f, p = best.get(f"fmpy, mode {mode}"), best.get(f"plain, mode {mode}")
        lc = best.get(f"libcosim, mode {mode}")
        if f and p:
            print(f"mode {mode}: fmpy / plain blocks = {f / p:.2f}"
                  + (f", libcosim / fmpy = {lc / f:.2f}" if lc else ""))


def print_sweeps(sweeps: dict[int, tuple[float, dict[str, float], int]], points: int,
                 duration: float, repeat: int, load: tuple[float, float]) -> None:
    print(f"sweep: {points} points of {duration:g} s (mode 2) on a warm local cluster, "
          f"best of {repeat}; {os.cpu_count()} cores, 1-min load average {load[0]:.1f} "
          f"before, {load[1]:.1f} after (others' processes share the cores)")
    for w, (rate, rss, failed) in sweeps.items():
        mem = ", ".join(f"{v:.0f}" for v in rss.values())
        print(f"  {w} worker{'s' if w > 1 else ' '}: {rate:6.2f} runs/s; peak RSS per worker "
              f"{mem} MB" + (f"; {failed} points FAILED" if failed else ""))
    if 1 in sweeps and 2 in sweeps:
        print(f"  2 workers / 1 worker = {sweeps[2][0] / sweeps[1][0]:.2f}x")

if __name__ == "__main__":
    main()
