"""The current loop as the controller sees it (sensorless.current): experiment 1 finds the
plant's loop bandwidth and its current sensor's noise, and the observer's current model
follows the plant's true current without the sensor's noise.

Truths: the plant's parameters (bandwidth, noise), and the plant's own current,
averaged over many sub-steps of its exact propagator.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from flexdrive_common.errors import ParameterError
from sensorless.config import DriveData
from sensorless.current import CurrentLoopModel, _residuals, fit_current_loop
from sensorless.experiments import ActuatorExperiment
from sensorless.fits import fit_actuator
from sensorless.measurement import Measurement
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
from plain_loops import G_DIST, H, run_experiment


def _experiment1(**plant: float) -> ActuatorExperiment:
    exp = ActuatorExperiment(DriveData())
    run_experiment(exp, FlexibleDriveModel(DriveParameters(**plant)), Measurement(G_DIST, H))
    return exp


@pytest.mark.parametrize("bandwidth", [200.0, 600.0, 800.0, 3000.0])
@pytest.mark.parametrize("cpr,noise", [(2000, 4e-3), (8000, 1e-3)])
def test_experiment1_finds_the_current_loop(bandwidth: float, cpr: int, noise: float) -> None:
    """Within 5 % of the plant's bandwidth and of its sensor noise, on coarse and fine
    encoders (at 3000 rad/s the lag is a third of a step)."""
    exp = _experiment1(current_bandwidth=bandwidth, current_noise=noise, encoder_cpr=cpr, seed=5)
    act = fit_actuator(exp.records(), exp.plateaus, exp.J_total)
    assert act.current_bandwidth == pytest.approx(bandwidth, rel=0.05)
    assert act.current_noise == pytest.approx(noise, rel=0.05)


#: A drive 34x the rig in torque, two loads, 1.64 ms, 131072 counts/rev, behind a loop of
#: 3 / h (pole 0.05 per step): the widened benchmark's seed 8181, draw 25, whose fit found
#: an ideal loop before the probe (and whose control then oscillated at half the sample rate).
FINE = (dict(k=6.961, B=6.05e-4, J=(0.01763, 0.01802), k_t=1.2705, J_m=6.097e-4,
             tau_coulomb=0.0165, b_visc=1.5e-4, tau_load=(0.0, 0.0169), encoder_cpr=131072,
             current_noise=2.15e-3, current_bandwidth=1829.49, seed=344432353),
        DriveData(J_m_nom=7.014e-4, k_t_nom=1.3625, J=(0.017469, 0.018056), i_max=3.6407,
                  sample_time=0.0016398, encoder_cpr=131072))


@pytest.mark.parametrize("probe", [True, False], ids=["probe", "without"])
def test_a_fine_encoder_sees_the_loop_through_the_probe(probe: bool) -> None:
    """Behind a fine encoder the motor loop's command hardly moves between steps (0.4 mA
    rms against 2.1 mA of sensor noise on this drive), so only experiment 1's current probe
    shows the loop's lag.  Without it (the probe's amplitude 0) an ideal loop explains the
    currents within 0.1 % of the plant's own loop (the fit's answer is the noise's); with
    it an ideal loop leaves twice the residual, and the fit is within 5 %."""
    rig, drive = FINE
    exp = ActuatorExperiment(drive)
    if not probe:
        exp.probe_amplitude = 0.0
    h = drive.sample_time
    run_experiment(exp, FlexibleDriveModel(DriveParameters(**rig)), Measurement(G_DIST, h), h)
    rec = exp.records()
    u, i_a = list(rec.i_ref), list(rec.i_a)
    excess = _residuals(0.0, u, i_a) / _residuals(math.exp(-rig["current_bandwidth"] * h), u, i_a) - 1.0
    if probe:
        assert excess > 1.0, excess
        est = fit_current_loop(rec.i_ref, rec.i_a, rec.h)
        assert est.bandwidth == pytest.approx(rig["current_bandwidth"], rel=0.05)
    else:
        assert excess < 1e-3, excess


@pytest.mark.parametrize("cpr", [2000, 8000])
def test_an_ideal_loop_is_found_ideal(cpr: int) -> None:
    exp = _experiment1(current_noise=4e-3, encoder_cpr=cpr, seed=6)
    rec = exp.records()
    est = fit_current_loop(rec.i_ref, rec.i_a, rec.h)
    assert est.bandwidth == 0.0
    assert est.noise == pytest.approx(4e-3, rel=0.05)


def test_the_fit_refuses_too_few_samples() -> None:
    with pytest.raises(ParameterError, match="at least 100 samples"):
        fit_current_loop([0.0] * 10, [0.0] * 10, H)


def _true_currents(bandwidth: float, commands: list[float], sub: int = 50) -> np.ndarray:
    """Drive the plant with ``commands`` (each held over one step of ``H``) in ``sub``
    sub-steps per step: its current at the end of each step."""
    p = FlexibleDriveModel(DriveParameters(current_bandwidth=bandwidth))
    ends = []
    for u in commands:
        for _ in range(sub):
            p.step(u, 0.0, H / sub)
        ends.append(p.outputs.i_a)
    return np.array(ends)


@pytest.mark.parametrize("bandwidth", [0.0, 300.0, 3000.0])
def test_the_model_follows_the_plants_current(bandwidth: float) -> None:
    """Noise-free, nothing tracked: the model's current at each sample is the plant's
    own (its propagator over 50 sub-steps a step) to rounding."""
    rng = np.random.default_rng(3)
    commands = np.repeat(rng.uniform(-0.5, 0.5, 60), 5).tolist()  # held 5 samples each
    truth = _true_currents(bandwidth, commands)
    model = CurrentLoopModel(bandwidth, H, t_bias=0.0)
    got = []
    for k, u in enumerate(commands):
        if k:  # sample t_k: the step just ended was driven by commands[k - 1]
            got.append(model.current(0.0))  # the measurement plays no part (t_bias 0)
        model.command(u)
    assert np.max(np.abs(np.array(got) - truth[:-1])) <= 1e-9
    if bandwidth > 0.0:  # and the loop's lag is there: the command is off by 20 mA and more
        assert np.max(np.abs(np.array(commands[:-1]) - truth[:-1])) > 0.02


def test_the_models_current_has_no_sensor_noise() -> None:
    """An ideal loop measured with 4 mA of sensor noise: the model's current is within
    0.3 mA (rms) of the true one, the raw measurement 4 mA off."""
    rng = np.random.default_rng(4)
    commands = (0.2 * np.sin(np.arange(3000) * 2 * math.pi * 3 * H)).tolist()
    noise = 4e-3 * rng.standard_normal(len(commands))
    model = CurrentLoopModel(0.0, H)
    err = []
    for k, u in enumerate(commands):
        if k:
            measured = commands[k - 1] + noise[k]  # ideal loop: the command, measured noisily
            err.append(model.current(measured) - commands[k - 1])
        model.command(u)
    rms = math.sqrt(float(np.mean(np.square(err[500:]))))
    assert rms <= 0.3e-3
    assert float(np.std(noise)) > 3.5e-3


def test_a_deviation_from_the_model_is_tracked() -> None:
    """A plant current 20 mA above the model's (a loop that is not what was identified):
    after 1 s (5 time constants of t_bias) the model's current is within 0.2 mA of it."""
    model = CurrentLoopModel(500.0, H, t_bias=0.2)
    for _ in range(1000):
        got = model.current(0.1 + 0.02)  # the model settles at the command 0.1
        model.command(0.1)
    assert abs(got - 0.12) <= 0.2e-3


def test_state_round_trip() -> None:
    a, b = CurrentLoopModel(500.0, H), CurrentLoopModel(500.0, H)
    for k in range(20):
        a.current(0.01 * k)
        a.command(0.1)
    b.set_state(a.get_state())
    assert b.current(0.3) == a.current(0.3)
