"""Accuracy of the two identification experiments over plants and seeds (prints a table).

Runs experiment 1 then experiment 2 in a plain Python closed loop with the plant model
and the drive's one-step delay (the command computed at step k acts over the step after
the next), and compares the estimates with the plant's true parameters.

    python benchmarks/identification_accuracy.py [--seeds 3] [--excitation multisine]
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from fmu_src.sensorless_config import ControllerConfig
from fmu_src.sensorless_identification import (ActuatorExperiment, ChainExperiment,
                                               identify)
from plant_models.flexible_drive_model import DEFAULT_J, DriveParameters, FlexibleDriveModel

H = 1e-3
REAL = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4)
J3 = (DEFAULT_J[0], DEFAULT_J[1], 1.2e-3)

#: name -> (plant parameters, J told to the controller)
PLANTS = {
    "ideal": (DriveParameters(), DEFAULT_J),
    "realistic": (DriveParameters(**REAL), DEFAULT_J),
    "realistic+bw2000": (DriveParameters(**REAL, current_bandwidth=2000.0), DEFAULT_J),
    "k=0.12": (DriveParameters(**REAL, k=0.12), DEFAULT_J),
    "k=0.22": (DriveParameters(**REAL, k=0.22), DEFAULT_J),
    "B=5e-5": (DriveParameters(**REAL, B=5e-5), DEFAULT_J),
    "J3=1.2e-3": (DriveParameters(**REAL, J=J3), J3),
    "k_t+5%,J_m+10%": (DriveParameters(**REAL, k_t=0.0406 * 1.05, J_m=2.09e-5 * 1.1), DEFAULT_J),
    "friction 1e-3,1e-5": (DriveParameters(**{**REAL, "tau_coulomb": 1e-3}, b_visc=1e-5), DEFAULT_J),
}


def run(exp, plant: FlexibleDriveModel) -> float:
    """Drive ``exp`` to completion; returns the CPU time per step of ``exp.step`` (s)."""
    u_prev = 0.0
    y = plant.outputs
    cost = 0.0
    n = 0
    while not exp.done:
        t0 = time.perf_counter()
        u = exp.step(y.i_a, y.omega_m)
        cost += time.perf_counter() - t0
        n += 1
        y = plant.step(u_prev, 0.0, H)
        u_prev = u
    return cost / max(n, 1)


def identify_plant(p: DriveParameters, J: tuple, excitation: str = "multisine"):
    """Both experiments on a fresh plant; returns (actuator, chain, model, info)."""
    cfg = ControllerConfig(J=tuple(J))
    plant = FlexibleDriveModel(p)
    e1 = ActuatorExperiment(cfg)
    c1 = run(e1, plant)
    act = e1.result()
    end1 = (plant.outputs.theta_m, float(np.max(np.abs(plant.outputs.theta))))
    e2 = ChainExperiment(cfg, act, excitation=excitation, theta_m0=e1.theta_m)
    t0 = time.perf_counter()
    c2 = run(e2, plant)
    chain = e2.result()
    t_res = time.perf_counter() - t0
    end2 = (plant.outputs.theta_m, float(np.max(np.abs(plant.outputs.theta))),
            float(np.max(np.abs(plant.outputs.omega))))
    info = dict(T1=e1.duration, T2=e2.duration, cost1=c1, cost2=c2, end1=end1, end2=end2,
                t_total=t_res)
    return act, chain, identify(act, chain, cfg), info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--excitation", default="multisine", choices=("multisine", "sine"))
    args = ap.parse_args()
    hdr = ("plant", "seed", "k err%", "k CI%", "in CI", "paper raw%", "paper corr%",
           "B_hat", "B CI", "k_t err%", "tau_c err", "b_v err", "end1 th_m", "end2 th_m")
    print(" | ".join(hdr))
    for name, (p0, J) in PLANTS.items():
        for seed in range(args.seeds):
            p = replace(p0, seed=seed + 1)
            act, ch, model, info = identify_plant(p, J, args.excitation)
            kerr = 100 * (ch.k_hat / p.k - 1)
            print(f"{name} | {seed + 1} | {kerr:+.3f} | {100 * ch.k_ci / p.k:.3f} | "
                  f"{abs(ch.k_hat - p.k) <= ch.k_ci} | {100 * (ch.k_hat_paper_raw / p.k - 1):+.1f} | "
                  f"{100 * (ch.k_hat_paper / p.k - 1):+.2f} | {ch.B_hat:.2e} (true {p.B:.2e}) | "
                  f"{ch.B_ci:.1e} | {100 * (model.k_t / p.k_t - 1):+.3f} | "
                  f"{model.tau_coulomb - p.tau_coulomb:+.1e} | {model.b_visc - p.b_visc:+.1e} | "
                  f"{info['end1'][0]:+.4f} | {info['end2'][0]:+.4f}")
            if name == "ideal" and seed == 0:
                extra = info
        if name == "ideal" and args.seeds >= 1:
            pass
    print(f"durations: experiment 1 {extra['T1']:.2f} s, experiment 2 {extra['T2']:.2f} s; "
          f"Python cost per step: {1e6 * extra['cost1']:.1f} us (exp 1), "
          f"{1e6 * extra['cost2']:.1f} us (exp 2)")


if __name__ == "__main__":
    main()
