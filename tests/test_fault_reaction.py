"""The fault reaction (sensorless.fault_reaction, issue #25) on plants the controller's
model does not fit, judged on the plant's TRUE angles.

Mode 2 told the rig on a plant with a heavier last load (J[3] x4) or softer joints (k
0.1): the fail-safe stops the controller ("not still", 9-10 s into the run, the loads
then swinging 3-18 deg p-p).  With ``fault_reaction`` 1 the motor is held at its angle
and the chain comes to rest near where it was; with 0 it is released and a static load
torque runs the chain away.  The command is never 1 s at its limit.
"""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from sensorless.config import ControllerConfig
from sensorless.supervisor import P_FAULT, SensorlessController
from plant_models.flexible_drive_model import DEFAULT_J, DriveParameters, FlexibleDriveModel
from test_failsafe import REAL, START, closed_loop_phases, longest_at_limit

H = 1e-3
HEAVY = dict(J=(DEFAULT_J[0], DEFAULT_J[1], 4 * DEFAULT_J[2]))
SOFT = dict(k=0.1)


def loop(plant: dict, T: float, **par):
    """Mode 2 (load 3 to 90 deg) on the rig changed by ``plant`` for ``T`` s: commands
    (A), true angles motor first (rad), phases, log, controller."""
    return closed_loop_phases({**START, **par}, plant, T)


@pytest.mark.parametrize("plant, tau", [(HEAVY, 1e-3), (SOFT, -1e-3)])
def test_hold_keeps_the_chain_release_lets_it_run_away(plant: dict, tau: float) -> None:
    """Held: in the 10 s after the fault the motor and every load stay within 30 deg of
    where they were (measured 16-25 deg: the chain swings at the fault and the motor loop
    is soft, 2 rad/s on the rig), end within 8 deg of it and still (0.2 deg p-p over the
    last second); released: more than 300 deg away (measured about 1000 deg)."""
    plant = {**plant, "tau_load": (0.0, 0.0, tau)}
    held = loop(plant, 20.5)
    gone = loop(plant, 20.5, fault_reaction=0)
    for (u, th, ph, log, ctrl), reaction in ((held, 1), (gone, 0)):
        assert ctrl.out.fault and ph[-1] == P_FAULT, log
        assert f"(fault_reaction {reaction})" in log[0], log
        assert longest_at_limit(u) <= 1.0
        kf = int(np.argmax(ph == P_FAULT))
        assert 8.0 <= kf * H <= 10.5, kf * H  # "not still": three windows after 4 s
        post = th[kf:kf + 10000] - th[kf]
        dev = np.degrees(np.abs(post).max(axis=0))
        if reaction == 1:
            assert dev.max() <= 30.0, dev
            assert np.degrees(np.abs(post[-1]).max()) <= 8.0, np.degrees(post[-1])
            assert np.degrees(np.ptp(post[-1000:], axis=0).max()) <= 0.2
            # the hold holds the static torque: the command's end is the load torque's
            assert abs(u[kf + 9999] * 0.0406 + tau) <= 0.5e-3, u[kf + 9999]
        else:
            assert np.all(u[kf:] == 0.0)
            assert dev.min() >= 300.0, dev


def test_a_wrong_model_without_load_torque_is_held_and_its_swing_decays() -> None:
    """No static torque: held, the loads' p-p over the last second of the 10 s after the
    fault is a small part of the second before the fault's."""
    u, th, ph, log, ctrl = loop(HEAVY, 20.0)
    kf = int(np.argmax(ph == P_FAULT))
    assert ctrl.out.fault and "holds the motor" in log[0], log
    before = np.ptp(th[kf - 1000:kf, 1:], axis=0).max()
    after = np.ptp(th[kf + 9000:kf + 10000, 1:], axis=0).max()
    assert after <= 0.05 * before, (math.degrees(before), math.degrees(after))
    assert longest_at_limit(u) <= 1.0


def test_hold_time_releases_and_says_the_torque() -> None:
    """``fault_hold_time`` 2 s: released 2 s after the fault (command 0 from then on),
    the log naming the static torque the hold carried, which is the plant's load torque,
    and the command it released."""
    u, th, ph, log, ctrl = loop({**HEAVY, "tau_load": (0.0, 0.0, 1e-3)}, 11.5,
                               fault_hold_time=2.0)
    kf = int(np.argmax(ph == P_FAULT))
    assert len(log) == 2 and "fault hold released" in log[1] and "fault_hold_time" in log[1], log
    t_rel = float(re.search(r"released at t = ([0-9.]+) s", log[1]).group(1))
    assert abs(t_rel - (kf * H + 2.0)) <= 2 * H
    torque = float(re.search(r"released ([-+0-9.e]+) N m held", log[1]).group(1))
    i_ref = float(re.search(r"i_ref ([-+0-9.e]+) A -> 0", log[1]).group(1))
    assert abs(i_ref - u[int(round(t_rel / H)) - 1]) <= 1e-3 * abs(i_ref)  # 4 digits
    assert abs(torque + 1e-3) <= 0.5e-3, torque  # it held the load torque
    assert np.all(u[int(round(t_rel / H)):] == 0.0)


def test_a_torque_beyond_the_drive_falls_back_to_release() -> None:
    """A static torque of 0.12 N m on the last load, more than the drive's peak torque
    (k_t i_max = 0.081 N m): the hold cannot hold it, sits 0.5 s at its limit and falls
    back to release, saying so; the command is never 1 s at its limit."""
    u, th, ph, log, ctrl = loop({"tau_load": (0.0, 0.0, 0.12)}, 4.0)
    assert ctrl.out.fault, log
    assert any("cannot be held" in m for m in log), log
    assert longest_at_limit(u) <= 1.0
    k_rel = int(round(float(re.search(r"released at t = ([0-9.]+) s",
                                      [m for m in log if "released" in m][0]).group(1)) / H))
    assert np.all(u[k_rel:] == 0.0)


def test_the_hold_continues_bit_for_bit_from_a_saved_state() -> None:
    """FMU state: a controller restored (through JSON) 1 s into the hold continues with
    the original's commands exactly."""
    plant = {**HEAVY, "tau_load": (0.0, 0.0, 1e-3)}
    ctrl = SensorlessController(ControllerConfig.from_parameters(START))
    p = FlexibleDriveModel(DriveParameters(**{**REAL, **plant}))
    y, u, k_fault = p.outputs, 0.0, None
    for k in range(12000):
        o = ctrl.step(y.i_a, y.omega_m)
        y = p.step(u, 0.0, H)
        u = o.i_ref
        if o.phase == P_FAULT and k_fault is None:
            k_fault = k
        if k_fault is not None and k == k_fault + 1000:
            break
    assert k_fault is not None
    twin = SensorlessController(ControllerConfig.from_parameters(START))
    twin.set_state(json.loads(json.dumps(ctrl.get_state())))
    for _ in range(500):
        a, b = ctrl.step(y.i_a, y.omega_m).i_ref, twin.step(y.i_a, y.omega_m).i_ref
        assert a == b
        y = p.step(u, 0.0, H)
        u = a
