"""The loop's tolerance of a motor damping the model lacks (sensorless.robustness).

Against the plant's truth: the linear loop's margin predicts where the real loop (the
whole controller on the plant model) turns unstable, and the describing function of the
plant's Coulomb friction at that margin predicts the limit cycle's amplitude; the
product's rule (the observer's motor noise raised until the loop has the margin) takes
the drive's loads within the targets.  The drive: a single load on a heavier motor,
drawn by the widened benchmark (seed 4049's draw 58), told its own model (mode 2)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from plain_loops import supervised_rest
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
from sensorless import supervisor
from sensorless.config import ControllerConfig
from sensorless.damped_pid import law_gains
from sensorless.kalman import KalmanTuning, kalman_gain
from sensorless.model import DiscreteModel
from sensorless.scales import DriveScales
from sensorless.robustness import (MOTOR_DAMPING_MARGIN, closed_loop, friction_cycle,
                                   robust_tuning, tolerates)
from sensorless.supervisor import SensorlessController

PLANT = dict(J_m=5.8e-5, J=(1.63e-3,), k=0.105, B=3.1e-5, k_t=0.131, tau_coulomb=1.5e-3,
             b_visc=3.5e-6, tau_load=(-4e-4,), encoder_cpr=8000, current_noise=2.7e-3,
             current_bandwidth=2200.0, seed=1)
TOLD = dict(mode=2, J_m_nom=5.8e-5, k_t_nom=0.131, J=[1.63e-3], i_max=0.66,
            sample_time=3.6e-4, encoder_cpr=8000, controlled_mass=1, k_hat_start=0.105,
            B_hat_start=3.1e-5, tau_coulomb_start=1.5e-3, b_visc_start=3.5e-6,
            current_bandwidth_start=2200.0, tau_load_start=-4e-4)


def _default_tuning(monkeypatch: pytest.MonkeyPatch) -> None:
    """The controller without the rule: the closed-loop tuning as scaled."""
    monkeypatch.setattr(supervisor, "robust_tuning", lambda dm, tuning, *a: (tuning, 0))


def _designed(par: dict) -> tuple[SensorlessController, DriveScales, KalmanTuning, DiscreteModel,
                                   np.ndarray, np.ndarray]:
    """The controller told ``par`` (mode 2), its scales, the observer's default tuning
    scaled to them, the model and the law's gains ``K``, ``K_pid``."""
    c = SensorlessController(ControllerConfig.from_parameters(par))
    sc = c.control_scales(c.model)
    tuning = KalmanTuning(encoder_cpr=c.cfg.drive.encoder_cpr).scaled(sc)
    dm = DiscreteModel(c.model, c.h, tuning.t_leak)
    K_pid, K, _ = law_gains(c.cfg, dm, sc)
    return c, sc, tuning, dm, K, K_pid


def _loop() -> tuple[SensorlessController, DiscreteModel, np.ndarray, np.ndarray, np.ndarray]:
    """The controller on the drive, its model, the observer's default gain and the law's
    gains."""
    c, _, tuning, dm, K, K_pid = _designed(TOLD)
    return c, dm, kalman_gain(dm, tuning), K, K_pid


def _b_crit(dm: DiscreteModel, L: np.ndarray, K: np.ndarray, K_pid: np.ndarray) -> float:
    """The unmodelled motor damping (N m s/rad) at which the linear loop turns unstable."""
    def stable(b: float) -> bool:
        return float(np.max(np.abs(np.linalg.eigvals(closed_loop(dm, L, K, K_pid, 1, b))))) < 1.0
    lo, hi = 1e-7, 1.0
    assert stable(lo) and not stable(hi)
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def test_the_linear_margin_predicts_where_the_real_loop_turns_unstable(monkeypatch) -> None:
    """No Coulomb friction; the plant's motor damping raised by b the controller is not
    told of: stable at half the linear loop's b_crit, unstable at twice it."""
    _default_tuning(monkeypatch)
    c, dm, L, K, K_pid = _loop()
    b = _b_crit(dm, L, K, K_pid)
    for factor, settles in ((0.5, True), (2.0, False)):
        plant = dict(PLANT, tau_coulomb=0.0, b_visc=PLANT["b_visc"] + factor * b)
        pp, err, ctrl = supervised_rest(plant, TOLD, seconds=6.0)
        still = not ctrl.out.fault and pp < 0.05 and abs(err) < 0.05
        assert still == settles, (factor, b, pp, err, ctrl.messages[-1:])


def test_friction_keeps_a_loop_without_the_margin_in_the_limit_cycle_its_describing_function_gives(
        monkeypatch) -> None:
    """With the default tuning the motor swings with amplitude A = 4 tau_c / (pi w b_crit)
    (within 35 %) and the loads shake over the target; the product's rule holds them."""
    _default_tuning(monkeypatch)
    c, dm, L, K, K_pid = _loop()
    b = _b_crit(dm, L, K, K_pid)
    ev = np.linalg.eigvals(closed_loop(dm, L, K, K_pid, 1, 1.0001 * b))
    w = abs(np.angle(ev[np.argmax(np.abs(ev))])) / dm.h
    a_pred = 4.0 * PLANT["tau_coulomb"] / (math.pi * w * b)
    ctrl = SensorlessController(ControllerConfig.from_parameters(TOLD))
    plant = FlexibleDriveModel(DriveParameters(**PLANT))
    y, u, th_m, th = plant.outputs, 0.0, [], []
    for k in range(int(round(8.0 / ctrl.h))):
        o = ctrl.step(y.i_a, y.omega_m)
        y = plant.step(u, 0.0, ctrl.h)
        u = o.i_ref
        th_m.append(y.theta_m)
        th.append(y.theta[0])
    last = slice(-int(round(2.0 / ctrl.h)), None)
    amp = 0.5 * float(np.ptp(np.array(th_m)[last]))
    assert abs(amp / a_pred - 1.0) < 0.35, (amp, a_pred, w)
    assert math.degrees(float(np.ptp(np.array(th)[last]))) > 0.05
    monkeypatch.undo()
    pp, err, ctrl = supervised_rest(PLANT, TOLD, seconds=8.0)
    assert not ctrl.out.fault and pp <= 0.05 and abs(err) <= 0.05, (pp, err, ctrl.messages[-1:])
    assert any("motor torque noise" in n for n in ctrl.notes)


@pytest.mark.parametrize("S, F", [(10.0, 1.0), (0.1, 1.0), (1.0, 2.0)])
def test_the_rule_is_the_same_on_the_drive_scaled_in_torque_or_in_time(S: float, F: float) -> None:
    """Every torque-like quantity x S, or stiffness x F^2, damping x F, sample time / F:
    the same number of doublings and the same margin in the drive's own units."""
    def doublings(par: dict) -> int:
        c, sc, tuning, dm, K, K_pid = _designed(par)
        return robust_tuning(dm, tuning, K, K_pid, 1, sc, c.cfg.drive.count)[1]
    scaled = dict(TOLD, J_m_nom=S * TOLD["J_m_nom"], k_t_nom=S * F * F * TOLD["k_t_nom"],
                  J=[S * j for j in TOLD["J"]], k_hat_start=S * F * F * TOLD["k_hat_start"],
                  B_hat_start=S * F * TOLD["B_hat_start"],
                  tau_coulomb_start=S * F * F * TOLD["tau_coulomb_start"],
                  b_visc_start=S * F * TOLD["b_visc_start"],
                  current_bandwidth_start=F * TOLD["current_bandwidth_start"],
                  tau_load_start=S * F * F * TOLD["tau_load_start"],
                  sample_time=TOLD["sample_time"] / F)
    d = doublings(TOLD)
    assert d > 0  # the drive needs the rule ...
    assert doublings(scaled) == d  # ... and the scaled drive the same


def test_the_rig_keeps_its_tuning() -> None:
    """The rig's loop (the defaults' own) already tolerates the margin: no doubling."""
    c, sc, tuning, dm, K, K_pid = _designed({"mode": 2})
    assert robust_tuning(dm, tuning, K, K_pid, c.cfg.control.controlled_mass, sc, c.cfg.drive.count)[1] == 0
    b = MOTOR_DAMPING_MARGIN * sc.inertia / sc.time
    assert not tolerates(dm, kalman_gain(dm, tuning), K, K_pid, c.cfg.control.controlled_mass, 3.0 * b)


#: a stiff single load on a 17-bit encoder (seed 4049's draw 38), told its own model
STIFF = dict(J_m=9.5e-6, J=(2.51e-4,), k=0.534, B=3.0e-5, k_t=0.0185, tau_coulomb=7.6e-5,
             b_visc=2.0e-6, tau_load=(-3.3e-5,), encoder_cpr=2 ** 17, current_noise=3.8e-3,
             current_bandwidth=8400.0, seed=1)
STIFF_TOLD = dict(mode=2, J_m_nom=9.5e-6, k_t_nom=0.0185, J=[2.51e-4], i_max=1.61,
                  sample_time=3.57e-4, encoder_cpr=2 ** 17, controlled_mass=1, k_hat_start=0.534,
                  B_hat_start=3.0e-5, tau_coulomb_start=7.6e-5, b_visc_start=2.0e-6,
                  current_bandwidth_start=8400.0, tau_load_start=-3.3e-5)


def test_a_stiff_fine_encoder_drive_is_doubled_and_ends_within_the_targets() -> None:
    """The stiff drive lacks the margin and its friction could cycle it by more than a
    count, so the rule doubles ``w_motor``, although the doubling leaves the loop's
    half-sample-rate mode ringing far longer than a first-mode period; on the plant the
    loads end within the targets with it."""
    c, sc, tuning, dm, K, K_pid = _designed(STIFF_TOLD)
    L = kalman_gain(dm, tuning)
    b_unit = sc.inertia / sc.time
    assert not tolerates(dm, L, K, K_pid, 1, MOTOR_DAMPING_MARGIN * b_unit)
    assert friction_cycle(dm, L, K, K_pid, 1, b_unit) > c.cfg.drive.count
    assert robust_tuning(dm, tuning, K, K_pid, 1, sc, c.cfg.drive.count)[1] >= 1
    pp, err, ctrl = supervised_rest(STIFF, STIFF_TOLD, seconds=8.0)
    assert any("motor torque noise" in n for n in ctrl.notes)
    assert not ctrl.out.fault and pp <= 0.05 and abs(err) <= 0.05, (pp, err, ctrl.messages[-1:])
