"""Accuracy of the two identification experiments over plants and seeds (prints a table).

Runs experiment 1 then experiment 2 in a plain Python closed loop with the plant model
and the drive's one-step delay (the command computed at step k acts over the step after
the next; the loop is ``tests/plain_loops.py``'s), and compares the estimates with the
plant's true parameters.

    python benchmarks/identification_accuracy.py [--seeds 3] [--excitation multisine]
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from plain_loops import MULTISINE, SINE, identify_plant  # noqa: E402
from plant_models.flexible_drive_model import DEFAULT_J, DriveParameters  # noqa: E402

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
EXCITATIONS = {"multisine": MULTISINE, "sine": SINE}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--excitation", default="multisine", choices=tuple(EXCITATIONS))
    args = ap.parse_args()
    hdr = ("plant", "seed", "k err%", "k CI%", "in CI", "paper raw%", "paper corr%",
           "B_hat", "B CI", "k_t err%", "tau_c err", "b_v err", "end1 th_m", "end2 th_m")
    print(" | ".join(hdr))
    first = None
    for name, (p0, J) in PLANTS.items():
        for seed in range(args.seeds):
            p = replace(p0, seed=seed + 1)
            r = identify_plant(p, J, EXCITATIONS[args.excitation])
            ch, model = r.chain, r.model
            first = first or r
            kerr = 100 * (ch.k_hat / p.k - 1)
            print(f"{name} | {seed + 1} | {kerr:+.3f} | {100 * ch.k_ci / p.k:.3f} | "
                  f"{abs(ch.k_hat - p.k) <= ch.k_ci} | {100 * (ch.k_hat_paper_raw / p.k - 1):+.1f} | "
                  f"{100 * (ch.k_hat_paper / p.k - 1):+.2f} | {ch.B_hat:.2e} (true {p.B:.2e}) | "
                  f"{ch.B_ci:.1e} | {100 * (model.k_t / p.k_t - 1):+.3f} | "
                  f"{model.tau_coulomb - p.tau_coulomb:+.1e} | {model.b_visc - p.b_visc:+.1e} | "
                  f"{r.end1.theta_m:+.4f} | {r.end2.theta_m:+.4f}")
    if first is not None:  # the first plant (ideal), first seed
        print(f"durations: experiment 1 {first.exp1.duration:.2f} s, experiment 2 "
              f"{first.exp2.duration:.2f} s; Python cost per step (measurement + "
              f"experiment): {1e6 * first.cost1:.1f} us (exp 1), {1e6 * first.cost2:.1f} us "
              f"(exp 2); fits {1e3 * first.t_fit:.0f} ms")


if __name__ == "__main__":
    main()
