"""The fault reaction (sensorless.fault_reaction, issue #25) on plants the controller's
model does not fit, judged on the plant's TRUE angles; and how soon the fail-safe
raises the fault (the ``prediction`` check, sensorless.monitor).

Mode 2 told the rig on a plant with a heavier last load (J[3] x4) or softer joints (k
0.1): the fail-safe stops the controller.  Softer joints make a misfit the law drives
unstable at rest: the ``prediction`` check stops it 5.9 s into the run, the loads then
2.2 deg p-p ("not still" came at 10 s, 10.5 deg).  The heavier load's swing, 40 deg p-p
from the move on, decays under the law: it is left to "not still" (9 s, 17 deg).  With
``fault_reaction`` 1 the motor is held at its angle and the chain comes to rest near
where it was; with 0 it is released and a static load torque runs the chain away.  The
command is never 1 s at its limit.  No fault where the model fits (a load-torque step
at rest included).
"""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from flexdrive_common.chain import modal_frequencies
from sensorless.config import ControllerConfig
from sensorless.monitor import CountPrediction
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


def first_mode_period(plant: dict) -> float:
    """The plant's own (true) first-mode period (s)."""
    pl = DriveParameters(**{**REAL, **plant})
    return 2.0 * math.pi / float(modal_frequencies(pl.J_m, pl.J, pl.k)[0])


def swing_before(th: np.ndarray, k: int, plant: dict) -> float:
    """The loads' largest p-p (deg) over the plant's first-mode period before sample k."""
    n = int(round(first_mode_period(plant) / H))
    return math.degrees(float(np.ptp(th[k - n:k, 1:], axis=0).max()))


#: per plant: the check that stops it and when (s)
STOPPED = {"heavy": ("not still", 8.0, 10.5), "soft": ("prediction", 5.0, 6.5)}
#: Held, the motor and every load stay within the loads' p-p swing at the fault (over the
#: plant's first-mode period before it) plus this (deg) of their angles at the fault, over
#: the 10 s after it: the goal of issue #25, the decaying swing plus the static deflection
#: (1 mN m on each of three joints of 0.16 N m/rad: 1.1 deg) and the soft hold's give.
#: Measured: 2.2 deg above the swing (the heavy load, 18 deg p-p at the fault, held within
#: 20.3 deg); a ramp from the last command into the hold, the swing's peak torque held for
#: a period, made it 139 deg on the stiff chain (k 0.22, 24 deg p-p: 163 deg).
HELD_ABOVE_SWING = 3.0


def twin_follows(ctrl: SensorlessController, p: FlexibleDriveModel, y, u: float,
                 steps: int) -> SensorlessController:
    """A controller restored from ``ctrl``'s state (through JSON) commands what ``ctrl``
    does, bit for bit, for ``steps`` samples of the loop on plant ``p`` (its outputs ``y``,
    the command ``u`` it applies next); returns the twin."""
    twin = SensorlessController(ControllerConfig.from_parameters(START))
    twin.set_state(json.loads(json.dumps(ctrl.get_state())))
    for _ in range(steps):
        a, b = ctrl.step(y.i_a, y.omega_m).i_ref, twin.step(y.i_a, y.omega_m).i_ref
        assert a == b
        y = p.step(u, 0.0, H)
        u = a
    return twin


@pytest.mark.parametrize("name, plant, tau", [("heavy", HEAVY, 1e-3), ("soft", SOFT, -1e-3)])
def test_hold_keeps_the_chain_release_lets_it_run_away(name: str, plant: dict, tau: float) -> None:
    """Held: in the 10 s after the fault the motor and every load stay within the swing at
    the fault plus :data:`HELD_ABOVE_SWING` of where they were (the softer joints are
    stopped by the ``prediction`` check before the loads swing 5 deg), end within 8 deg of it and
    still (0.2 deg p-p over the last second); released: more than 300 deg away
    (measured about 1000 deg)."""
    check, t_lo, t_hi = STOPPED[name]
    plant = {**plant, "tau_load": (0.0, 0.0, tau)}
    held = loop(plant, 20.5)
    gone = loop(plant, 20.5, fault_reaction=0)
    for (u, th, ph, log, ctrl), reaction in ((held, 1), (gone, 0)):
        assert ctrl.out.fault and ph[-1] == P_FAULT, log
        assert f"(fault_reaction {reaction})" in log[0], log
        assert f": {check}: " in log[0], log
        assert longest_at_limit(u) <= 1.0
        kf = int(np.argmax(ph == P_FAULT))
        assert t_lo <= kf * H <= t_hi, kf * H
        if check == "prediction":  # before the loads swing 5 deg p-p (measured 2.2 deg)
            assert swing_before(th, kf, plant) <= 5.0, swing_before(th, kf, plant)
        post = th[kf:kf + 10000] - th[kf]
        dev = np.degrees(np.abs(post).max(axis=0))
        if reaction == 1:
            assert dev.max() <= swing_before(th, kf, plant) + HELD_ABOVE_SWING, dev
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


def test_a_chain_cycling_at_the_limit_is_held_within_its_swing() -> None:
    """The stiffer chain (k 0.22 told 0.16) cycles with the command at the current limit
    when the ``prediction`` check stops it: held at once, the motor and the loads stay
    within the swing at the fault plus :data:`HELD_ABOVE_SWING`, and the motor ends
    within a degree of its angle at the fault (its chain has no static torque)."""
    plant = dict(k=0.22)
    u, th, ph, log, ctrl = loop(plant, 15.0)
    kf = int(np.argmax(ph == P_FAULT))
    assert ctrl.out.fault and ": prediction: " in log[0] and "holds the motor" in log[0], log
    assert abs(u[kf - 1]) >= 2.0 * (1 - 1e-9), u[kf - 1]  # at the limit at the fault
    swing = swing_before(th, kf, plant)
    dev = np.degrees(np.abs(th[kf:kf + 10000] - th[kf]).max(axis=0))
    assert dev.max() <= swing + HELD_ABOVE_SWING, (swing, dev)
    assert math.degrees(abs(th[-1, 0] - th[kf, 0])) <= 1.0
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
    twin_follows(ctrl, p, y, u, 500)


def test_the_softest_chain_is_stopped_before_its_loads_swing_5_deg() -> None:
    """k 0.06 (2.7x softer than told): its swing after the move decays to 2.5 deg p-p and
    grows again; the ``prediction`` check stops it as it grows, 8.9 s into the run, the
    loads then 4.2 deg p-p over the plant's first-mode period (0.62 s; 7.9 deg over 1 s);
    held, every body within 6 deg of its angle at the fault over the 10 s after it
    (measured 3.7 deg), never 1 s at the limit."""
    plant = dict(k=0.06)
    u, th, ph, log, ctrl = loop(plant, 19.0)
    assert ctrl.out.fault and ": prediction: " in log[0] and "holds the motor" in log[0], log
    kf = int(np.argmax(ph == P_FAULT))
    assert kf * H <= 9.5, kf * H
    assert swing_before(th, kf, plant) <= 5.0, swing_before(th, kf, plant)
    dev = np.degrees(np.abs(th[kf:kf + 10000] - th[kf]).max(axis=0))
    assert dev.max() <= 6.0, dev
    assert longest_at_limit(u) <= 1.0


def _watch(parameters: dict, plant: dict, T: float, tau_step: tuple[float, float] = (math.inf, 0.0)
           ) -> tuple[SensorlessController, list[str], float, int]:
    """The controller of ``parameters`` on the rig changed by ``plant`` for ``T`` s, a
    torque step ``(t, N m)`` on the last load; returns the controller, its log, the
    largest window rms of the ``prediction`` check per its bound, and the most windows in
    a row above it."""
    ctrl = SensorlessController(ControllerConfig.from_parameters(parameters))
    p = FlexibleDriveModel(DriveParameters(**{**REAL, **plant}))
    y, u, log, worst, run = p.outputs, 0.0, [], 0.0, 0
    for k in range(int(round(T / H))):
        o = ctrl.step(y.i_a, y.omega_m)
        log += ctrl.messages
        ctrl.messages.clear()
        m = ctrl.monitor
        if m is not None and m.pred is not None:
            worst = max(worst, m.pred_rms / m.pred.bound)
            run = max(run, len(m.pred_run))
        y = p.step(u, tau_step[1] if k * H >= tau_step[0] else 0.0, H)
        u = o.i_ref
    return ctrl, log, worst, run


@pytest.mark.parametrize("plant, told", [
    (dict(k=0.06), dict(k_hat_start=0.06)),  # a chain 2.7x softer than the rig, told so
    # a coarse encoder, a last load 3x heavier and 3x the friction, all told
    (dict(encoder_cpr=2000, tau_coulomb=6e-4, J=(DEFAULT_J[0], DEFAULT_J[1], 3 * DEFAULT_J[2])),
     dict(encoder_cpr=2000, tau_coulomb_start=6e-4, J=[DEFAULT_J[0], DEFAULT_J[1], 3 * DEFAULT_J[2]]))])
def test_no_prediction_fault_where_the_model_fits(plant: dict, told: dict) -> None:
    """Drives unlike the rig, told what they are: no fault, and the ``prediction``
    check's windows at rest stay within half of its bound (the worst case of the count's
    quantisation; measured 0.39 and 0.24; the random rigs at most 0.36 of it, the still ones
    of the widened benchmark 0.44)."""
    ctrl, log, worst, _ = _watch({**START, **told}, plant, 12.0)
    assert ctrl.monitor is not None and ctrl.monitor.pred is not None
    assert not ctrl.out.fault, log
    assert worst <= 0.5, worst


@pytest.mark.parametrize("tau", [10e-3, -10e-3])
def test_a_load_torque_step_at_rest_is_no_misfit(tau: float) -> None:
    """A step of 10 mN m (12 % of the peak torque) on the last load at rest, the model
    right: the model's prediction misses it for a horizon and the observer's settling,
    so one window of the ``prediction`` check lies far above its bound (measured 5.4 x),
    but never three in a row: no fault."""
    ctrl, log, worst, run = _watch(START, {}, 9.0, tau_step=(6.0, tau))
    assert not ctrl.out.fault, log
    assert worst > 1.0 and 1 <= run < 3, (worst, run)


def test_the_prediction_is_the_models_open_loop_prediction() -> None:
    """:class:`CountPrediction` from the innovations alone (its recursion, and its sum
    afresh every N samples) is the error of the model's N-step open-loop prediction,
    ``nu_k + sum_{m=1}^{N-1} (Phi^m L)_0 nu_{k-m}``, to rounding."""
    ctrl = SensorlessController(ControllerConfig.from_parameters(START))
    kal = ctrl.observers.kalman
    N = 50
    pred = CountPrediction(kal.Phi, kal.L, kal.q, N)
    g, M = [1.0], kal.Phi @ kal.L
    for _ in range(1, N):
        g.append(float(M[0]))
        M = kal.Phi @ M
    nu = np.random.default_rng(3).normal(0.0, kal.q, 5 * N + 7)
    direct = np.convolve(nu, g)[:len(nu)]
    got = np.array([pred.step(float(v)) for v in nu])
    assert np.max(np.abs(got - direct)) <= 1e-9 * np.max(np.abs(direct))
    # the monitor's: half the rig's first mode ahead, at most 34 counts from the quantisation
    assert ctrl.monitor.pred.N == 187 and 30.0 <= ctrl.monitor.pred.bound / kal.q <= 40.0


def test_the_prediction_check_continues_bit_for_bit_from_a_saved_state() -> None:
    """FMU state: a controller restored (through JSON) at rest mid-window of the
    ``prediction`` check (on a plant it does not fit, the windows above the bound)
    continues with the original's check exactly."""
    ctrl = SensorlessController(ControllerConfig.from_parameters(START))
    p = FlexibleDriveModel(DriveParameters(**{**REAL, **SOFT, "tau_load": (0.0, 0.0, -1e-3)}))
    y, u = p.outputs, 0.0
    for _ in range(4800):
        u_next = ctrl.step(y.i_a, y.omega_m).i_ref
        y = p.step(u, 0.0, H)
        u = u_next
    assert ctrl.monitor.pred_n > 0 and ctrl.monitor.pred_run
    twin = twin_follows(ctrl, p, y, u, 800)
    assert twin.monitor.get_state() == ctrl.monitor.get_state()


@pytest.mark.slow
def test_a_chain_beyond_the_loop_stops_the_experiments_and_the_hold_lets_go() -> None:
    """The rig 25x stiffer sampled at 2 ms: its top mode at 0.89 / h lies beyond where
    even an unfiltered collocated loop stays passive (0.79 / h), so experiment 1's loop
    oscillates at the current limit, slowed or not.  The run is stopped and run again
    slower, then the controller stops itself ("current limit") long before experiment 1
    would have ended (19.8 s), and the hold, oscillating too, is slowed and then
    released: once the fault is raised the command is at either limit for at most 1 s in
    all, and 0 after the release.  Before, the experiments ran on at the limit and the
    hold oscillated at the limit for ever."""
    from test_any_drive import _drive

    rig, par = _drive(25.0)
    h = 2e-3
    par["sample_time"] = h
    ctrl = SensorlessController(ControllerConfig.from_parameters(par))
    plant = FlexibleDriveModel(DriveParameters(**rig))
    y, u, us, k_fault = plant.outputs, 0.0, [], None
    for k in range(int(round(15.0 / h))):
        o = ctrl.step(y.i_a, y.omega_m)
        y = plant.step(u, 0.0, h)
        u = o.i_ref
        us.append(u)
        if o.phase == P_FAULT and k_fault is None:
            k_fault = k
    assert k_fault is not None and k_fault * h < 10.0, ctrl.messages
    assert any("current limit: experiment 1" in m for m in ctrl.messages), ctrl.messages
    after = np.array(us[k_fault:])
    assert np.count_nonzero(np.abs(after) >= 2.0 * (1 - 1e-9)) * h <= 1.0
    k_rel = int(round(float(re.search(r"released at t = ([0-9.]+) s",
                                      [m for m in ctrl.messages if "released" in m][0]).group(1)) / h))
    assert np.all(np.array(us[k_rel + 1:]) == 0.0)
