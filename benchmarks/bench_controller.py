"""Cost per step of the controller, per phase, plain and through FMPy, in one run.

Run: ``python benchmarks/bench_controller.py``.  Prints, for the plain
``SensorlessController`` in a closed loop with the plain plant model, the mean cost per
step (us) of each phase (experiment 1, experiment 2, control, the Fig. 7 estimation
test) without the phase's first step, and the one-off costs apart (the identification
at the end of experiment 2, the observers' and the law's design at the start of
control); control also with ``observers = 0`` (only the fed-back observer runs); and the
closed loop of both FMUs through the harness's master (mode 0, realistic sensors; mode 2
with both settings of ``observers``), so the ratios come from one run on one machine.

Before/after (issue 9, items 1-2; the same machine, shared with other jobs: +-20 %):
experiment 1 6.4 -> 3.8 us/step, experiment 2 18.0 -> 9.0, control 66.6 -> 35 (median
30; ``observers = 0``: 23), the Fig. 7 test 30.8 -> 38 (its 18 sines now by
``flexdrive_common.fixed_math``: libm's differ between CPUs); the FMUs through fmpy,
mode 0 for 44 s: 68.7 -> 51 us/step, mode 2 for 10 s: 102 -> 72 (``observers = 0``: 59).
"""
from __future__ import annotations

import sys
import time
from collections import defaultdict
from pathlib import Path

import pythonfmu.builder  # noqa: F401  (the installed PythonFMU first, NOTES.md)

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sensorless.config import ControllerConfig  # noqa: E402
from sensorless.supervisor import PHASES, SensorlessController  # noqa: E402
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel  # noqa: E402

H = 1e-3
REALISTIC = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=3)


def plain(cfg: ControllerConfig, seconds: float
          ) -> tuple[dict[int, list[float]], list[tuple[int, float]], float]:
    """Per-phase step times (s) of the controller without each phase's first step, those
    first steps as (phase, s), and the plant's mean step time (s)."""
    plant = FlexibleDriveModel(DriveParameters(**REALISTIC))
    ctrl = SensorlessController(cfg)
    per_phase: dict[int, list[float]] = defaultdict(list)
    one_off: list[tuple[int, float]] = []
    u_prev, y, t_plant = 0.0, plant.outputs, 0.0
    phase_prev = None
    for _ in range(int(round(seconds / H))):
        t0 = time.perf_counter()
        u_next = ctrl.step(y.i_a, y.omega_m).i_ref
        t1 = time.perf_counter()
        y = plant.step(u_prev, 0.0, H)
        t_plant += time.perf_counter() - t1
        u_prev = u_next
        phase = ctrl.out.phase  # the phase this step ran in, or entered at its end
        if phase != phase_prev:  # a step that ends or starts a phase pays its one-offs
            one_off.append((phase, t1 - t0))
        else:
            per_phase[phase].append(t1 - t0)
        phase_prev = phase
    n = sum(len(v) for v in per_phase.values()) + len(one_off)
    return per_phase, one_off, t_plant / n


def _phases(label: str, par: dict, T: float) -> None:
    per_phase, one_off, plant_us = plain(ControllerConfig.from_parameters(par), T)
    print(f"  {label}: plant {1e6 * plant_us:.1f} us/step; one-off steps: "
          + ", ".join(f"into phase {p} {1e3 * t:.0f} ms" for p, t in one_off))
    for phase, times in sorted(per_phase.items()):
        print(f"    phase {phase} ({PHASES[phase]}): {1e6 * sum(times) / len(times):.1f} us/step "
              f"(median {1e6 * sorted(times)[len(times) // 2]:.1f}) over {len(times)} steps")


def main() -> None:
    print("plain controller in a closed loop with the plain plant (realistic sensors)")
    _phases("mode 0, set-point", {"mode": 0}, 44.0)
    _phases("mode 0, set-point, observers = 0", {"mode": 0, "observers": 0}, 44.0)
    _phases("mode 0, Fig. 7 forcing", {"mode": 0, "forcing_amplitude": 0.05}, 40.0)

    from harness.coupling import CoSimulation
    from harness.recording import MemoryTrace

    print("both FMUs through the harness (fmpy), 4 signals recorded")
    record = ["plant.theta[3]", "controller.theta_hat[3]", "controller.phase", "controller.k_hat"]
    with CoSimulation(ROOT / "dist" / "FlexibleDrive.fmu", ROOT / "dist" / "SensorlessPID.fmu") as sim:
        for label, start, T in (("mode 0, 44 s", {"mode": 0}, 44.0),
                                ("mode 2 (control only), 10 s", {"mode": 2}, 10.0),
                                ("mode 2, observers = 0, 10 s", {"mode": 2, "observers": 0}, 10.0)):
            res = sim.run(T, H, plant_start=REALISTIC, controller_start=start, record=record,
                          sinks=[MemoryTrace()], progress=False)
            print(f"  {label}: {res.us_per_step:.1f} us/step ({res.wall_time:.2f} s wall, "
                  f"{T / res.wall_time:.1f}x real time)")


if __name__ == "__main__":
    main()
