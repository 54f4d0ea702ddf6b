"""The estimation-based controller in a plain Python closed loop with the plant, judged on
the plant's TRUE angles (never on the estimates).

Coupling as in the briefing: at step k the controller gets y_k, its command is applied
by the plant over the next step (one-step delay).  The identified model handed to the
controller is off like a real identification: k +0.5 %, k_t -0.5 % of the true one,
B unknown (0), Coulomb friction 20 % low, viscous friction 20 % high.
Targets (NOTES.md "Control"): the controlled load within 0.05 deg of a 90 deg set-point,
every load still (peak-to-peak <= 0.05 deg over the last second).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace

import numpy as np

from sensorless.config import FF_SHARE
import pytest

from flexdrive_common.errors import ParameterError
from sensorless.config import ControllerConfig
from sensorless.damped_pid import ControlOptions, DampedPid
from sensorless.feedforward import ChainFeedForward
from sensorless.kalman import KalmanChainObserver, KalmanTuning
from sensorless.laws import ControlStart
from sensorless.measurement import Measurement
from sensorless.model import DiscreteModel, IdentifiedModel
from sensorless.supervisor import SensorlessController
from sensorless.trajectories import MultiMove, SmoothMove, smoothstep
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

H = 1e-3
TARGET = math.radians(0.05)
REALISTIC = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=3)


def identified(p: DriveParameters) -> IdentifiedModel:
    """The controller's knowledge: nominal J_m, k and k_t slightly off, B unknown."""
    return IdentifiedModel(J_m=2.09e-5, J=p.J, k=p.k * 1.005, B=0.0, k_t=p.k_t * 0.995,
                           tau_coulomb=0.8 * p.tau_coulomb, b_visc=1.2 * p.b_visc)


def config(**par) -> ControllerConfig:
    """The controller's configuration from flat FMU parameter names."""
    return ControllerConfig.from_parameters(par)


@dataclass
class Run:
    theta: np.ndarray  # true angles per step, motor first (rad)
    u: np.ndarray
    tau_ext_hat: np.ndarray
    ctrl: DampedPid


def closed_loop(p: DriveParameters, model: IdentifiedModel, cfg: ControllerConfig,
                T: float, tau_ext=lambda t: 0.0, t_start: float = 0.0,
                pre_current=lambda t: 0.0, trajectory=None) -> Run:
    """Plant + measurement + Kalman observer + law 0 (the blocks the supervisor runs in
    control); before ``t_start`` an open-loop current ``pre_current`` drives the plant
    (e.g. an identification experiment) while the observer already runs."""
    plant = FlexibleDriveModel(p)
    tuning = KalmanTuning(encoder_cpr=p.encoder_cpr)
    dm = DiscreteModel(model, H, tuning.t_leak)
    obs = KalmanChainObserver(dm, tuning)
    meas = Measurement(cfg.measurement.g_dist, H)
    ctrl = None
    y = plant.outputs
    u_prev, fr_prev = 0.0, 0.0
    k0 = int(round(t_start / H))
    th, us, te = [], [], []
    for k in range(int(round(T / H))):
        s = meas.step(y.i_a, y.omega_m)
        t = s.t
        est = obs.step(s, u_prev, fr_prev)
        if k < k0:
            u, fr = pre_current(t + H), 0.0
        else:
            if ctrl is None:
                rigid = float(model.masses @ est.theta / model.masses.sum())
                ctrl = DampedPid(cfg, dm, ControlStart(t, t, s.theta_m, rigid))
                if trajectory is not None:
                    ctrl.traj = trajectory
            u = ctrl.step(t, est, s)
            fr = ctrl.known_torque()
        y = plant.step(u_prev, tau_ext(t), H)
        u_prev, fr_prev = u, fr
        th.append(np.r_[y.theta_m, y.theta])
        us.append(u)
        te.append(est.tau_ext)
    return Run(np.array(th), np.array(us), np.array(te), ctrl)


def setpoint_metrics(run: Run, j: int, ref: float) -> tuple[float, float, float, float]:
    """(final error, worst load p2p over the last second, settling time to 0.05 deg,
    overshoot), angles in rad, time in s."""
    th = run.theta
    err = th[-1, j] - ref
    p2p = float(np.ptp(th[-1000:, 1:], axis=0).max())
    outside = np.nonzero(np.abs(th[:, j] - ref) > TARGET)[0]
    settle = (outside[-1] + 2) * H if len(outside) else 0.0
    overshoot = float(max(0.0, np.max((th[:, j] - ref) * math.copysign(1.0, ref))))
    return float(err), p2p, settle, overshoot


# ------------------------------------------------------------------ set-points
@pytest.mark.parametrize("bandwidth", [0.0, 2000.0])
@pytest.mark.parametrize("j", [1, 2, 3])
def test_setpoint_realistic(j: int, bandwidth: float) -> None:
    p = replace(REALISTIC, current_bandwidth=bandwidth)
    cfg = config(controlled_mass=j, theta_ref=math.pi / 2, trajectory_time=2.0)
    run = closed_loop(p, identified(p), cfg, T=8.0)
    err, p2p, settle, overshoot = setpoint_metrics(run, j, math.pi / 2)
    assert abs(err) <= TARGET, math.degrees(err)
    assert p2p <= TARGET, math.degrees(p2p)
    assert settle < 8.0 - 1.0
    assert np.abs(run.u).max() <= cfg.drive.i_max


NON_DEFAULT = {
    "k=0.12": dict(k=0.12),
    "k=0.22": dict(k=0.22),
    "J3=9.3e-4": dict(J=(5.15299e-4, 5.15299e-4, 9.3e-4)),
    "kt+5%,Jm+10%": dict(k_t=0.0406 * 1.05, J_m=2.09e-5 * 1.1),
    "B x3": dict(B=3 * 8.82e-6),
}


@pytest.mark.parametrize("name,plant", list(NON_DEFAULT.items()))
def test_setpoint_non_default_plants(name: str, plant: dict) -> None:
    p = replace(REALISTIC, seed=5, **plant)
    j = 1 + list(NON_DEFAULT).index(name) % 3
    cfg = config(controlled_mass=j, theta_ref=math.pi / 2, trajectory_time=2.0)
    run = closed_loop(p, identified(p), cfg, T=8.0)
    err, p2p, _, _ = setpoint_metrics(run, j, math.pi / 2)
    assert abs(err) <= TARGET, math.degrees(err)
    assert p2p <= TARGET, math.degrees(p2p)


@pytest.mark.parametrize("j", [1, 2, 3])
def test_setpoint_heavy_friction(j: int) -> None:
    """5x the rig's Coulomb friction (1 mN m): the loads end still on target.  Without
    the dither at rest (``dither`` 0) the motor's stick-slip kept them 0.14 deg p-p."""
    p = replace(REALISTIC, seed=5, tau_coulomb=1e-3, b_visc=1e-5)
    cfg = config(controlled_mass=j, theta_ref=math.pi / 2, trajectory_time=2.0)
    run = closed_loop(p, identified(p), cfg, T=8.0)
    err, p2p, _, _ = setpoint_metrics(run, j, math.pi / 2)
    assert abs(err) <= TARGET, math.degrees(err)
    assert p2p <= TARGET, math.degrees(p2p)


def test_start_later_from_ringing_state() -> None:
    """Control starts at 2 s after an open-loop excitation left the chain moving and
    ringing; the move starts from the estimate and ends on target."""
    p = REALISTIC
    cfg = config(controlled_mass=3, theta_ref=math.pi / 2, trajectory_time=2.0)
    pre = lambda t: 0.03 * math.sin(2 * math.pi * 3.0 * t) + 0.01 * math.sin(17.0 * t)
    run = closed_loop(p, identified(p), cfg, T=9.0, t_start=2.0, pre_current=pre)
    th = run.theta
    assert np.ptp(th[1000:2000, 1:], axis=0).max() > math.radians(1.0)  # really ringing
    err, p2p, _, _ = setpoint_metrics(run, 3, math.pi / 2)
    assert abs(err) <= TARGET and p2p <= TARGET, (math.degrees(err), math.degrees(p2p))


# ------------------------------------------------------------------ tracking, Fig. 10
def test_tracking_with_feedforward() -> None:
    p = REALISTIC
    model = identified(p)
    traj = MultiMove(0.0, [(0.5, 1.5, 1.0), (2.5, 1.0, -0.5), (4.0, 1.5, 0.8)], r=8)
    cfg = config(controlled_mass=3)
    run = closed_loop(p, model, cfg, T=6.0, trajectory=traj)
    ff = ChainFeedForward(model)
    ref = np.array([ff(traj.derivatives((k + 1) * H, ff.n_derivs - 1))[0][3]
                    for k in range(len(run.theta))])
    e = run.theta[:, 3] - ref
    rms, peak = float(np.sqrt(np.mean(e ** 2))), float(np.abs(e).max())
    # Measured 0.047 deg RMS, 0.13 deg peak on moves of up to 57 deg (feed-forward off:
    # 1.1 deg RMS, 3.0 deg peak).
    assert math.degrees(rms) < 0.1
    assert math.degrees(peak) < 0.3


def test_feedforward_inverts_the_chain() -> None:
    """The feed-forward torque, held over each step, drives the exact chain along the
    reference state (B > 0 included through the series)."""
    from flexdrive_common.chain import chain_state_space, zoh
    p = DriveParameters()
    model = IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t)
    ff = ChainFeedForward(model)
    traj = SmoothMove(0.0, math.pi / 2, 0.0, 2.0, 8)
    A, G = chain_state_space(p.J_m, p.J, p.k, p.B)
    Phi, Gam = zoh(A, G[:, :1], H)
    x = np.zeros(8)
    worst = 0.0
    for k in range(2500):
        xr, _ = ff(traj.derivatives(k * H, ff.n_derivs - 1))
        worst = max(worst, float(np.abs(x[:4] - xr[:4]).max()))
        _, tau = ff(traj.derivatives((k + 0.5) * H, ff.n_derivs - 1))
        x = Phi @ x + Gam[:, 0] * tau
    assert worst < 1e-5  # rad, along a 90 deg move
    assert np.abs(x[:4] - math.pi / 2).max() < 1e-8 and np.abs(x[4:]).max() < 1e-7


def test_smoothstep_derivatives_vanish() -> None:
    s = smoothstep(4)
    assert s(0.0) == 0.0 and abs(s(1.0) - 1.0) < 1e-12
    d = s
    for _ in range(4):
        d = d.deriv()
        assert abs(d(0.0)) < 1e-12 and abs(d(1.0)) < 1e-9


# ------------------------------------------------------------------ external torque
def _external_run() -> tuple[Run, float]:
    p = REALISTIC
    cfg = config(controlled_mass=3, theta_ref=math.pi / 2, trajectory_time=2.0)
    tau = 0.005  # N m on the last load from t = 4 s: 1.8 deg deflection per joint
    return closed_loop(p, identified(p), cfg, T=9.0,
                       tau_ext=lambda t: tau if t >= 4.0 else 0.0), tau


def test_external_torque_estimate() -> None:
    run, tau = _external_run()
    te = run.tau_ext_hat
    before, after = te[3000:3990].mean(), te[-1000:].mean()
    # A static torque held in the motor's friction cannot be told from a load torque by
    # the motor angle (NOTES.md): the estimate is good to the friction level, 0.2 mN m.
    tau_c = REALISTIC.tau_coulomb
    assert abs(before) < 2 * tau_c, before
    assert abs(after - tau) < 0.1 * tau + tau_c, after
    assert abs((after - before) - tau) < 0.1 * tau, (before, after)


@pytest.mark.xfail(reason="known weakness: 5 s after a 5 mN m step load 3 is still 0.1 deg "
                          "off (the integral's pace; still within 0.02 deg p-p); 10 s after "
                          "a 2.5 mN m step it is within 0.04 deg (scenario torque_steps)",
                   strict=True)
def test_external_torque_rejection() -> None:
    run, _ = _external_run()
    err, p2p, _, _ = setpoint_metrics(run, 3, math.pi / 2)
    assert abs(err) <= TARGET and p2p <= TARGET, (math.degrees(err), math.degrees(p2p))


# ------------------------------------------------------------------ state, validation
def test_model_and_config_must_agree() -> None:
    model = IdentifiedModel(J_m=2.09e-5, J=(5e-4, 5e-4), k=0.16, B=0.0, k_t=0.04)
    with pytest.raises(ParameterError, match="differ in n"):
        DampedPid(ControllerConfig(), DiscreteModel(model, H, 100.0), ControlStart(0, 0, 0, 0))


def test_current_limit_holds_and_the_move_is_stretched() -> None:
    """With a current limit far below what a 2 s move of 90 deg needs without
    stretching, the command stays within +-i_max, the move is stretched instead of
    running away (its feed-forward takes the share of i_max it is given), and load 3
    still ends within 0.05 deg, still.  (The gains are the rig's carried to this drive's
    current limit, sensorless.scales: they no longer drive it into the limit.)"""
    plant = FlexibleDriveModel(DriveParameters(encoder_cpr=8000, current_noise=2e-3,
                                               tau_coulomb=2e-4, seed=3))
    i_max = 0.1
    # mode 2 with the friction an identification finds (the law compensates it)
    ctrl = SensorlessController(config(mode=2, i_max=i_max, trajectory_time=0.0,
                                       tau_coulomb_start=1.85e-4))
    u, y, cmds, th = 0.0, plant.outputs, [], []
    for _ in range(15000):
        u_next = ctrl.step(y.i_a, y.omega_m).i_ref
        y = plant.step(u, 0.0, 1e-3)
        u = u_next
        cmds.append(u_next)
        th.append(y.theta.copy())
    cmds, th = np.array(cmds), np.degrees(np.array(th))
    assert np.max(np.abs(cmds)) <= i_max + 1e-12
    assert np.max(np.abs(cmds)) > 0.9 * FF_SHARE * i_max       # the stretched move's budget
    assert ctrl.law.traj.T > 2.0                              # the move was stretched
    assert abs(th[-1000:, 2].mean() - 90.0) < 0.05
    assert np.ptp(th[-1000:], axis=0).max() < 0.05
    assert th[:, 2].max() - 90.0 < 1.0                        # no windup overshoot


def test_sine_trajectory_beyond_the_current_limit_is_refused() -> None:
    """A sine trajectory whose feed-forward alone needs more than half of i_max is
    refused at initialisation, naming trajectory_freq and the current it needs."""
    with pytest.raises(ParameterError, match="trajectory_freq = 20.*needs 8.23 A"):
        config(trajectory=2, theta_ref=0.5, trajectory_freq=20.0)


@pytest.mark.parametrize("trajectory", [1, 2])
def test_state_restore_with_custom_trajectory_is_bit_exact(trajectory: int) -> None:
    """The Fig. 10 trajectories are part of the law's state: in mode 0, save mid-move,
    run on, restore (through JSON) into a fresh instance (which has not identified
    yet), rerun: the same commands bit for bit."""
    cfg = config(mode=0, trajectory=trajectory, theta_ref=0.5, trajectory_freq=4.0)
    params = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=5)
    plant, ctrl = FlexibleDriveModel(params), SensorlessController(cfg)

    def run(n: int, u: float) -> tuple[list[float], float]:
        out = []
        for _ in range(n):
            y = plant.outputs
            u_next = ctrl.step(y.i_a, y.omega_m).i_ref
            plant.step(u, 0.0, 1e-3)
            u = u_next
            out.append(u_next)
        return out, u

    _, u = run(35500, 0.0)  # the experiments (about 34 s), then 1.5 s of the trajectory
    assert ctrl.out.phase == 4
    saved = json.loads(json.dumps((ctrl.get_state(), plant.get_state(), u)))
    first, _ = run(1000, u)
    ctrl = SensorlessController(cfg)  # a fresh instance, as an FMU restore may be
    ctrl.set_state(saved[0])
    plant.set_state(saved[1])
    second, _ = run(1000, saved[2])
    assert first == second


# ------------------------------------------------------------------ gains (law 0)
RIGID_J = 2.09e-5 + sum(DriveParameters().J)  # motor plus loads, kg m^2
#: A rigid-body PID by pole placement, J s^3 + k_t (kd s^2 + kp s + ki) = J (s + 3)^3:
#: the base the test varies one gain of at a time.
WB = 3.0
BASE_GAINS = dict(kp=3 * RIGID_J * WB ** 2 / 0.0406, ki=RIGID_J * WB ** 3 / 0.0406,
                  kd=3 * RIGID_J * WB / 0.0406)


def step_response(gains: dict, ref: float = 0.05, T: float = 6.0, tau_ext: float = 0.0
                  ) -> tuple[float, float, float]:
    """Law 0 with the given PID gains on load 3, a step of ``ref`` (rad) without
    feed-forward (the PID alone moves the rigid body), ideal sensors and an exact model,
    a constant torque ``tau_ext`` (N m) on the last load.  Returns (10-90 % rise time s,
    overshoot as a share of the step, final error rad) of the TRUE angle."""
    p = DriveParameters()
    model = IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t)
    cfg = config(mode=2, controlled_mass=3, theta_ref=ref, encoder_cpr=0, **gains)
    tuning = KalmanTuning(encoder_cpr=0)
    dm = DiscreteModel(model, H, tuning.t_leak)
    obs, meas = KalmanChainObserver(dm, tuning), Measurement(100.0, H)
    law = DampedPid(cfg, dm, ControlStart(0.0, 0.0, 0.0, 0.0), ControlOptions(feedforward=False))
    law.traj = SmoothMove(0.0, ref, 0.0, 0.0, law.r)
    plant = FlexibleDriveModel(p)
    y, u_prev, fr, th = plant.outputs, 0.0, 0.0, []
    for _ in range(int(round(T / H))):
        s = meas.step(y.i_a, y.omega_m)
        u = law.step(s.t, obs.step(s, u_prev, fr), s)
        fr = law.known_torque()
        y = plant.step(u_prev, tau_ext, H)
        u_prev = u
        th.append(y.theta[2])
    th = np.array(th)
    rise = (np.argmax(th >= 0.9 * ref) - np.argmax(th >= 0.1 * ref)) * H
    return float(rise), float((th.max() - ref) / ref), float(th[-1] - ref)


def test_kp_ki_kd_do_what_their_names_say() -> None:
    """kp, ki, kd (A/rad, A/(rad s), A s/rad) are the PID's gains on the controlled
    load's estimated error, and the damping is designed around them: a larger kp rises
    faster, a larger kd overshoots less (a smaller one more), ki removes the static error
    that a load torque leaves without it."""
    rise, over, final = step_response(BASE_GAINS)
    assert abs(final) < 1e-3 * 0.05
    assert step_response({**BASE_GAINS, "kp": 2 * BASE_GAINS["kp"]})[0] < 0.8 * rise
    assert step_response({**BASE_GAINS, "kd": 1.5 * BASE_GAINS["kd"]})[1] < over
    assert step_response({**BASE_GAINS, "kd": 0.7 * BASE_GAINS["kd"]})[1] > over
    with_i = step_response(BASE_GAINS, tau_ext=1e-3)[2]
    without_i = step_response({**BASE_GAINS, "ki": 0.0}, tau_ext=1e-3)[2]
    assert abs(without_i) > 10 * abs(with_i), (with_i, without_i)


def test_gains_in_use_are_reported_and_unstable_gains_refused() -> None:
    """kp_used, ki_used, kd_used are the given gains; all three 0 gives the product's
    tuning (non-zero gains reported); gains no damping can stabilise are a fault at the
    start of control, not a runaway."""
    ctrl = SensorlessController(config(mode=2, **BASE_GAINS))
    out = ctrl.step(0.0, 0.0)
    assert (out.kp_used, out.ki_used, out.kd_used) == tuple(BASE_GAINS[g] for g in ("kp", "ki", "kd"))
    own = SensorlessController(config(mode=2)).step(0.0, 0.0)
    assert own.kp_used > 0 and own.ki_used > 0 and own.kd_used > 0
    bad = SensorlessController(config(mode=2, fault_reaction=0,
                                      **{**BASE_GAINS, "kd": 4 * BASE_GAINS["kd"]}))
    out = bad.step(0.0, 0.0)
    assert out.fault and out.phase == 9 and out.i_ref == 0.0
    assert any("control design" in m and "unstable" in m for m in bad.messages), bad.messages
