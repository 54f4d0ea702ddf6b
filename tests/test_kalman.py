"""The Kalman chain observer against the plant's ground truth.

Forcing with energy at the resonances (a multi-sine with lines at the chain's modes,
paper Fig. 7 style), realistic sensors (8000-count encoder, 2 mA current noise, 0.2 mN m
Coulomb friction), an identified model with k +0.5 %, k_t +0.5 %, B unknown (0), friction
10 % low.  Truth: the plant's true angles.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flexdrive_common.chain import modal_frequencies
from flexdrive_common.errors import ParameterError
from sensorless.kalman import KalmanChainObserver, KalmanTuning
from sensorless.measurement import Measurement
from sensorless.model import IdentifiedModel
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

H = 1e-3
REALISTIC = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=3)


def identified(p: DriveParameters, k_err: float = 0.005, B: float = 0.0) -> IdentifiedModel:
    """What identification would hand over: k and k_t slightly off, B unknown."""
    return IdentifiedModel(J_m=2.09e-5, J=p.J, k=p.k * (1 + k_err), B=B,
                           k_t=p.k_t * 1.005, tau_coulomb=0.9 * p.tau_coulomb)


def forcing(p: DriveParameters, t: float) -> float:
    """Multi-sine current (A): lines below, at and between the modes, plus a bias."""
    w_modes = list(modal_frequencies(p.J_m, p.J, p.k))
    ws = [2.0, 5.0, 10.0, *w_modes, 25.0, 50.0, 120.0]
    rng = np.random.default_rng(1)
    ph = rng.uniform(0, 2 * np.pi, len(ws))
    return 0.1 + 0.005 * sum(math.sin(w * t + f) for w, f in zip(ws, ph))


def run_open_loop(p: DriveParameters, model: IdentifiedModel, tuning: KalmanTuning,
                  n_steps: int = 6000, tau_ext=lambda t: 0.0):
    """Observer alongside the plant (one-step delay), returns (estimates, truths)."""
    plant = FlexibleDriveModel(p)
    obs = KalmanChainObserver.for_model(model, H, tuning)
    meas = Measurement(100.0, H)
    y = plant.outputs
    u_prev = 0.0
    est, tru, ext = [], [], []
    for k in range(n_steps):
        t = k * H
        u_next = forcing(p, t + H)
        e = obs.step(meas.step(y.i_a, y.omega_m), u_prev,
                     -model.tau_coulomb * math.copysign(1.0, y.omega_m) if y.omega_m else 0.0)
        est.append(e.theta)
        tru.append(np.r_[y.theta_m, y.theta])
        ext.append(e.tau_ext)
        y = plant.step(u_prev, tau_ext(t), H)
        u_prev = u_next
    return np.array(est), np.array(tru), np.array(ext)


def test_rms_error_per_load_under_resonant_forcing() -> None:
    est, tru, _ = run_open_loop(REALISTIC, identified(REALISTIC), KalmanTuning.for_estimation(8000))
    err = (est - tru)[1000:]
    rms = np.degrees(np.sqrt((err ** 2).mean(axis=0)))
    deflection = np.degrees((tru[1000:, 1:] - tru[1000:, :1]).std(axis=0))
    # The forcing really flexes the chain (several degrees of deflection) ...
    assert np.all(deflection > 2.0)
    # ... and every load is estimated to within 0.1 deg RMS, 2.5 % of its deflection.
    # (Measured: 0.044, 0.067, 0.085 deg for 4.0, 4.1, 4.7 deg; lines sit exactly on the
    # modes, where the 0.5 % stiffness error shifts the model's resonances.)
    assert np.all(rms[1:] < 0.1), rms
    assert np.all(rms[1:] < 0.025 * deflection), (rms, deflection)
    # The motor itself: the count angle's uniform quantisation, q/sqrt(12) = 0.013 deg.
    assert rms[0] < 0.02


def test_exact_model_ideal_sensors_is_exact() -> None:
    p = DriveParameters()
    model = IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t)
    est, tru, _ = run_open_loop(p, model, KalmanTuning(encoder_cpr=0), n_steps=3000)
    assert np.abs(est - tru)[500:].max() < 1e-6  # rad


def test_external_torque_step_open_loop() -> None:
    """A torque step on the last load is seen in tau_ext_hat (ideal sensors, exact model)."""
    p = DriveParameters()
    model = IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t)
    est, tru, ext = run_open_loop(p, model, KalmanTuning(encoder_cpr=0), n_steps=4000,
                                  tau_ext=lambda t: 0.01 if t >= 2.0 else 0.0)
    assert abs(ext[1900]) < 1e-4
    assert abs(ext[-1] - 0.01) < 0.1 * 0.01


def test_state_round_trip_is_bit_exact() -> None:
    p = REALISTIC
    model = identified(p)
    plant = FlexibleDriveModel(p)
    obs = KalmanChainObserver.for_model(model, H)
    meas = Measurement(100.0, H)
    samples = [meas.step(y.i_a, y.omega_m)
               for y in (plant.step(forcing(p, k * H), 0.0, H) for k in range(400))]
    for s in samples[:200]:
        obs.step(s, 0.1)
    saved = json.loads(json.dumps(obs.get_state()))
    first = [obs.step(s, 0.1).theta.tolist() for s in samples[200:]]
    obs.set_state(saved)
    second = [obs.step(s, 0.1).theta.tolist() for s in samples[200:]]
    assert first == second


def test_invalid_parameters_raise() -> None:
    model = identified(REALISTIC)
    with pytest.raises(ParameterError):
        KalmanChainObserver.for_model(model, 0.0)
    with pytest.raises(ParameterError, match="encoder_cpr"):
        KalmanChainObserver.for_model(model, H, KalmanTuning(encoder_cpr=-1))
    with pytest.raises(ParameterError, match="k = -1"):
        KalmanChainObserver.for_model(IdentifiedModel(J_m=2.09e-5, J=(1e-4,), k=-1.0, B=0.0,
                                                      k_t=0.04), H)


def test_the_external_torques_walk_follows_the_encoder() -> None:
    """``w_ext`` from the encoder (kalman.auto_w_ext): the full walk from 4000 counts/rev
    and with an ideal encoder, in proportion below; the estimation preset keeps the full
    walk; a value given is taken."""
    from sensorless.kalman import W_EXT, auto_w_ext

    assert [KalmanTuning(encoder_cpr=c).w_ext for c in (0, 4000, 8000, 16000)] == [W_EXT] * 4
    assert KalmanTuning(encoder_cpr=2000).w_ext == pytest.approx(W_EXT / 2, rel=1e-15)
    assert KalmanTuning(encoder_cpr=1000).w_ext == pytest.approx(W_EXT / 4, rel=1e-15)
    assert auto_w_ext(3000) == pytest.approx(0.75 * W_EXT, rel=1e-15)
    assert KalmanTuning.for_estimation(2000).w_ext == W_EXT
    assert KalmanTuning(encoder_cpr=2000, w_ext=3e-2).w_ext == 3e-2
    with pytest.raises(ParameterError, match="w_ext"):
        KalmanTuning(encoder_cpr=2000, w_ext=-1e-3)


# A rig drawn by benchmarks/random_rigs.py (seed 3, draw 107): 2000 counts, little
# friction, a 3000 rad/s current loop, load 3 controlled, the inertias told within 2 %.
RIG_107 = dict(k=0.14472339586574404, B=4.81294091062699e-06,
               J=(0.0005700462584298632, 0.0004994808178927825, 0.0005729178927614785),
               k_t=0.0421823272315061, J_m=2.3898902030311367e-05,
               tau_coulomb=7.841052185762633e-05, b_visc=7.869089374378328e-06,
               tau_load=(0.0, 0.0, 0.00011028264676648126), encoder_cpr=2000,
               current_noise=0.0016998960970596474, current_bandwidth=3000.0, seed=1333284620)
# (the dither only once the motor hunts, as when the walk was measured: the default at
# 2000 counts runs it from the moment of rest)
CTRL_107 = {"mode": 0, "controlled_mass": 3, "encoder_cpr": 2000, "dither_trigger": 1.5,
            "J": [0.0005686148997736699, 0.0004905677707047278, 0.0005780876211214514]}


def test_a_slower_external_torque_keeps_a_coarse_encoders_loads_still(monkeypatch) -> None:
    """That rig at rest, undithered either way: with the full walk (2e-2) the count edge
    the motor toggles moves tau_ext_hat, the law answers the phantom deflection and the
    loads move 0.07 deg p-p over the last second; with the encoder's walk (1e-2) they
    end still (<= 0.05 deg) and load 3 within the 0.1 deg that 2000 counts allow."""
    from plain_loops import supervised_rest
    from sensorless import kalman

    p2p, err, c = supervised_rest(RIG_107, CTRL_107)
    with monkeypatch.context() as m:
        m.setattr(kalman, "auto_w_ext", lambda cpr: kalman.W_EXT)
        p2p_full, _, c_full = supervised_rest(RIG_107, CTRL_107)
    assert c.law is not None and c_full.law is not None, "never reached control"
    # the walks are the rig's carried to this drive's control scales (sensorless.scales)
    walk = c.control_scales(c.model).factor(torque=1, time=-0.5)
    assert c_full.observers.kalman.tuning.w_ext == kalman.W_EXT * walk
    assert c.observers.kalman.tuning.w_ext == kalman.W_EXT / 2 * walk
    assert not c.out.fault and not c_full.out.fault, (c.messages, c_full.messages)
    assert not c.law.dithering and not c_full.law.dithering
    # (with the full walk this rig shook 0.07 deg p-p under the rig's unscaled defaults;
    # carried to its told inertias, sensorless.scales, it ends at 0.018: only the
    # encoder's walk is judged here, the benchmark compares the two)
    assert p2p <= 0.05, p2p
    assert abs(err) <= 0.1, err


@pytest.mark.parametrize("bw_h", [0.8, 3.0])
def test_behind_a_current_loop_the_model_predicts_the_plant_exactly(bw_h: float) -> None:
    """Behind a first-order current loop of ``bw_h / h`` the current runs from its value at
    the step's start towards the command within the step; with the exact model and ideal
    sensors, the observer driven by the loop's current (measured-current mode) and its
    one-step prediction handed to the law both follow the plant's own integration (a
    current held at either end of the step misplaces 24-27 % of its change)."""
    p = DriveParameters(current_bandwidth=bw_h / H)
    model = IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t,
                            current_bandwidth=p.current_bandwidth)
    plant = FlexibleDriveModel(p)
    obs = KalmanChainObserver.for_model(model, H, KalmanTuning(encoder_cpr=0), use_measured_current=True)
    meas = Measurement(100.0, H)
    y, u_prev, err_est, err_pred, pred = plant.outputs, 0.0, [], [], None
    for k in range(3000):
        u_next = forcing(p, (k + 1) * H)
        e = obs.step(meas.step(y.i_a, y.omega_m), u_prev)
        truth = np.array(plant.x[:8])  # [theta_m, theta_1..3, omega_m, omega_1..3]
        err_est.append(np.abs(np.r_[e.theta] - truth[:4]).max())
        if pred is not None:
            err_pred.append(np.abs(pred - truth).max())
        y = plant.step(u_prev, 0.0, H)
        pred = np.array(e.x_next_list[:8])  # the state at the next sample, given u_prev
        u_prev = u_next
    assert max(err_est[500:]) < 1e-6  # rad
    assert max(err_pred[500:]) < 1e-6  # rad, rad/s
