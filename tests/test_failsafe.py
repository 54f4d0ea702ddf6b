"""The fail-safe (sensorless.monitor) on plants the controller's model does not fit,
judged on what the controller commands and on the plant's TRUE angles.

A mismatched plant is either controlled (the controlled load within 1 deg of its
set-point and every load still) or stopped by the fail-safe: ``fault`` true, phase 9,
``i_ref`` 0 from then on (``fault_reaction`` 0 here; the hold is in
tests/test_fault_reaction.py), the check named in the log; never is the command at the
current limit for more than 1 s in a row.  The nominal rig never faults.
"""
from __future__ import annotations

import math
import re

import numpy as np
import pytest

from sensorless.config import ControllerConfig
from sensorless.estimates import ChainEstimate
from sensorless.model import IdentifiedModel
from sensorless.monitor import FaultDetected, check_identification
from sensorless.supervisor import P_FAULT, SensorlessController
from plant_models.flexible_drive_model import DEFAULT_J, DriveParameters, FlexibleDriveModel

H = 1e-3
REAL = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=11)
MISMATCHED = {  # the plant's truth; the controller is told the rig (mode 2 start values)
    "k 0.06": dict(k=0.06),
    "k 0.1": dict(k=0.1),
    "k 0.22": dict(k=0.22),
    "J3 x3": dict(J=(DEFAULT_J[0], DEFAULT_J[1], 3 * DEFAULT_J[2])),
    "J3 x1.5": dict(J=(DEFAULT_J[0], DEFAULT_J[1], 1.5 * DEFAULT_J[2])),
    "nominal": {},
}


#: mode 2's start values: the rig's stiffness and damping, and the friction an
#: identification of the rig finds (experiment 1: 0.185 mN m for the true 0.2)
START = {"mode": 2, "k_hat_start": 0.1627, "tau_coulomb_start": 1.85e-4}


def run(plant: dict, T: float = 15.0, **par) -> tuple[np.ndarray, np.ndarray, list[str], SensorlessController]:
    """Mode 2 on load 3 (90 deg), returns (commands A, true angles rad, log, controller)."""
    return closed_loop({**START, **par}, plant, T)


def closed_loop(parameters: dict, plant: dict, T: float
                ) -> tuple[np.ndarray, np.ndarray, list[str], SensorlessController]:
    """The controller of these FMU ``parameters`` on the rig changed by ``plant`` for
    ``T`` s; returns (commands A, true load angles rad, log, controller)."""
    us, th, _, log, ctrl = closed_loop_phases(parameters, plant, T)
    return us, th[:, 1:], log, ctrl


def closed_loop_phases(parameters: dict, plant: dict, T: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str], SensorlessController]:
    """:func:`closed_loop` with the motor's true angle first in the angles (rad) and the
    phase of every step."""
    ctrl = SensorlessController(ControllerConfig.from_parameters(parameters))
    p = FlexibleDriveModel(DriveParameters(**{**REAL, **plant}))
    y, u, us, th, ph, log = p.outputs, 0.0, [], [], [], []
    for _ in range(int(round(T / H))):
        o = ctrl.step(y.i_a, y.omega_m)
        log += ctrl.messages
        ctrl.messages.clear()
        y = p.step(u, 0.0, H)
        u = o.i_ref
        us.append(u)
        th.append(np.r_[y.theta_m, y.theta])
        ph.append(o.phase)
    return np.array(us), np.array(th), np.array(ph), log, ctrl


def longest_at_limit(u: np.ndarray, i_max: float = 2.0) -> float:
    """Longest time (s) the command sits at one current limit in a row."""
    best = run_ = 0
    prev = 0.0
    for v in u:
        s = math.copysign(1.0, v) if abs(v) >= i_max * (1 - 1e-9) else 0.0
        run_ = run_ + 1 if s != 0.0 and s == prev else (1 if s else 0)
        prev = s
        best = max(best, run_)
    return best * H


@pytest.mark.parametrize("name", list(MISMATCHED))
def test_mismatched_plant_controlled_or_stopped(name: str) -> None:
    """Controlled (within 1 deg, still) or stopped, never 1 s at the limit; 20 s: with
    the told k 63 % above the plant's (k 0.1) the loop diverges slowly (the loads
    swing 0.7 deg at 6 s, 8 deg at 14 s) and the fail-safe stops it at 9.7 s (the
    ``prediction`` check, the loads then 2.7 deg p-p; "not still" came at 14 s)."""
    u, th, log, ctrl = run(MISMATCHED[name], T=20.0, fault_reaction=0)
    assert longest_at_limit(u) <= 1.0
    if ctrl.out.fault:
        assert ctrl.out.phase == P_FAULT
        k = int(np.argmax(u == 0.0) if np.all(u[np.argmax(u == 0.0):] == 0.0) else len(u))
        assert np.all(u[k:] == 0.0) and k < len(u)
        assert len(log) == 1 and "fault at t =" in log[0] and "stopped itself" in log[0], log
        assert any(c in log[0] for c in ("current limit", "runaway", "not still", "innovation",
                                         "prediction"))
    else:
        err = math.degrees(th[-1, 2] - math.pi / 2)
        p2p = math.degrees(np.ptp(th[-1000:], axis=0).max())
        assert abs(err) <= 1.0 and p2p <= 0.05, (err, p2p)
    if name in ("nominal", "J3 x1.5"):  # robust margins: controlled, no fault
        assert not ctrl.out.fault, log
    if name == "k 0.06":  # one of the cases that ran away (J3 x3 is now controlled)
        assert ctrl.out.fault, "a plant 2.7x softer was not stopped"


@pytest.mark.parametrize("bandwidth", [130.0, 120.0])
def test_slow_current_loop_controlled_or_stopped(bandwidth: float) -> None:
    """The lowest current-loop bandwidth the controller tolerates (README, fmu_src/README):
    at 130 rad/s every target holds (k_hat 0.5 %, 0.05 deg, 0.05 deg p-p, 10 s into
    control); at 120 rad/s (k_hat 0.9 % off) the control phase cannot: the fail-safe
    stops it on the current limit and releases the motor (``fault_reaction`` 0), never 1 s
    at the limit.  (Before the observer and the
    law's prediction followed the current's rise within the step: 175 and 140 rad/s.)"""
    # mode 0: both experiments, then control of load 3 at 90 deg
    u, th, log, ctrl = closed_loop({"mode": 0, "controlled_mass": 3, "theta_ref": math.pi / 2,
                                    "fault_reaction": 0},
                                   {"current_bandwidth": bandwidth}, 44.0)
    assert longest_at_limit(u) <= 1.0
    if bandwidth == 130.0:
        assert abs(ctrl.out.k_hat / 0.1627 - 1) <= 0.005, ctrl.out.k_hat
        assert not ctrl.out.fault, log
        err = math.degrees(th[-1000:, 2].mean() - math.pi / 2)
        p2p = math.degrees(np.ptp(th[-1000:], axis=0).max())
        assert abs(err) <= 0.05 and p2p <= 0.05, (err, p2p)
    else:
        assert ctrl.out.fault and ctrl.out.phase == P_FAULT
        assert len(log) == 1 and "current limit" in log[0], log
        t_fault = float(re.search(r"fault at t = ([0-9.]+) s", log[0]).group(1))
        assert t_fault > 34.0  # in control, after the identification
        assert np.all(u[int(round(t_fault / H)) + 1:] == 0.0)


def test_the_paper_law_on_load_3_is_stopped() -> None:
    """Eq. 22 on the non-collocated load 3 rings up; the fail-safe stops it (the
    command at the limit more than half of a second), without it it saturates on."""
    gains = dict(control_law=1, observer=1, kp=0.658, ki=0.263, kd=0.230)
    u, _, log, ctrl = run({}, T=6.0, **gains)
    assert ctrl.out.fault and "current limit" in log[0]
    u0, *_ = run({}, T=6.0, fail_safe=0, **gains)
    assert np.mean(np.abs(u0) >= 2.0 - 1e-9) > 0.5  # what it stops


def _chain(**kw) -> ChainEstimate:
    base = dict(k_hat=0.1627, k_ci=1e-4, B_hat=8.8e-6, B_ci=1e-5, torque_scale=1.0,
                torque_scale_ci=1e-3, k_t_hat=0.0406, k_hat_paper=0.16, k_ci_paper=1e-3,
                B_hat_paper=0.0, B_ci_paper=0.0, k_hat_paper_raw=0.1, gamma=1.61,
                lines=(1.0,), rms_residual=1e-5)
    return ChainEstimate(**{**base, **kw})


@pytest.mark.parametrize("bad, check", [
    (dict(k_ci=0.02), "interval"), (dict(torque_scale=0.5), "torque scale"),
    (dict(k_hat=-0.1), "not a stiffness")])
def test_identification_outside_physical_sense_is_refused(bad: dict, check: str) -> None:
    model = IdentifiedModel(J_m=2.09e-5, J=DEFAULT_J, k=0.1627, B=0.0, k_t=0.0406)
    check_identification(_chain(), model, 5.0)  # the rig's: accepted
    with pytest.raises(FaultDetected, match=check):
        check_identification(_chain(**bad), model, 5.0)
    soft = IdentifiedModel(J_m=2.09e-5, J=DEFAULT_J, k=0.01, B=0.0, k_t=0.0406)
    with pytest.raises(FaultDetected, match="first mode"):  # 5 rad/s > 0.6 x 4.2 rad/s
        check_identification(_chain(k_hat=0.01, k_ci=1e-5), soft, 5.0)


def test_a_band_beyond_the_sample_rate_is_refused_or_never_placed(monkeypatch) -> None:
    """A band whose top line the sample time cannot carry (f_init 700 rad/s at 1 ms: 9
    samples a period for 5 lines): given, it is refused at initialisation, naming f_init.
    Placed by the chain (f_init -1, a band walking up on a chain too stiff to see, as on
    the widened random drives), it moves at most two octaves a run and never past the
    highest band the multi-sine can carry at this sample time (the MultiSine refuses
    the next grid point: the independent check)."""
    from flexdrive_common.errors import ParameterError
    from sensorless import supervisor
    from sensorless.excitation import MultiSine
    from sensorless.experiments import BAND_STEPS_PER_OCTAVE, highest_band

    with pytest.raises(ParameterError, match="f_init = 700.*samples per period"):
        SensorlessController(ControllerConfig.from_parameters({"f_init": 700.0}))
    h = 1e-3
    top = highest_band(5.0, h)
    MultiSine(top, h, 5, 0.01)  # carried
    with pytest.raises(ParameterError, match="samples per period"):
        MultiSine(top * 2.0 ** (1.0 / BAND_STEPS_PER_OCTAVE), h, 5, 0.01)
    monkeypatch.setattr(supervisor, "band_stands", lambda f, w1: False)
    monkeypatch.setattr(supervisor, "band_for", lambda w1: 700.0)
    us, th, log, ctrl = closed_loop({}, {}, 36.0)
    assert any("again at f_init = 4 rad/s" in m for m in ctrl.notes), ctrl.notes
    assert not any("samples per period" in m for m in log), log
