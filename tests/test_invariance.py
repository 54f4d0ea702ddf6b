"""No hidden units: the controller on a drive scaled in torque, or in time, behaves as
on the paper's rig (sensorless.scales).

* Torque: every torque-like quantity of the plant and of what the controller is told
  (inertias, stiffness, damping, k_t, frictions) times S draws the same currents and
  counts, so the loads' angles must be the rig's.
* Time: stiffness, k_t and frictions times F^2, damping and the current loop's
  bandwidth (ideal here) times F, sample time and the user's timing parameters (trajectory_time,
  integral_hold; g_dist, g_lpf as rates) by 1/F: the rig's trace at times t / F.

Independent truth: the rig's own trace (an invariance).  Ideal sensors, so the
comparison is of the arithmetic, not of the count noise: with an encoder the loop
amplifies rounding into count crossings (tests/test_any_drive.py judges those drives
by their targets).  S and F are powers of two, which scale every float exactly; the
bound, 1e-9 rad, is far above the 1e-14 rad measured and far below one count.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from plant_models.flexible_drive_model import DEFAULT_J, DriveParameters, FlexibleDriveModel
from sensorless.config import ControllerConfig
from sensorless.supervisor import SensorlessController

H = 1e-3
#: identification (~34 s on the rig) and 4 s of control
STEPS = 38_000
BOUND = 1e-9  # rad


def _run(S: float = 1.0, F: float = 1.0) -> tuple[np.ndarray, SensorlessController]:
    J = tuple(S * j for j in DEFAULT_J)
    plant = FlexibleDriveModel(DriveParameters(
        J_m=S * 2.09e-5, J=J, k=S * F * F * 0.1627, B=S * F * 8.82e-6, k_t=S * F * F * 0.0406,
        ))
    par = dict(J_m_nom=S * 2.09e-5, k_t_nom=S * F * F * 0.0406, J=list(J), encoder_cpr=0,
               sample_time=H / F, trajectory_time=2.0 / F, integral_hold=2.0 / F,
               g_dist=100.0 * F, g_lpf=100.0 * F)
    ctrl = SensorlessController(ControllerConfig.from_parameters(par))
    y, u, rows = plant.outputs, 0.0, []
    for _ in range(STEPS):
        o = ctrl.step(y.i_a, y.omega_m)
        y = plant.step(u, 0.0, H / F)
        u = o.i_ref
        rows.append((o.phase, o.i_ref, *y.theta))
    return np.array(rows), ctrl


@pytest.fixture(scope="module")
def rig_run() -> tuple[np.ndarray, float]:
    """The rig's own run: its rows and the gain its law ended with (``kp_used``)."""
    rows, ctrl = _run()
    assert ctrl.phase == 4 and not ctrl.out.fault, ctrl.messages
    assert abs(math.degrees(rows[-1, -1]) - 90.0) < 0.05  # the move has arrived
    return rows, ctrl.out.kp_used


@pytest.fixture(scope="module")
def rig(rig_run: tuple[np.ndarray, float]) -> np.ndarray:
    return rig_run[0]


def _same(rows: np.ndarray, rig: np.ndarray) -> None:
    np.testing.assert_array_equal(rows[:, 0], rig[:, 0])  # the same phases at the same steps
    np.testing.assert_allclose(rows[:, 1], rig[:, 1], rtol=0, atol=1e-9)  # the same currents (A)
    assert np.max(np.abs(rows[:, 2:] - rig[:, 2:])) < BOUND


@settings(max_examples=3, deadline=None)
@given(st.integers(min_value=-10, max_value=10).filter(lambda e: e != 0))
def test_a_drive_scaled_in_torque_gives_the_rigs_trace(rig_run: tuple[np.ndarray, float], e: int) -> None:
    """S = 2^e, 1e-3 .. 1e3."""
    rig, rig_gain = rig_run
    rows, ctrl = _run(S=2.0 ** e)
    _same(rows, rig)
    assert ctrl.out.kp_used == pytest.approx(rig_gain, rel=1e-12)


@pytest.mark.parametrize("F", [0.5, 2.0])
def test_a_drive_scaled_in_time_gives_the_rigs_trace_in_scaled_time(rig: np.ndarray, F: float) -> None:
    rows, ctrl = _run(F=F)
    _same(rows, rig)
    assert ctrl.f_init == F  # experiment 2's band moved with the modes

