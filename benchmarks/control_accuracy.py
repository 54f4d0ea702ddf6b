"""Accuracy of the Kalman observer and the estimation-based controller on the plant's
TRUE angles (plain Python closed loop, one-step delay; the loop is
``tests/plain_loops.py``'s).  Prints tables; no asserts.

    python benchmarks/control_accuracy.py [--quick]
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from flexdrive_common.chain import modal_frequencies  # noqa: E402
from plain_loops import H, control_loop, perturbed_model  # noqa: E402
from sensorless.config import ControllerConfig  # noqa: E402
from sensorless.damped_pid import ControlOptions  # noqa: E402
from sensorless.feedforward import ChainFeedForward  # noqa: E402
from sensorless.kalman import KalmanTuning  # noqa: E402
from sensorless.model import IdentifiedModel  # noqa: E402
from sensorless.trajectories import MultiMove, SineTrajectory  # noqa: E402
from plant_models.flexible_drive_model import DriveParameters  # noqa: E402

REALISTIC = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=3)
PLANTS = {
    "realistic": {},
    "realistic bw2000": dict(current_bandwidth=2000.0),
    "k=0.12": dict(k=0.12, seed=5),
    "k=0.22": dict(k=0.22, seed=5),
    "J3=9.3e-4": dict(J=(5.15299e-4, 5.15299e-4, 9.3e-4), seed=5),
    "kt+5%,Jm+10%": dict(k_t=0.0406 * 1.05, J_m=2.09e-5 * 1.1, seed=5),
    "B x3": dict(B=3 * 8.82e-6, seed=5),
    "friction 1e-3": dict(tau_coulomb=1e-3, b_visc=1e-5, seed=5),
}


def config(**par) -> ControllerConfig:
    """The controller's configuration from flat FMU parameter names."""
    return ControllerConfig.from_parameters(par)


def setpoints(quick: bool) -> None:
    print("\n90 deg set-points (trajectory 2 s, 8 s runs), true angles; p2p = worst load, last 1 s")
    print(f"{'plant':18s} {'load':>4s} {'err deg':>9s} {'p2p deg':>8s} {'settle s':>8s} "
          f"{'overshoot deg':>13s} {'motor p2p':>9s}")
    ref = math.pi / 2
    cost = []
    for name, kw in PLANTS.items():
        if quick and name not in ("realistic", "friction 1e-3"):
            continue
        p = replace(REALISTIC, **kw)
        for j in (1, 2, 3):
            cfg = config(controlled_mass=j, theta_ref=ref, trajectory_time=2.0,
                         encoder_cpr=p.encoder_cpr)
            run = control_loop(p, perturbed_model(p), cfg, 8.0)
            th = run.theta
            cost.append(run.cost)
            out = np.nonzero(np.abs(th[:, j] - ref) > math.radians(0.05))[0]
            settle = (out[-1] + 2) * H if len(out) else 0.0
            ov = max(0.0, float(np.max(th[:, j] - ref)))
            print(f"{name:18s} {j:4d} {math.degrees(th[-1, j] - ref):9.4f} "
                  f"{math.degrees(np.ptp(th[-1000:, 1:], axis=0).max()):8.4f} {settle:8.3f} "
                  f"{math.degrees(ov):13.4f} {math.degrees(np.ptp(th[-1000:, 0])):9.4f}")
    print(f"measurement + observer + controller cost: {1e6 * float(np.mean(cost)):.1f} us/step")


def tracking() -> None:
    print("\nTracking of load 3 (realistic plant), error of the true angle vs the reference")
    p = REALISTIC
    model = perturbed_model(p)
    ff = ChainFeedForward(model)
    trajs = {
        "multi-segment (57,-29,46 deg)": MultiMove(0.0, [(0.5, 1.5, 1.0), (2.5, 1.0, -0.5),
                                                          (4.0, 1.5, 0.8)], r=8),
        "sine 0.5 rad @ 4 rad/s": SineTrajectory(0.0, 0.5, 4.0, 0.5, 1.5, r=8),
        "sine 0.2 rad @ 8 rad/s": SineTrajectory(0.0, 0.2, 8.0, 0.5, 1.5, r=8),
    }
    print(f"{'trajectory':32s} {'ff':>3s} {'RMS deg':>8s} {'peak deg':>9s}")
    for name, tr in trajs.items():
        # the reference state of load 3 at t_{k+1}, where run.theta[k] is taken
        ref = np.array([ff(tr.derivatives((k + 1) * H, ff.n_derivs - 1))[0][3]
                        for k in range(6000)])
        for use_ff in (True, False):
            run = control_loop(p, model, config(controlled_mass=3), 6.0, trajectory=tr,
                               options=ControlOptions(feedforward=use_ff))
            e = np.degrees(run.theta[500:, 3] - ref[500:])
            print(f"{name:32s} {'on' if use_ff else 'off':>3s} {np.sqrt(np.mean(e ** 2)):8.4f} "
                  f"{np.abs(e).max():9.4f}")


def observer_rms() -> None:
    print("\nObserver under a multi-sine with lines at the modes (realistic sensors, k +0.5 %)")
    p = REALISTIC
    model = IdentifiedModel(J_m=2.09e-5, J=p.J, k=p.k * 1.005, B=0.0, k_t=p.k_t * 1.005,
                            tau_coulomb=0.9 * p.tau_coulomb)
    ws = [2.0, 5.0, 10.0, *modal_frequencies(p.J_m, p.J, p.k), 25.0, 50.0, 120.0]
    ph = np.random.default_rng(1).uniform(0, 2 * np.pi, len(ws))

    def current(t: float) -> float:
        return 0.1 + 0.005 * sum(math.sin(w * t + f) for w, f in zip(ws, ph))

    def friction(s) -> float:  # the identified Coulomb friction at the measured speed
        return -model.tau_coulomb * math.copysign(1.0, s.omega_m) if s.omega_m else 0.0

    for label, tun in (("for_estimation", KalmanTuning.for_estimation(8000)),
                       ("closed-loop default", KalmanTuning(encoder_cpr=8000))):
        run = control_loop(p, model, config(), 6.0, t_start=math.inf, pre_current=current,
                           pre_known_torque=friction, tuning=tun)
        err = (run.theta_hat - run.theta_sampled)[1000:]
        tru = run.theta_sampled[1000:]
        rms = np.degrees(np.sqrt((err ** 2).mean(axis=0)))
        defl = np.degrees((tru[:, 1:] - tru[:, :1]).std(axis=0))
        print(f"  {label:20s} RMS deg motor {rms[0]:.4f}, loads "
              + ", ".join(f"{r:.4f}" for r in rms[1:])
              + "  (deflection std " + ", ".join(f"{d:.2f}" for d in defl) + " deg)")


def external_torque() -> None:
    print("\nExternal torque step on load 3 at t = 4 s (realistic, holding 90 deg on load 3)")
    p = REALISTIC
    for tau in (0.002, 0.005, 0.01):
        cfg = config(controlled_mass=3, theta_ref=math.pi / 2, trajectory_time=2.0,
                     encoder_cpr=p.encoder_cpr)
        run = control_loop(p, perturbed_model(p), cfg, 9.0,
                           tau_ext=lambda t, tau=tau: tau if t >= 4.0 else 0.0)
        th, te = run.theta, run.tau_ext_hat
        before, after = te[3000:3990].mean(), te[-1000:].mean()
        print(f"  tau_ext {1e3 * tau:5.1f} mN m: tau_ext_hat before {1e3 * before:7.3f}, "
              f"last 1 s {1e3 * after:7.3f} mN m; load 3 err "
              f"{math.degrees(th[-1, 3] - math.pi / 2):.3f} deg, p2p "
              f"{math.degrees(np.ptp(th[-1000:, 1:], axis=0).max()):.3f} deg")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer plants")
    a = ap.parse_args()
    observer_rms()
    setpoints(a.quick)
    tracking()
    external_torque()


if __name__ == "__main__":
    main()
