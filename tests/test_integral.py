"""The integral hold at rest (sensorless.integral): when it holds, when it lets go, its
state, and what it does for a rig whose integrator hunts against the friction.

Independent truths: the first-order low-pass's closed form (when the torque change is
seen), and the plant's true angles with the hold off (the limit cycle it exists for)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flexdrive_common.errors import ParameterError
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
from sensorless.config import ControllerConfig
from sensorless.integral import IntegralHold
from sensorless.supervisor import SensorlessController
from plain_loops import supervised_rest

H = 1e-3


def test_holds_lets_go_on_a_torque_change_and_holds_again() -> None:
    """Integrates until ``t_from``, then holds; a step of the torque is seen once the
    low-pass has moved by ``torque``: after ``ceil(log(1 - torque/step) / log(1 -
    alpha))`` samples (the filter's closed form), integrates for ``t_again`` and holds
    again around the new torque."""
    hold = IntegralHold(t_from=1.0, torque=3e-4, tau=0.2, t_again=3.0, h=H)
    d0, step = 1e-3, 2e-3
    flags = [hold.integrate(k * H, d0) for k in range(2000)]
    assert all(flags[:1000]) and not any(flags[1000:])
    assert hold.holding
    # the step at sample 2000: the low-pass after n samples is d0 + step (1 - (1 - a)^n)
    a = H / 0.2
    n_seen = math.ceil(math.log(1.0 - 3e-4 / step) / math.log(1.0 - a))
    flags = [hold.integrate((2000 + k) * H, d0 + step) for k in range(6000)]
    first = flags.index(True)
    assert abs(first - (n_seen - 1)) <= 1  # the sample that moves it past 3e-4
    again = first + int(round(3.0 / H))
    assert all(flags[first:again - 1]) and not any(flags[again + 1:])
    assert hold.holding


def test_noise_below_the_threshold_never_lets_go() -> None:
    """A disturbance estimate rippling by +-0.38 mN m at 50 Hz (the dither's, the worst
    seen) and 0.05 mN m of white noise: held throughout."""
    rng = np.random.default_rng(4)
    hold = IntegralHold(t_from=0.5, torque=3e-4, tau=0.2, t_again=3.0, h=H)
    k = np.arange(20000)
    d = 1e-3 + 3.8e-4 * np.sign(np.sin(2 * np.pi * 50.0 * k * H)) + 5e-5 * rng.standard_normal(k.size)
    flags = [hold.integrate(i * H, float(v)) for i, v in zip(k, d)]
    assert not any(flags[600:])


def test_state_round_trip() -> None:
    hold = IntegralHold(t_from=0.1, torque=3e-4, tau=0.2, t_again=1.0, h=H)
    for k in range(300):
        hold.integrate(k * H, 1e-3 if k < 200 else 2e-3)
    other = IntegralHold(t_from=0.1, torque=3e-4, tau=0.2, t_again=1.0, h=H)
    other.set_state(json.loads(json.dumps(hold.get_state())))
    seq = [(hold.integrate(k * H, 2e-3), other.integrate(k * H, 2e-3)) for k in range(300, 2000)]
    assert all(a == b for a, b in seq)
    assert other.d_lp == hold.d_lp


def test_a_negative_hold_time_is_refused() -> None:
    with pytest.raises(ParameterError, match="integral_hold"):
        ControllerConfig.from_parameters({"integral_hold": -0.5})


# A rig drawn by benchmarks/random_rigs.py (seed 3, draw 171): 2000 counts, 2.3x the rig's
# Coulomb friction, a static load torque, an 800 rad/s current loop, load 2 controlled,
# the controller told the inertias within 2 %.
RIG_171 = dict(k=0.21121336158236367, B=9.715149317442773e-06,
               J=(0.00047107012231682033, 0.0005039153088442416, 0.000536606788065005),
               k_t=0.04003831337228589, J_m=1.8478325552790704e-05,
               tau_coulomb=0.0004774073357168274, b_visc=2.7171709979685976e-06,
               tau_load=(0.0, 0.0, -0.0006681603625294261), encoder_cpr=2000,
               current_noise=0.0018944311232865127, current_bandwidth=800.0, seed=182713201)
CTRL_171 = {"mode": 0, "controlled_mass": 2, "encoder_cpr": 2000,
            "J": [0.000462649793643914, 0.000513812648938618, 0.0005296967589733464]}
# the dither only once the motor hunts: the default at 2000 counts runs it from the moment
# of rest, and with it this rig ends still with the integrator always on too (0.021 deg)
CTRL_171_HUNT = {**CTRL_171, "dither_trigger": 1.5}


def _loads_last_second(par: dict) -> tuple[float, float, SensorlessController]:
    """:func:`plain_loops.supervised_rest` on that rig."""
    p2p, err, c = supervised_rest(RIG_171, par)
    assert c.law is not None, "never reached control"
    return p2p, err, c


def test_the_hold_stops_the_integrators_limit_cycle() -> None:
    """On that rig, with the dither started once the motor hunts and the integrator
    always on, the motor's stick-slip carries the whole chain (the loads 0.14 deg p-p
    over the last second, all together); held from 2 s after arriving, at most half of
    that, load 2 within the 0.1 deg that 2000 counts allow; with the defaults still."""
    p2p_on, _, c_on = _loads_last_second({**CTRL_171_HUNT, "integral_hold": 0.0})
    p2p, err, c = _loads_last_second(CTRL_171_HUNT)
    assert not c.out.fault and not c_on.out.fault, (c.messages, c_on.messages)
    assert c.law.hold.holding
    assert p2p_on > 0.05, p2p_on
    # with the defaults carried to this rig's told inertias (sensorless.scales) the held
    # loop ends at 0.067 deg p-p here (0.143 always integrating): the hold halves the
    # limit cycle; the default (the dither from rest at 2000 counts) ends still
    assert p2p <= 0.5 * p2p_on, (p2p, p2p_on)
    assert abs(err) <= 0.1, err
    p2p_default, err_default, _ = _loads_last_second(CTRL_171)
    assert p2p_default <= 0.05 and abs(err_default) <= 0.1, (p2p_default, err_default)


def test_hunt_detector_restart_forgets_the_windows() -> None:
    """Two of three hunting windows seen, then a restart: the next two hunting windows
    (before the new start they would have made three) do not start the dither; three
    after it do."""
    from sensorless.dither import HuntDetector
    q = 2.0 * math.pi / 2000
    det = HuntDetector(q, 1.5, t_from=0.0, n_window=10, windows=3, recent=6)

    def window(k0: int, span_counts: int) -> bool:
        return [det.step(k * H, k, (k % 2) * span_counts * q) for k in range(k0, k0 + 10)][-1]

    assert not window(0, 3) and not window(10, 3)
    det.restart(30 * H)
    assert not window(20, 3)  # before t_from: not looked at
    assert not window(30, 3) and not window(40, 3)
    assert window(50, 3)


def _torque_step_run() -> tuple[SensorlessController, np.ndarray, bool]:
    """Mode 2 on the rig (true k, B; 8000 counts, its friction), load 3 held at 90 deg,
    a +2.5 mN m step on the last load 3 s after arriving: the controller, the true
    angles (deg) over the last second of the 10 s after the step, and whether the
    integral hold let go."""
    p = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=22)
    cfg = ControllerConfig.from_parameters({
        "mode": 2, "k_hat_start": p.k, "B_hat_start": p.B, "tau_coulomb_start": 0.8 * p.tau_coulomb,
        "b_visc_start": p.b_visc, "encoder_cpr": 8000, "controlled_mass": 3})
    ctrl, plant = SensorlessController(cfg), FlexibleDriveModel(p)
    u, th, released, t_step = 0.0, [], False, None
    for i in range(int(round(20.0 / H))):
        t = i * H
        if t_step is None and ctrl.law is not None and t >= ctrl.law.t_rest + 3.0:
            t_step = t
        y = plant.outputs
        u_next = ctrl.step(y.i_a, y.omega_m).i_ref
        released |= bool(ctrl.law is not None and ctrl.law.hold.released)
        plant.step(u, 2.5e-3 if t_step is not None else 0.0, H)
        u = u_next
        th.append(plant.outputs.theta)
        if t_step is not None and t >= t_step + 10.0:
            break
    assert not ctrl.out.fault, ctrl.messages
    return ctrl, np.degrees(np.array(th[-1000:])), released


def test_a_torque_step_at_rest_is_rejected_without_the_dither() -> None:
    """The step: the integral hold lets go, the hunting detector starts again once it
    holds, and 10 s after the step load 3 is within 0.05 deg of its set-point, every
    load still (<= 0.05 deg p-p on the plant's true angles), with no dither and the
    integrator held again."""
    ctrl, last, released = _torque_step_run()
    assert released and ctrl.law.hold.holding
    assert not ctrl.law.dithering
    assert abs(last[:, 2].mean() - 90.0) <= 0.05, last[:, 2].mean()
    assert np.ptp(last, axis=0).max() <= 0.05, np.ptp(last, axis=0)


def test_without_the_restart_the_steps_answer_starts_the_dither(monkeypatch: pytest.MonkeyPatch) -> None:
    """The same run with the detector's restart disabled: the step's answer spans the
    counts the detector takes for hunting, and the dither starts (what the restart
    exists for)."""
    from sensorless.dither import HuntDetector
    monkeypatch.setattr(HuntDetector, "restart", lambda self, t_from: None)
    ctrl, _, released = _torque_step_run()
    assert released and ctrl.law.dithering
