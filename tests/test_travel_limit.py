"""Identification within a travel limit (``travel_limit``): the experiments then oscillate
about the start, and one that cannot fit the limit is refused before it starts.

Independent truth: the plant's true motor angle (the limit is the user's hard stop), its
stiffness (the controller is told the true inertias, so ``fits.told_stiffness`` is the
plant's ``k``), and the encoder's count (experiment 1's floor is one count per
``DIRECTION_PAD_STEPS`` samples at its slower plateau, so it scales with the count).
"""
from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from flexdrive_common.errors import ParameterError
from plain_loops import G_DIST, H, run_experiment
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
from sensorless.config import ControllerConfig, DriveData, IdentificationConfig
from sensorless.experiments import ActuatorExperiment, ChainExperiment
from sensorless.fits import fit_actuator, fit_chain
from sensorless.measurement import Measurement
from sensorless.supervisor import SensorlessController

REAL = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=7)
#: the most the motor may pass the limit by, as a share of it: the experiments' loop lags
#: its reference (3.7 % on the rig with no friction, 0.9 % with the rig's at 1 rad)
LAG_SHARE = 0.05


def test_identification_stays_within_the_limit_and_reaches_the_target() -> None:
    """Mode 1 on the rig with 1 rad of travel (free: -0.2 .. +43.5 rad): the motor stays
    within it and k_hat within 0.5 % of the plant's with its interval within the check's."""
    limit = 1.0
    ctrl = SensorlessController(ControllerConfig.from_parameters({"travel_limit": limit, "mode": 1}))
    plant = FlexibleDriveModel(DriveParameters(**REAL))
    y, u, theta_m = plant.outputs, 0.0, []
    for _ in range(int(60.0 / H)):
        o = ctrl.step(y.i_a, y.omega_m)
        if o.phase not in (1, 2):
            break
        y = plant.step(u, 0.0, H)
        u = o.i_ref
        theta_m.append(y.theta_m)
    assert o.phase == 3 and not o.fault, ctrl.messages
    span = float(np.max(np.abs(theta_m)))
    assert 0.9 * limit < span <= (1.0 + LAG_SHARE) * limit  # uses the room, stays in it
    assert abs(o.k_hat / DriveParameters().k - 1.0) < 0.005
    assert o.k_hat_ci < 0.05 * o.k_hat


def test_the_friction_that_flips_on_the_lines_is_taken_off() -> None:
    """At 0.5 rad the chain experiment reverses on every line; the Coulomb friction that
    experiment 1 identified, at the direction the counts moved, is taken off the current
    before the fit.  Fitted from the same records with and without it."""
    drive, limit = DriveData(), 0.5
    plant = FlexibleDriveModel(DriveParameters(**REAL))
    e1, m1 = ActuatorExperiment(drive, travel_limit=limit), Measurement(G_DIST, H)
    run_experiment(e1, plant, m1)
    act = fit_actuator(e1.records(), e1.plateaus, e1.J_total)
    meas = Measurement(G_DIST, H)
    meas.angle.theta = m1.angle.value
    meas.set_actuator(drive.J_m_nom, act.k_t, *act.friction_coefficients)
    e2 = ChainExperiment(drive, IdentificationConfig(travel_limit=limit), act,
                         theta_m0=m1.angle.value)
    assert e2.oscillates and e2.amplitude_factor < 1.0
    run_experiment(e2, plant, meas)
    rec = e2.records()
    err = {}
    for name, r in (("taken off", rec), ("left in", dataclasses.replace(rec, i_coulomb=np.zeros(0)))):
        ch = fit_chain(r, e2.windows, e2.lines_w, drive, act, G_DIST, e2.multisine)
        err[name] = (abs(ch.k_hat / plant.p.k - 1.0), ch.k_ci / ch.k_hat)
    assert err["taken off"][0] < 0.005 and err["taken off"][1] < 0.05
    assert err["left in"][1] > 2.0 * err["taken off"][1]


def _floor(cpr: int) -> float:
    """The travel experiment 1 says it needs (rad), from its refusal at 1 mrad."""
    with pytest.raises(ParameterError) as info:
        SensorlessController(ControllerConfig.from_parameters(
            {"travel_limit": 1e-3, "encoder_cpr": cpr}))
    assert info.value.name == "travel_limit" and info.value.value == 1e-3
    return float(re.search(r"needs at least ([0-9.e+-]+) rad", str(info.value)).group(1))


def test_a_limit_experiment_1_cannot_fit_is_refused_before_it_starts() -> None:
    """The refusal names the bound and the travel needed; the floor is a count per
    ``DIRECTION_PAD_STEPS`` samples, so a 4x coarser encoder needs 4x the travel; just
    above the floor it is accepted."""
    fine, coarse = _floor(8000), _floor(2000)
    assert coarse == pytest.approx(4.0 * fine, rel=0.01)
    SensorlessController(ControllerConfig.from_parameters({"travel_limit": 1.01 * fine}))
