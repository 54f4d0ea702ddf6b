"""Drives unlike the paper's rig, with the rig's sensors (8000 counts/rev, 2 mA of current
noise, Coulomb friction 0.2 mN m), mode 0 (identify, then control), the last load to 90
deg: each must reach the product's targets, judged on the plant's true angles 10 s into
control (tests/test_invariance.py checks the arithmetic of the scalings with ideal
sensors; here the count and the noise are in).

Independent truth: the plant's own stiffness (the controller is told the true inertias,
so ``sensorless.fits.told_stiffness`` is the plant's ``k``) and its true angles.

* Joints 16x stiffer: the chain's top mode at 0.36 / h, where the experiments' motor
  loop with the velocity filter at 0.3 / h lagged over 90 deg and oscillated at the
  current limit (identification faulted); its first mode 4x the rig's, so experiment 2
  runs again on a band of its own.
* A motor 8x lighter against the same loads: the rig's loop damping, carried by the
  drive's inertia, is 8x what the motor's own inertia takes at this sample time
  (``sensorless.excitation.MOTOR_LOOP_KD_MAX_H``); the loop oscillated, identification
  faulted and the hold after the fault ran away.
"""
from __future__ import annotations

import pytest

from plain_loops import supervised_rest
from plant_models.flexible_drive_model import DEFAULT_J

#: targets (deg): the README's, for an 8000-count encoder
FINAL, PP = 0.05, 0.05
#: k_hat's error against the plant's stiffness (the told inertias are the true ones)
K_TOL = 0.005


def _drive(stiffness: float = 1.0, motor: float = 1.0) -> tuple[dict, dict]:
    J = tuple(DEFAULT_J)
    rig = dict(J_m=motor * 2.09e-5, J=J, k=stiffness * 0.1627, B=8.82e-6, k_t=0.0406,
               tau_coulomb=2e-4, b_visc=0.0, current_noise=2e-3, encoder_cpr=8000, seed=1,
               current_bandwidth=0.0)
    par = dict(J_m_nom=motor * 2.09e-5, k_t_nom=0.0406, J=list(J), i_max=2.0,
               encoder_cpr=8000, controlled_mass=len(J))
    return rig, par


@pytest.mark.slow
@pytest.mark.parametrize("stiffness, motor", [(16.0, 1.0), (1.0, 0.125)],
                         ids=["joints_16x_stiffer", "motor_8x_lighter"])
def test_the_drive_reaches_the_targets(stiffness: float, motor: float) -> None:
    rig, par = _drive(stiffness, motor)
    pp, err, ctrl = supervised_rest(rig, par, seconds=10.0, t_max=300.0)
    assert ctrl.phase == 4 and not ctrl.out.fault, ctrl.messages
    assert abs(ctrl.out.k_hat / rig["k"] - 1.0) <= K_TOL, (ctrl.out.k_hat, rig["k"])
    assert abs(err) <= FINAL, err
    assert pp <= PP, pp
