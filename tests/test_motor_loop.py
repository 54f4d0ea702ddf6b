"""The experiments' motor loop (sensorless.excitation.MotorLoop) on drives unlike the rig.

Independent truth: the plant itself (its true motor angle, and where the command the loop
makes sits against the current limit).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
from sensorless.config import DriveData
from sensorless.excitation import MOTOR_LOOP_KD_PER_SQRT_KJ, MotorLoop
from sensorless.measurement import Measurement
from sensorless.scales import DriveScales

S = 500.0  # the drive's size in torque (the rig's inertias, stiffness and k_t times S)


def _stiff_drive(cpr: int, h: float) -> tuple[DriveParameters, DriveData]:
    """A single load on a stiff joint (its mode at 338 rad/s), 500x the rig in torque."""
    J_m, J = S * 2.09e-5, S * 5.15e-4
    k = 338.0 ** 2 / (1.0 / J_m + 1.0 / J)
    p = DriveParameters(J_m=J_m, J=(J,), k=k, B=S * 2e-5, k_t=S * 0.0406, encoder_cpr=cpr,
                        tau_coulomb=0.0, b_visc=0.0, tau_load=(0.0,),
                        current_noise=2e-3, seed=7)
    d = DriveData(J_m_nom=J_m, J=(J,), k_t_nom=S * 0.0406, i_max=1.5, encoder_cpr=cpr,
                  sample_time=h)
    return p, d


def _hold(p: DriveParameters, d: DriveData, count: float, seconds: float = 1.5) -> tuple[float, float]:
    """Experiment 2's loop (its ``kd`` made for the chain's stiffness) turning the motor
    up to 0.37 counts a sample in 0.5 s (so the count-difference velocity then steps by
    a count in most samples) on the plant: (share of the samples whose command sits at
    the limit, the motor's largest distance from its reference in counts once at speed)."""
    h = d.sample_time
    loop = MotorLoop(d.J_m_nom + sum(d.J), d.k_t_nom, h, d.i_max, DriveScales.for_experiments(d),
                     d.J_m_nom, MOTOR_LOOP_KD_PER_SQRT_KJ * math.sqrt(p.k * d.J[0]), count=count)
    plant, meas = FlexibleDriveModel(p), Measurement(100.0, h)
    y, u, at_limit, far = plant.outputs, 0.0, 0, 0.0
    v, T = 0.37 * count_of(p) / h, 0.5
    n = int(round(seconds / h))

    def ref(t: float) -> tuple[float, float, float]:
        return ((0.5 * v * t * t / T, v * t / T, v / T) if t < T
                else (v * (t - 0.5 * T), v, 0.0))
    for k in range(n):
        s = meas.step(y.i_a, y.omega_m)
        cmd = loop.step(s.theta_m, s.omega_m, ref(k * h))
        at_limit += abs(cmd) >= d.i_max
        y, u = plant.step(u, 0.0, h), cmd
        if k * h > T + 0.2:  # at speed
            far = max(far, abs(plant.x[0] - ref((k + 1) * h)[0]))
    return at_limit / n, far / count_of(p)


def count_of(p: DriveParameters) -> float:
    """One count of the plant's encoder (rad)."""
    return 2 * math.pi / p.encoder_cpr


@pytest.mark.parametrize("cpr", [500, 1000])
def test_a_coarse_encoder_at_a_short_sample_time_does_not_drive_the_limit(cpr: int) -> None:
    """At 0.3 ms a count's velocity step (q / h) through the chain's ``kd`` is 2-7x the
    peak torque: without the count's cap the count noise alone puts the command at the
    limit (the fault seen on such drives), with it the command never reaches the limit
    and the motor stays within a few counts of its reference."""
    p, d = _stiff_drive(cpr, 3e-4)
    share, far = _hold(p, d, d.count)
    assert share == 0.0 and far <= 3.0, (share, far)
    share_uncapped, _ = _hold(p, d, 0.0)
    assert share_uncapped > 0.1, share_uncapped


def test_the_rigs_loop_is_not_capped() -> None:
    """On the rig (8000 counts, 1 ms) one count's velocity step through ``kd`` is 4.8 % of
    the peak torque: the cap leaves its gains as they were."""
    d = DriveData()
    scales = DriveScales.for_experiments(d)
    J = d.J_m_nom + sum(d.J)
    capped = MotorLoop(J, d.k_t_nom, d.sample_time, d.i_max, scales, d.J_m_nom, count=d.count)
    free = MotorLoop(J, d.k_t_nom, d.sample_time, d.i_max, scales, d.J_m_nom)
    assert (capped.kp, capped.kd, capped.ki) == (free.kp, free.kd, free.ki)
    assert capped.kd * d.count / d.sample_time / (d.k_t_nom * d.i_max) == pytest.approx(0.048, abs=0.001)
    assert np.isfinite(capped.kd)


def _actuator_run(slowdown: float) -> tuple[bool, float]:
    """Experiment 1 on seed 2412's draw 42 of the widened benchmark (two loads, the top
    mode at 479 rad/s = 0.82 / h at h = 1.71 ms, a current loop at 3 / h), run to its
    end or until it is stopped as oscillating: (stopped, the share of its commands at
    the current limit)."""
    from sensorless.experiments import ActuatorExperiment
    p = DriveParameters(k=65.741, B=1.7544e-3, J=(7.2441e-3, 6.9765e-3), k_t=0.53156,
                        J_m=2.9896e-4, tau_coulomb=3.3316e-3, b_visc=8.089e-6,
                        tau_load=(0.0, 7.848e-4), encoder_cpr=1000, current_noise=2.53e-3,
                        current_bandwidth=1756.0, seed=1368445271)
    d = DriveData(J_m_nom=2.7758e-4, J=(7.1424e-3, 7.0720e-3), k_t_nom=0.53921, i_max=0.76019,
                  encoder_cpr=1000, sample_time=1.70842e-3)
    exp = ActuatorExperiment(d, slowdown=slowdown)
    plant, meas = FlexibleDriveModel(p), Measurement(100.0, d.sample_time)
    y, u = plant.outputs, 0.0
    while not exp.done and not exp.oscillating:
        cmd = exp.step(meas.step(y.i_a, y.omega_m))
        y, u = plant.step(u, 0.0, d.sample_time), cmd
    return exp.oscillating, exp.saturated_share


def test_a_chain_beyond_the_passive_edge_is_held_by_a_slower_loop() -> None:
    """Beyond ``0.79 / h`` the unfiltered velocity path lags more than 90 deg at the top
    mode, so the loop's damping there is negative, in proportion to ``kd``: at 2x and 4x
    slower the loop still oscillates at the current limit (the two reruns the
    identification had), at 8x the chain's own damping outweighs it and experiment 1
    runs to its end within the limit."""
    assert _actuator_run(2.0)[0] and _actuator_run(4.0)[0]
    stopped, share = _actuator_run(8.0)
    assert not stopped and share < 0.01, share
