"""The reflected-torque observer (Eq. 7-8) against the plant's true reflected torque.

``tau_ref_hat`` lags the true ``tau_ref`` by the DOB's low-pass, so the truth is passed
through the same :class:`FirstOrderLag` (fed with the step-mean of the true torque, the
trapezoid of its end-of-step samples, since the observer's inputs are step means too).
Tolerances (stated before measuring): RMS error within 3 % of the RMS torque on the
ideal plant (what is left is the half-step discretisation of the J_m acceleration term
with modes up to 90 rad/s excited), 8 % with the encoder, current noise and Coulomb
friction (8000-count velocity steps of 0.785 rad/s pass through J_m g).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from sensorless.measurement import FirstOrderLag, ReflectedTorqueObserver
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

H = 1e-3
CASES = {
    "ideal": (DriveParameters(), 0.03),
    "bw2000": (DriveParameters(current_bandwidth=2000.0), 0.03),
    "realistic": (DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4,
                                  seed=3), 0.08),
    "off_nominal": (DriveParameters(k=0.22, k_t=0.0406 * 1.05, J_m=2.09e-5 * 1.1), 0.03),
}


@pytest.mark.parametrize("name", list(CASES))
def test_dob_tracks_lagged_true_reflected_torque(name: str) -> None:
    p, tol = CASES[name]
    plant = FlexibleDriveModel(p)
    dob = ReflectedTorqueObserver(p.J_m, p.k_t, 100.0, H)  # the identified values
    lag = FirstOrderLag(100.0, H)
    u_prev, y, tau_prev = 0.0, plant.outputs, 0.0
    err, ref = [], []
    for k in range(6000):
        t = k * H
        u = 0.15 + 0.3 * math.sin(2 * t) + 0.2 * math.sin(7 * t + 1) + 0.1 * math.sin(23 * t)
        fric = p.tau_coulomb * float(np.sign(y.omega_m))
        est = dob.step(y.i_a, y.omega_m, fric)
        truth = lag.step(0.5 * (y.tau_ref + tau_prev))
        tau_prev = y.tau_ref
        if k > 500:
            err.append(est - truth)
            ref.append(truth)
        y = plant.step(u_prev, 0.0, H)
        u_prev = u
    err, ref = np.asarray(err), np.asarray(ref)
    assert math.sqrt(np.mean(err ** 2)) <= tol * math.sqrt(np.mean(ref ** 2))


def test_dob_state_restore() -> None:
    dob = ReflectedTorqueObserver(2.09e-5, 0.0406, 100.0, H)
    for k in range(50):
        dob.step(0.1 * math.sin(k * 0.1), 0.785 * (k % 3))
    s = dob.get_state()
    a = [dob.step(0.2, 1.0) for _ in range(10)]
    dob.set_state(s)
    assert [dob.step(0.2, 1.0) for _ in range(10)] == a
