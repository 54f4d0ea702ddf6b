"""The count's noise in the command (sensorless.robustness.quiet_tuning).

Against independent truths: the linear loop's prediction of the command's rms that a white
angle noise of variance ``q^2/12`` makes (``command_noise``) is what the whole controller
makes of such a noise on a linear plant; and a drive on which the count alone put 0.4
``i_max`` rms into the command (a single stiff load at 0.29 ms, 16384 counts/rev: the
widened benchmark's seed 8181, draw 17) ran away during the move without the rule and
ends within the targets with it, told (mode 2) what mode 0 identified on it."""
from __future__ import annotations

import math

import numpy as np
import pytest

from plain_loops import supervised_rest
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
from sensorless import supervisor
from sensorless.config import ControllerConfig
from sensorless.damped_pid import law_gains
from sensorless.kalman import KalmanTuning
from sensorless.robustness import COUNT_NOISE_COMMAND_SHARE, command_noise
from sensorless.supervisor import SensorlessController

PLANT = dict(k=0.4307572928776874, B=7.146873152407671e-06, J=(0.00010729673794894757,),
             k_t=0.010079105220223683, J_m=5.243121457809855e-06, tau_coulomb=5.1e-06,
             b_visc=1.6451523052262705e-06, tau_load=(1.676e-4,), encoder_cpr=16384,
             current_noise=2.64e-3, current_bandwidth=10329.0, seed=1714454764)
H = 0.0002904434158311974
TOLD = dict(mode=2, controlled_mass=1, encoder_cpr=16384, J=[PLANT["J"][0]], J_m_nom=PLANT["J_m"],
            k_t_nom=PLANT["k_t"], i_max=1.4165, sample_time=H, k_hat_start=PLANT["k"],
            B_hat_start=PLANT["B"], tau_coulomb_start=PLANT["tau_coulomb"],
            b_visc_start=PLANT["b_visc"], current_bandwidth_start=PLANT["current_bandwidth"],
            tau_load_start=PLANT["tau_load"][0])
#: what mode 0 identified on the drive (k 1.8 % above the plant's, the inertias as told)
IDENTIFIED = dict(TOLD, J=[0.00010925003629913851], J_m_nom=4.840477730387581e-06,
                  k_t_nom=0.01032441236074059, k_hat_start=0.43863853920937035,
                  B_hat_start=2.756667335993203e-06, tau_coulomb_start=4.724603639311094e-06,
                  b_visc_start=1.7421141039006137e-06, current_bandwidth_start=10157.764887192769,
                  tau_load_start=0.00017185740492797066)


def test_the_linear_prediction_is_the_whole_controllers_command_noise() -> None:
    """A frictionless linear plant with an ideal current loop and encoder; the controller
    (told the plant's truth, no dither, no integral hold, no fail-safe) reads the motor angle with a
    white noise of variance ``q^2/12`` added (through the velocity it integrates).  Once
    the move has ended, the command's rms over 3 s is the prediction within 6 % (the
    estimate's own sampling error is about 2 %)."""
    plant = dict(PLANT, tau_coulomb=0.0, b_visc=0.0, tau_load=(0.0,), encoder_cpr=0,
                 current_noise=0.0, current_bandwidth=0.0)
    par = dict(TOLD, tau_coulomb_start=0.0, b_visc_start=0.0, current_bandwidth_start=0.0,
               tau_load_start=0.0, dither=0.0, integral_hold=0.0, fail_safe=0)
    ctrl = SensorlessController(ControllerConfig.from_parameters(par))
    p = FlexibleDriveModel(DriveParameters(**plant))
    q = ctrl.cfg.drive.count
    rng = np.random.default_rng(7)
    n_prev, u, us, t_rest = 0.0, 0.0, [], None
    for k in range(round(9.0 / H)):
        n = float(rng.normal(0.0, q / math.sqrt(12.0)))
        o = ctrl.step(p.outputs.i_a, p.outputs.omega_m + (n - n_prev) / H)
        n_prev = n
        p.step(u, 0.0, H)
        u = o.i_ref
        if t_rest is None and ctrl.law is not None and k * H > ctrl.law.traj.t_end + 1.0:
            t_rest = k
        if t_rest is not None and k >= t_rest + round(3.0 / H):
            break
        if t_rest is not None:
            us.append(u)
    assert ctrl.phase == 4 and len(us) > 10000
    tuning = ctrl.observers.kalman.tuning
    K_pid, K, _ = law_gains(ctrl.cfg, ctrl.dm, ctrl.control_scales(ctrl.model))
    predicted = command_noise(ctrl.dm, ctrl.observers.kalman.L, K, K_pid, 1, q)
    measured = float(np.std(us))
    default = KalmanTuning(encoder_cpr=ctrl.cfg.drive.encoder_cpr).scaled(ctrl.control_scales(ctrl.model))
    assert tuning.w_dm < default.w_dm  # quieted
    assert measured == pytest.approx(predicted, rel=0.06), (measured, predicted)


@pytest.mark.slow
@pytest.mark.parametrize("rule", [True, False], ids=["rule", "without"])
def test_a_stiff_drive_whose_count_noise_clipped_the_command_ends_still(rule: bool,
                                                                       monkeypatch) -> None:
    """Without the rule the command's count noise, 0.4 ``i_max`` rms in the linear loop,
    clips it during the move and the fail-safe stops a runaway; with it, the loads end
    within 0.05 deg p-p and of the set-point, 10 s into control."""
    if not rule:
        monkeypatch.setattr(supervisor, "quiet_tuning", lambda dm, tuning, *a: (tuning, 0))
    # the linear loop's prediction for the tuning the controller runs with (mode 2: control
    # from the first step)
    first = SensorlessController(ControllerConfig.from_parameters(IDENTIFIED))
    first.step(0.0, 0.0)
    K_pid, K, _ = law_gains(first.cfg, first.dm, first.control_scales(first.model))
    rms = command_noise(first.dm, first.observers.kalman.L, K, K_pid, 1, first.cfg.drive.count)
    assert (rms <= COUNT_NOISE_COMMAND_SHARE * first.cfg.drive.i_max) == rule, rms
    pp, err, ctrl = supervised_rest(PLANT, IDENTIFIED, seconds=10.0)
    if rule:
        assert any("disturbance random walks" in n for n in ctrl.notes), ctrl.notes
        assert not ctrl.out.fault, ctrl.messages
        assert abs(err) <= 0.05 and pp <= 0.05, (err, pp)
    else:
        assert ctrl.out.fault and "runaway" in ctrl.messages[-1], ctrl.messages
