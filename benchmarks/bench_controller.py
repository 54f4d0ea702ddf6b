"""Cost per step of the controller, per phase, plain and through FMPy, in one run.

Run: ``python benchmarks/bench_controller.py``.  Prints, for the plain
``SensorlessController`` in a closed loop with the plain plant model, the mean cost per
step (us) of each phase (experiment 1, experiment 2, control, the Fig. 7 estimation
test), the one-off cost of the identification at the end of experiment 2, and the
closed loop of both FMUs through the harness's master (mode 0, realistic sensors), so
the ratios come from one run on one machine.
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


def plain(cfg: ControllerConfig, seconds: float) -> tuple[dict[int, list[float]], float, float]:
    """Per-phase step times (s) of the controller, the slowest step, the plant's mean."""
    plant = FlexibleDriveModel(DriveParameters(**REALISTIC))
    ctrl = SensorlessController(cfg)
    per_phase: dict[int, list[float]] = defaultdict(list)
    u_prev, y, t_plant, slowest = 0.0, plant.outputs, 0.0, 0.0
    for _ in range(int(round(seconds / H))):
        phase = ctrl.out.phase
        t0 = time.perf_counter()
        u_next = ctrl.step(y.i_a, y.omega_m).i_ref
        t1 = time.perf_counter()
        y = plant.step(u_prev, 0.0, H)
        t_plant += time.perf_counter() - t1
        u_prev = u_next
        per_phase[phase].append(t1 - t0)
        slowest = max(slowest, t1 - t0)
    n = sum(len(v) for v in per_phase.values())
    return per_phase, slowest, t_plant / n


def main() -> None:
    print("plain controller in a closed loop with the plain plant (realistic sensors)")
    for label, par, T in (("mode 0, set-point", {"mode": 0}, 44.0),
                          ("mode 0, Fig. 7 forcing", {"mode": 0, "forcing_amplitude": 0.05}, 40.0)):
        cfg = ControllerConfig.from_parameters(par)
        per_phase, slowest, plant_us = plain(cfg, T)
        print(f"  {label}: plant {1e6 * plant_us:.1f} us/step; slowest controller step "
              f"{1e3 * slowest:.0f} ms (the identification at the end of experiment 2)")
        for phase, times in sorted(per_phase.items()):
            times = sorted(times)[:-1] if len(times) > 1 else times  # without the one-off
            print(f"    phase {phase} ({PHASES[phase]}): {1e6 * sum(times) / len(times):.1f} us/step "
                  f"over {len(times)} steps")

    from harness.coupling import CoSimulation
    from harness.recording import MemoryTrace

    print("both FMUs through the harness (fmpy), mode 0, 44 s, 4 signals recorded")
    with CoSimulation(ROOT / "dist" / "FlexibleDrive.fmu", ROOT / "dist" / "SensorlessPID.fmu") as sim:
        res = sim.run(44.0, H, plant_start=REALISTIC, controller_start={"mode": 0},
                      record=["plant.theta[3]", "controller.theta_hat[3]", "controller.phase",
                              "controller.k_hat"], sinks=[MemoryTrace()], progress=False)
    print(f"  {res.us_per_step:.1f} us/step ({res.wall_time:.2f} s wall for 44 s simulated, "
          f"{44.0 / res.wall_time:.1f}x real time)")


if __name__ == "__main__":
    main()
