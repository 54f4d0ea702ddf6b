"""Accuracy of the Kalman observer and the estimation-based controller on the plant's
TRUE angles (plain Python closed loop, one-step delay).  Prints tables; no asserts.

    python benchmarks/control_accuracy.py [--quick]
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace

import numpy as np

from flexdrive_common.chain import modal_frequencies
from fmu_src.sensorless_config import ControllerConfig
from fmu_src.sensorless_control import (ChainFeedForward, ControlOptions, EstimationController,
                                        MultiMove, SineTrajectory)
from fmu_src.sensorless_kalman import KalmanChainObserver, KalmanTuning
from fmu_src.sensorless_model import IdentifiedModel
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

H = 1e-3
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


def identified(p: DriveParameters) -> IdentifiedModel:
    return IdentifiedModel(J_m=2.09e-5, J=p.J, k=p.k * 1.005, B=0.0, k_t=p.k_t * 0.995,
                           tau_coulomb=0.8 * p.tau_coulomb, b_visc=1.2 * p.b_visc)


def closed_loop(p, model, cfg, T, tau_ext=lambda t: 0.0, trajectory=None):
    plant = FlexibleDriveModel(p)
    obs = KalmanChainObserver(model, H, KalmanTuning(encoder_cpr=p.encoder_cpr))
    ctrl = EstimationController(cfg, model, ControlOptions(encoder_cpr=p.encoder_cpr))
    if trajectory is not None:
        ctrl.set_trajectory(trajectory)
    y, u_prev, fr_prev = plant.outputs, 0.0, 0.0
    th, te = [], []
    t_ctrl = 0.0
    for k in range(int(round(T / H))):
        t = k * H
        c0 = time.perf_counter()
        est = obs.step(u_prev, y.i_a, y.omega_m, fr_prev)
        u = ctrl.step(t, est)
        fr = ctrl.observer_known_torque()
        t_ctrl += time.perf_counter() - c0
        y = plant.step(u_prev, tau_ext(t), H)
        u_prev, fr_prev = u, fr
        th.append(np.r_[y.theta_m, y.theta])
        te.append(est.tau_ext)
    return np.array(th), np.array(te), ctrl, t_ctrl / max(1, int(round(T / H)))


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
            cfg = ControllerConfig(controlled_mass=j, theta_ref=ref, trajectory_time=2.0)
            th, _, ctrl, c = closed_loop(p, identified(p), cfg, 8.0)
            cost.append(c)
            out = np.nonzero(np.abs(th[:, j] - ref) > math.radians(0.05))[0]
            settle = (out[-1] + 2) * H if len(out) else 0.0
            ov = max(0.0, float(np.max(th[:, j] - ref)))
            print(f"{name:18s} {j:4d} {math.degrees(th[-1, j] - ref):9.4f} "
                  f"{math.degrees(np.ptp(th[-1000:, 1:], axis=0).max()):8.4f} {settle:8.3f} "
                  f"{math.degrees(ov):13.4f} {math.degrees(np.ptp(th[-1000:, 0])):9.4f}")
    print(f"observer + controller cost: {1e6 * float(np.mean(cost)):.1f} us/step")


def tracking() -> None:
    print("\nTracking of load 3 (realistic plant), error of the true angle vs the reference")
    p = REALISTIC
    model = identified(p)
    ff = ChainFeedForward(model)
    trajs = {
        "multi-segment (57,-29,46 deg)": MultiMove(0.0, [(0.5, 1.5, 1.0), (2.5, 1.0, -0.5),
                                                          (4.0, 1.5, 0.8)], r=8),
        "sine 0.5 rad @ 4 rad/s": SineTrajectory(0.0, 0.5, 4.0, 0.5, 1.5, r=8),
        "sine 0.2 rad @ 8 rad/s": SineTrajectory(0.0, 0.2, 8.0, 0.5, 1.5, r=8),
    }
    print(f"{'trajectory':32s} {'ff':>3s} {'RMS deg':>8s} {'peak deg':>9s}")
    for name, tr in trajs.items():
        for use_ff in (True, False):
            plant = FlexibleDriveModel(p)
            obs = KalmanChainObserver(model, H, KalmanTuning(encoder_cpr=8000))
            ctrl = EstimationController(ControllerConfig(controlled_mass=3), model,
                                        ControlOptions(feedforward=use_ff))
            ctrl.set_trajectory(tr)
            y, u_prev, fr_prev, e = plant.outputs, 0.0, 0.0, []
            for k in range(6000):
                est = obs.step(u_prev, y.i_a, y.omega_m, fr_prev)
                u = ctrl.step(k * H, est)
                fr_prev = ctrl.observer_known_torque()
                y = plant.step(u_prev, 0.0, H)
                u_prev = u
                e.append(y.theta[2] - ff(tr.derivatives((k + 1) * H, ff.n_derivs - 1))[0][3])
            e = np.degrees(np.array(e[500:]))
            print(f"{name:32s} {'on' if use_ff else 'off':>3s} {np.sqrt(np.mean(e ** 2)):8.4f} "
                  f"{np.abs(e).max():9.4f}")


def observer_rms() -> None:
    print("\nObserver under a multi-sine with lines at the modes (realistic sensors, k +0.5 %)")
    p = REALISTIC
    model = IdentifiedModel(J_m=2.09e-5, J=p.J, k=p.k * 1.005, B=0.0, k_t=p.k_t * 1.005,
                            tau_coulomb=0.9 * p.tau_coulomb)
    ws = [2.0, 5.0, 10.0, *modal_frequencies(p.J_m, p.J, p.k), 25.0, 50.0, 120.0]
    ph = np.random.default_rng(1).uniform(0, 2 * np.pi, len(ws))
    for label, tun in (("for_estimation", KalmanTuning.for_estimation(8000)),
                       ("closed-loop default", KalmanTuning(encoder_cpr=8000))):
        plant = FlexibleDriveModel(p)
        obs = KalmanChainObserver(model, H, tun)
        y, u_prev, err, tru = plant.outputs, 0.0, [], []
        for k in range(6000):
            u_next = 0.1 + 0.005 * sum(math.sin(w * (k + 1) * H + f) for w, f in zip(ws, ph))
            fr = -model.tau_coulomb * math.copysign(1.0, y.omega_m) if y.omega_m else 0.0
            est = obs.step(u_prev, y.i_a, y.omega_m, fr)
            err.append(est.theta - np.r_[y.theta_m, y.theta])
            tru.append(np.r_[y.theta_m, y.theta])
            y = plant.step(u_prev, 0.0, H)
            u_prev = u_next
        err, tru = np.array(err)[1000:], np.array(tru)[1000:]
        rms = np.degrees(np.sqrt((err ** 2).mean(axis=0)))
        defl = np.degrees((tru[:, 1:] - tru[:, :1]).std(axis=0))
        print(f"  {label:20s} RMS deg motor {rms[0]:.4f}, loads "
              + ", ".join(f"{r:.4f}" for r in rms[1:])
              + "  (deflection std " + ", ".join(f"{d:.2f}" for d in defl) + " deg)")


def external_torque() -> None:
    print("\nExternal torque step on load 3 at t = 4 s (realistic, holding 90 deg on load 3)")
    p = REALISTIC
    for tau in (0.002, 0.005, 0.01):
        cfg = ControllerConfig(controlled_mass=3, theta_ref=math.pi / 2, trajectory_time=2.0)
        th, te, _, _ = closed_loop(p, identified(p), cfg, 9.0,
                                   tau_ext=lambda t, tau=tau: tau if t >= 4.0 else 0.0)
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
