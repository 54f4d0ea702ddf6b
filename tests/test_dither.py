"""The dither at rest (sensorless.dither): its response model, its amplitude on the true
plant, its refusals, its state, and what it does for a drive with heavy friction.

Independent truths: the identified chain's own recursion checked with numpy's products
(the response the feedback must not see), the plant's true motor angle (the amplitude,
and its phase through a current loop),
and the same closed loop with the dither off (the friction case it exists for)."""
from __future__ import annotations

import json
import math
from typing import Any
from dataclasses import replace

import numpy as np
import pytest

from flexdrive_common.errors import ParameterError
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
from sensorless.config import ControllerConfig
from sensorless.current import pole
from sensorless.dither import HuntDetector, RestDither
from sensorless.model import DiscreteModel, IdentifiedModel
from sensorless.supervisor import SensorlessController

H = 1e-3
Q2000 = 2.0 * math.pi / 2000


def _model(p: DriveParameters) -> IdentifiedModel:
    return IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t)


@pytest.mark.parametrize("bandwidth", [0.0, 800.0])
def test_response_is_the_identified_chains_periodic_steady_state(bandwidth: float) -> None:
    """``x_d`` is a periodic solution of the identified chain driven by the dither
    through the current loop the observer's model runs on (none, or 800 rad/s):
    ``x_{n+1} = chain_phi x_n + chain_gam i_n``, ``i_n = a i_{n-1} + (1 - a) u_n``
    (:class:`~sensorless.current.CurrentLoopModel`'s recursion, run here from rest for
    100 periods to its steady state), over a whole period (checked with numpy's
    products, not the fixed-order solve it comes from), with no rigid drift (the
    momentum over a period is zero) and the motor at ``counts`` counts."""
    dm = DiscreteModel(_model(DriveParameters()), H, 100.0)
    a = pole(bandwidth, H)
    d = RestDither(dm, 2.0, 50.0, Q2000, t_start=0.0, t_ramp=0.0, current_pole=a)
    assert d.period == 20
    xs, us = [], []
    for k in range(-1, d.period + 1):
        us.append(d.step(k * H, k))
        xs.append(list(d.x_d))  # the state at t_{k+1}, before us[-1] acts
    X, U = np.array(xs), np.array(us)
    i_loop, currents = 0.0, []  # the loop's current over [t_{k+1}, t_{k+2}]
    for k in range(-100 * d.period, d.period + 1):
        i_loop = a * i_loop + (1.0 - a) * d.table_full[(k + 1) % d.period]
        currents.append(i_loop)
    I = np.array(currents[-len(us):])  # k = -1 .. period, as us
    if a == 0.0:
        np.testing.assert_array_equal(I, U)
    pred = X[:-1] @ dm.chain_phi.T + I[:-1, None] * dm.chain_gam[None, :]
    np.testing.assert_allclose(pred, X[1:], rtol=0, atol=1e-12 * np.abs(X).max())
    np.testing.assert_array_equal(X[0], X[d.period])  # periodic, bit for bit
    masses = np.array([dm.model.J_m, *dm.model.J])
    m = dm.m
    momentum = X[:d.period, m:] @ masses  # per sample; its mean is the rigid drift
    assert abs(float(np.sum(momentum))) < 1e-12 * float(np.abs(momentum).max())
    # the motor's amplitude: the fundamental through 20 samples
    ph = 2 * np.pi * np.arange(d.period) / d.period
    amp = 2 / d.period * abs(np.sum(X[:d.period, 0] * np.exp(-1j * ph)))
    assert amp == pytest.approx(2.0 * Q2000, rel=1e-9)


@pytest.mark.parametrize("bandwidth", [800.0, 300.0])
def test_the_response_follows_the_current_loop(bandwidth: float) -> None:
    """On the true plant with a current loop of ``bandwidth`` (no friction), the dither
    made through the loop's pole moves the motor by ``counts`` counts (the fundamental
    at 50 Hz, within 1 %) and its phase is within 10 deg of ``x_d``'s (what is left is the
    current's rise within a step, which the observer's held current does not model
    either); made as for an ideal loop, the motor lags ``x_d`` by more than 20 deg and
    moves 7-31 % less: the residual the feedback would answer at 50 Hz."""
    p = DriveParameters(current_bandwidth=bandwidth)
    dm = DiscreteModel(IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t,
                                       current_bandwidth=bandwidth), H, 100.0)
    got = {}
    for a in (0.0, pole(bandwidth, H)):
        d = RestDither(dm, 2.0, 50.0, Q2000, t_start=0.0, t_ramp=0.2, current_pole=a)
        plant = FlexibleDriveModel(p)
        u, x, xd = 0.0, [], []
        for i in range(3000):
            plant.step(u, 0.0, H)
            u = d.step(i * H, i)
            x.append(plant.x[0])  # the true motor angle at t_{i+1}
            xd.append(d.x_d[0])  # the response at t_{i+1}
        t = np.arange(1000)
        A = np.column_stack([np.ones_like(t), t, np.sin(2 * np.pi * t / d.period),
                             np.cos(2 * np.pi * t / d.period)])
        cx, cd = (np.linalg.lstsq(A, np.array(v[2000:]), rcond=None)[0] for v in (x, xd))
        got[a] = complex(cx[2], cx[3]) / complex(cd[2], cd[3])  # motor against x_d
    lagged, ideal = got[pole(bandwidth, H)], got[0.0]
    assert abs(lagged) == pytest.approx(1.0, abs=0.01)
    assert abs(math.degrees(np.angle(lagged))) < 10.0
    assert math.degrees(np.angle(ideal)) < -20.0 and abs(ideal) < 0.94


@pytest.mark.parametrize("k", [0.11, 0.25])
def test_the_motor_moves_by_the_counts_and_the_loads_do_not(k: float) -> None:
    """On the true plant (no friction, ideal current loop), the dither alone moves the
    motor by ``counts`` counts (the fundamental at 50 Hz, within 1 %), the first load by
    what its spring passes, ``k / (J_1 w^2 - k)`` of that (0.2-0.5 %, within 5 %), and the
    others by less than 1e-4 of it."""
    p = DriveParameters(k=k)
    d = RestDither(DiscreteModel(_model(p), H, 100.0), 2.0, 50.0, Q2000, t_start=0.0,
                   t_ramp=0.2)
    plant = FlexibleDriveModel(p)
    u, x = 0.0, []
    for i in range(3000):
        plant.step(u, 0.0, H)
        u = d.step(i * H, i)
        x.append(plant.x[:4].copy())  # the true angles, motor first
    x = np.array(x[2000:])
    t = np.arange(len(x))
    # least squares: a line (the rigid motion the ramp left) and the 50 Hz fundamental
    A = np.column_stack([np.ones_like(t), t, np.sin(2 * np.pi * t / d.period),
                         np.cos(2 * np.pi * t / d.period)])
    coef = np.linalg.lstsq(A, x, rcond=None)[0]
    amp = np.hypot(coef[2], coef[3])
    assert amp[0] == pytest.approx(2.0 * Q2000, rel=0.01)
    w2 = (2 * np.pi * 50.0) ** 2
    assert amp[1] == pytest.approx(amp[0] * k / (p.J[0] * w2 - k), rel=0.05)
    assert amp[2:].max() < 1e-4 * amp[0]


def test_refuses_a_frequency_the_chain_follows() -> None:
    dm = DiscreteModel(_model(DriveParameters()), H, 100.0)
    with pytest.raises(ParameterError, match="dither_freq"):
        RestDither(dm, 2.0, 10.0, Q2000, 0.0)
    with pytest.raises(ParameterError, match="dither_freq"):
        RestDither(dm, 2.0, 400.0, Q2000, 0.0)  # 2.5 steps a period
    with pytest.raises(ParameterError, match="dither"):
        ControllerConfig.from_parameters({"dither": -0.5})


@pytest.mark.parametrize("cpr,counts", [(1000, 2.0), (1414, 2.0), (1415, 1.5), (2000, 1.5),
                                        (3000, 1.75), (4000, 2.0),
                                        (6000, 1.75), (8000, 1.5), (20000, 1.5)])
def test_the_default_amplitude_follows_the_encoder(cpr: int, counts: float) -> None:
    """``dither`` -1 (the default) resolves to the amplitude measured for the encoder
    (``auto_dither_counts``' docstring; no friction identified), a given value to itself."""
    from sensorless.dither import dither_counts
    dm = DiscreteModel(_model(DriveParameters()), H, 100.0)
    cfg = ControllerConfig.from_parameters({"encoder_cpr": cpr})
    assert cfg.control.dither == -1.0 and dither_counts(cfg, dm) == counts
    assert dither_counts(ControllerConfig.from_parameters({"encoder_cpr": cpr, "dither": 3.0}), dm) == 3.0


@pytest.mark.parametrize("cpr,trigger", [(1000, 1.5), (1414, 1.5), (1415, 0.0), (2000, 0.0),
                                         (4000, 0.0), (5656, 0.0), (5657, 1.5), (8000, 1.5),
                                         (11313, 1.5), (11314, 0.0), (2 ** 20, 0.0), (0, 1.5)])
def test_the_default_trigger_follows_the_encoder(cpr: int, trigger: float) -> None:
    """``dither_trigger`` -1 (the default) resolves to the start measured for the encoder
    (``auto_dither_trigger``' docstring: from rest between the geometric means of 1000
    and 2000 and of 4000 and 8000 counts and from that of 8000 and 16384 on, the hunting
    trigger elsewhere); a given value to itself."""
    from sensorless.dither import dither_trigger
    cfg = ControllerConfig.from_parameters({"encoder_cpr": cpr})
    assert cfg.control.dither_trigger == -1.0 and dither_trigger(cfg) == trigger
    assert dither_trigger(ControllerConfig.from_parameters(
        {"encoder_cpr": cpr, "dither_trigger": 2.5})) == 2.5


@pytest.mark.parametrize("value", [-0.5, -2.0, math.nan])
def test_a_negative_trigger_other_than_auto_is_refused(value: float) -> None:
    with pytest.raises(ParameterError, match="dither_trigger"):
        ControllerConfig.from_parameters({"dither_trigger": value})


# Rigs drawn by benchmarks/random_rigs.py (seed 17), the controller told the inertias
# within 2 %, load 1 controlled, an 800 rad/s current loop.  Draw 133: 4000 counts, 2.35x
# the rig's Coulomb friction, a static load torque of -0.76 mN m.  Draw 160: 2000 counts,
# 1.6x the friction, -0.91 mN m.
RIG_17_133 = dict(k=0.2250462402101588, B=1.882526604417059e-05,
                  J=(0.0004712157245417903, 0.0005773989494896108, 0.0007022303299717124),
                  k_t=0.04139191469376421, J_m=1.8400361025864447e-05,
                  tau_coulomb=0.0004701766148500169, b_visc=9.57150091710769e-07,
                  tau_load=(0.0, 0.0, -0.0007579261237844773), encoder_cpr=4000,
                  current_noise=0.0014585157229666209, current_bandwidth=800.0, seed=719385413)
CTRL_17_133 = {"mode": 0, "controlled_mass": 1, "encoder_cpr": 4000,
               "J": [0.00047441483936680906, 0.0005731991231852437, 0.0007027489381148951]}
RIG_17_160 = dict(k=0.20497481190556474, B=7.627708699144258e-06,
                  J=(0.00048801726558375723, 0.0005046870216365874, 0.0005390833546043646),
                  k_t=0.04058377653732935, J_m=2.0528735461376323e-05,
                  tau_coulomb=0.00031895152577821186, b_visc=4.657061363480891e-06,
                  tau_load=(0.0, 0.0, -0.0009080024742949167), encoder_cpr=2000,
                  current_noise=0.0027191211320533896, current_bandwidth=800.0, seed=1727383912)
CTRL_17_160 = {"mode": 0, "controlled_mass": 1, "encoder_cpr": 2000,
               "J": [0.0004884497428922228, 0.0005044573774196633, 0.0005429060016719332]}


@pytest.mark.parametrize("rig,par,final_max", [(RIG_17_133, CTRL_17_133, 0.05),
                                               (RIG_17_160, CTRL_17_160, 0.1)],
                         ids=["4000 counts", "2000 counts"])
def test_a_coarse_encoders_drive_dithers_from_rest(rig: dict, par: dict, final_max: float) -> None:
    """On those rigs the motor sits toggling one count edge once arrived, so the hunting
    trigger (1.5 counts) never starts the dither, and the count noise's command shakes
    the loads over 0.05 deg p-p in the last second of 10 s of control.  With the
    default (at 2000 and 4000 counts the dither from rest) every load ends still and
    load 1 within the final-error target (0.05 deg; 0.1 at 2000 counts), on the plant's
    true angles."""
    from plain_loops import supervised_rest
    # (the hunting trigger's miss on these rigs was measured with the rig's unscaled
    # defaults; with the defaults carried to their told inertias, sensorless.scales, the
    # trigger happens to start the dither on them too: only the default is judged here)
    p2p, err, c = supervised_rest(rig, par)
    assert not c.out.fault, c.messages
    assert c.law.dithering and c.law.hunt is None
    assert p2p <= 0.05, p2p
    assert abs(err) <= final_max, err


@pytest.mark.parametrize("tau_c,dither,counts", [(6e-4, -1.0, 1.5), (9e-4, -1.0, 2.0),
                                                 (1e-3, 1.5, 1.5), (0.0, -1.0, 1.5),
                                                 (2e-3, -1.0, None), (5e-3, -1.0, None)])
def test_a_high_friction_raises_the_dither(tau_c: float, dither: float, counts: float | None) -> None:
    """At 8000 counts the default 1.5 counts stay where their torque (the dither current
    RestDither makes, times k_t) is at least 3x the identified Coulomb friction (0.75 mN m
    on the rig); where it is not, the amplitude is raised to at least 2 counts and until
    that torque is 3x the friction (None: above 2 counts, checked by the torque
    RestDither makes at the amplitude chosen); a given amplitude is kept."""
    from sensorless.dither import dither_counts
    p = DriveParameters()
    model = IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t, tau_coulomb=tau_c)
    dm = DiscreteModel(model, H, 100.0)
    cfg = ControllerConfig.from_parameters({"encoder_cpr": 8000, "dither": dither})
    q = 2.0 * math.pi / 8000
    torque = RestDither(dm, 1.5, 50.0, q, 0.0).amplitude * p.k_t
    assert (torque < 3.0 * tau_c) == (tau_c > 7.5e-4 and dither == -1.0) or dither != -1.0
    got = dither_counts(cfg, dm)
    if counts is not None:
        assert got == counts
    else:
        assert got > 2.0
        raised = RestDither(dm, got, 50.0, q, 0.0).amplitude * p.k_t
        assert raised == pytest.approx(3.0 * tau_c, rel=1e-12)


def test_the_periodic_response_is_solved_once_per_model(monkeypatch: pytest.MonkeyPatch) -> None:
    """The amplitude's choice and every dither made on one identified model share one
    solve of the periodic response (``dm.memo``), the same bits as a solve of their own;
    another model solves its own."""
    from sensorless import dither as dither_mod
    calls: list[int] = []
    solve = dither_mod._solve_periodic

    def counted(dm: DiscreteModel, n: int, a: float) -> tuple[np.ndarray, np.ndarray]:
        calls.append(n)
        return solve(dm, n, a)

    monkeypatch.setattr(dither_mod, "_solve_periodic", counted)
    p = DriveParameters()
    model = IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t, tau_coulomb=1e-3)
    dm = DiscreteModel(model, H, 100.0)
    cfg = ControllerConfig.from_parameters({"encoder_cpr": 8000})
    first = RestDither(dm, 1.5, 50.0, 2.0 * math.pi / 8000, 0.0)
    assert dither_mod.dither_counts(cfg, dm) > 2.0  # the friction's raise reads the response too
    again = RestDither(dm, 1.5, 50.0, 2.0 * math.pi / 8000, 0.0)
    assert calls == [20]
    assert again.response_full == first.response_full
    Xr, Xi = solve(dm, 20, 0.0)  # a solve of its own
    assert first.amplitude == 1.5 * (2.0 * math.pi / 8000) / math.hypot(float(Xr[0]), float(Xi[0]))
    RestDither(DiscreteModel(model, H, 100.0), 1.5, 50.0, 2.0 * math.pi / 8000, 0.0)
    assert calls == [20, 20]


#: 5x the rig's Coulomb friction (1 mN m), the rig's encoder and current noise
RIG = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=1e-3, b_visc=1e-5,
                      seed=5)


def _closed_loop(plant_p: DriveParameters, par: dict, T: float, save_at: float | None = None,
                 counts: bool = False) -> tuple[np.ndarray, list, SensorlessController, Any]:
    """Mode 2 on the true k, B (the friction 20 % low), controlling load 2 unless ``par``
    says otherwise; the true angles per step, the commands, the controller, and (at
    ``save_at`` s) the saved states, or with ``counts`` the plant's encoder count per
    step."""
    cfg = ControllerConfig.from_parameters({
        "mode": 2, "k_hat_start": plant_p.k, "B_hat_start": plant_p.B,
        "tau_coulomb_start": 0.8 * plant_p.tau_coulomb, "b_visc_start": plant_p.b_visc,
        "encoder_cpr": plant_p.encoder_cpr, **{"controlled_mass": 2, **par}})
    ctrl, plant = SensorlessController(cfg), FlexibleDriveModel(plant_p)
    u, th, us, saved, count = 0.0, [], [], {}, []
    for i in range(int(round(T / H))):
        if save_at is not None and i == int(round(save_at / H)):
            saved = json.loads(json.dumps({"c": ctrl.get_state(), "p": plant.get_state(), "u": u}))
        y = plant.outputs
        u_next = ctrl.step(y.i_a, y.omega_m).i_ref
        plant.step(u, 0.0, H)
        u = u_next
        th.append(plant.outputs.theta)
        us.append(u)
        if counts:
            count.append(plant.outputs.encoder_count)
    return np.array(th), us, ctrl, (count if counts else saved)


@pytest.mark.parametrize("seed,j", [(5, 1), (6, 3), (7, 2)])
def test_heavy_friction_needs_the_dither(seed: int, j: int) -> None:
    """5x the rig's friction, 6 s after a 2 s move (mode 2, the true chain, the friction
    identified 20 % low): still with the dither (<= 0.05 deg p-p on every load, the
    controlled one within 0.05 deg; 0.027-0.041 deg over loads 1-3 and seeds 5-7); the
    same loop without it is not: the motor's stick-slip keeps the loads 0.11-0.15 deg
    p-p."""
    ref = math.pi / 2
    p2p = {}
    rig = replace(RIG, seed=seed)
    for dither in (2.0, 0.0):
        th, _, ctrl, _ = _closed_loop(rig, {"dither": dither, "controlled_mass": j}, T=8.0)
        assert not ctrl.out.fault, ctrl.messages
        last = th[-1000:]
        p2p[dither] = math.degrees(float(np.ptp(last, axis=0).max()))
        if dither:
            assert abs(math.degrees(last[:, j - 1].mean() - ref)) <= 0.05
    assert p2p[2.0] <= 0.05, p2p
    assert p2p[0.0] > 0.05, p2p


def test_the_friction_takes_the_dithers_sign() -> None:
    """With the dither running, the compensated Coulomb friction takes the sign of the
    dither's own motor velocity over the step its command is held (5x the rig's
    friction, 8000 counts): that sign is that of the mean of the plant's true velocity
    at the step's ends in at least 90 % of the steps (96 % measured); the observer's
    predicted velocity, the sign it took before, in at most 80 % on the same run (69 %:
    it carries the count noise)."""
    cfg = ControllerConfig.from_parameters({
        "mode": 2, "k_hat_start": RIG.k, "B_hat_start": RIG.B,
        "tau_coulomb_start": 0.8 * RIG.tau_coulomb, "b_visc_start": RIG.b_visc,
        "encoder_cpr": RIG.encoder_cpr, "controlled_mass": 2})
    ctrl, plant = SensorlessController(cfg), FlexibleDriveModel(RIG)
    u, rows, omega = 0.0, [], [plant.outputs.omega_m_true]
    for _ in range(8000):
        y = plant.outputs
        u_next = ctrl.step(y.i_a, y.omega_m).i_ref
        law = ctrl.law
        if law is not None and getattr(law, "dithering", False):
            m = law.m
            rows.append((len(omega), law.tau_fric, ctrl.observers.kalman_est.x_next_list[m]))
        plant.step(u, 0.0, H)
        u = u_next
        omega.append(plant.outputs.omega_m_true)
    assert rows and rows[0][0] < 4500, "the dither did not start in time"
    t0 = rows[0][0] + 400  # past the ramp
    # sample k's command is held over [t_{k+1}, t_{k+2}]: omega[k + 1], omega[k + 2]
    sel = [(f, v, 0.5 * (omega[i] + omega[i + 1])) for i, f, v in rows if i >= t0 and i + 1 < len(omega)]
    assert len(sel) > 3000
    by_dither = np.mean([np.sign(f) == np.sign(w) for f, _, w in sel])
    by_observer = np.mean([np.sign(v) == np.sign(w) for _, v, w in sel])
    assert by_dither >= 0.90 and by_observer <= 0.80, (by_dither, by_observer)


def test_a_clip_in_two_periods_in_a_row_halves_the_dither() -> None:
    """``RestDither.watch``: a clip in one period alone keeps the amplitude (the feedback's
    noise peak meeting the dither's), clips in two periods in a row halve it (the
    command, its motor velocity and its response with it), and below half a count the
    dither is to stop."""
    dm = DiscreteModel(_model(DriveParameters()), H, 100.0)
    d = RestDither(dm, 2.0, 50.0, 2.0 * math.pi / 8000, 0.0)
    n = d.period
    full = [d.step(1.0, k) for k in range(n)]
    x_full, v_full = d.x_d, d.motor_velocity(1.0, n - 1)
    for k in range(n, 3 * n):  # a clip in the first of two periods only
        d.watch(k == n + 3, k)
    assert d.scale == 1.0
    for k in range(3 * n, 5 * n):  # a clip in each of two periods
        d.watch(k % n == 2, k)
    assert d.scale == 0.5 and d.running
    assert [d.step(1.0, k) for k in range(n)] == [0.5 * u for u in full]
    assert d.x_d == [0.5 * x for x in x_full] and d.motor_velocity(1.0, n - 1) == 0.5 * v_full
    for k in range(5 * n, 7 * n):  # clipping on: 0.5 counts, still running
        d.watch(True, k)
    assert d.scale == 0.25 and d.running
    for k in range(7 * n, 9 * n):  # 0.25 counts: to stop
        d.watch(True, k)
    assert d.scale == 0.125 and not d.running


def test_restored_mid_dither_continues_bit_for_bit() -> None:
    """Saved with the dither running (started by the hunting motor), restored into a
    fresh controller: the same commands bit for bit."""
    th, us, ctrl, saved = _closed_loop(RIG, {}, T=6.0, save_at=5.0)
    assert saved["c"]["law"]["dithering"] and ctrl.law.dither.t_start < 5.0
    cfg = ctrl.cfg
    ctrl = SensorlessController(cfg)
    ctrl.set_state(saved["c"])
    plant = FlexibleDriveModel(RIG)
    plant.set_state(saved["p"])
    u, again = saved["u"], []
    for _ in range(1000):
        y = plant.outputs
        u_next = ctrl.step(y.i_a, y.omega_m).i_ref
        plant.step(u, 0.0, H)
        u = u_next
        again.append(u)
    assert again == us[5000:]


def test_a_motor_that_sits_gets_no_dither() -> None:
    """The rig with its sensors and friction, each load in turn: where the motor does
    not hunt once arrived (without the dither, the plant's count, from 1 s after the
    rest, never spans two edges or more in three of six 0.25 s windows), the dither
    never starts and the commands are those of ``dither`` 0 bit for bit."""
    rig = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=5)
    sat = 0
    for j in (1, 2, 3):
        _, us0, ctrl0, counts = _closed_loop(rig, {"controlled_mass": j, "dither": 0.0}, T=10.0,
                                             counts=True)
        k0 = int(round((ctrl0.law.t_rest + 1.0) / H))
        wide = np.ptp(np.array(counts[k0:k0 + 28 * 250]).reshape(28, 250), axis=1) > 1
        if any(wide[max(0, i - 5):i + 1].sum() >= 3 for i in range(len(wide))):
            continue
        sat += 1
        _, us, ctrl, _ = _closed_loop(rig, {"controlled_mass": j}, T=10.0)
        assert not ctrl.law.dithering
        assert us == us0
    assert sat >= 2  # the property was checked, on most loads


def test_hunt_detector() -> None:
    """A count toggling one edge is sitting; one that spans 2 counts in two 0.25 s
    windows in a row hunts, from the end of the second; one wide window is not enough;
    nothing counts before ``t_from``."""
    q = Q2000
    def run(counts: list[int], t_from: float = 0.0) -> int | None:
        d = HuntDetector(q, 1.5, t_from, 250)
        for k, c in enumerate(counts):
            if d.step(k * H, k, c * q):
                return k
        return None
    toggle = [k % 2 for k in range(3000)]
    assert run(toggle) is None
    walk = [int(2.5 + 2.5 * math.sin(2 * math.pi * k / 200)) for k in range(3000)]
    assert run(walk) == 499  # the end of the second window
    once = toggle[:600] + [3] + toggle[601:]
    assert run(once) is None
    assert run(walk, t_from=1.0) == 1499  # windows [1000, 1250), [1250, 1500)


def test_hunt_detector_counts_recent_windows() -> None:
    """A motor that slips now and then (2 counts in every other 0.25 s window): never
    two windows in a row, but three of the last six, from the end of the fifth; a
    settling motor's two wide windows are not three."""
    q = Q2000
    toggle = [k % 2 for k in range(3000)]
    slips = [c + (2 if (k // 250) % 2 == 0 and k % 250 == 100 else 0) for k, c in enumerate(toggle)]

    def run(counts: list[int], windows: int, recent: int) -> int | None:
        d = HuntDetector(q, 1.5, 0.0, 250, windows, recent)
        for k, c in enumerate(counts):
            if d.step(k * H, k, c * q):
                return k
        return None
    assert run(slips, 2, 2) is None
    assert run(slips, 3, 6) == 5 * 250 - 1
    settling = [max(0, 5 - k // 100) + c for k, c in enumerate(toggle)]  # windows 1, 2 wide
    assert run(settling, 2, 2) == 499
    assert run(settling, 3, 6) is None
    with pytest.raises(ParameterError):
        HuntDetector(q, 1.5, 0.0, 250, 4, 3)


def test_period_mean() -> None:
    """The mean of the last n samples (all of them before n), against numpy's over the
    same window, through many periods; a restored state goes on the same."""
    from sensorless.dither import PeriodMean
    rng = np.random.default_rng(8)
    x = (2e-3 + 4e-4 * rng.standard_normal(1000)).tolist()
    pm = PeriodMean(20)
    got = [pm.add(v) for v in x[:500]]
    want = [float(np.mean(x[max(0, k - 19):k + 1])) for k in range(500)]
    assert np.max(np.abs(np.array(got) - want)) <= 1e-12 * 2e-3  # rounding; a wrong window: 1e-4
    twin = PeriodMean(20)
    twin.set_state(json.loads(json.dumps(pm.get_state())))
    assert [twin.add(v) for v in x[500:]] == [pm.add(v) for v in x[500:]]
    with pytest.raises(ParameterError):
        PeriodMean(0)


def test_tau_ext_reading_under_the_dither() -> None:
    """The rig holding load 3 (mode 2, the true chain), a 2 mN m torque step on the last
    load at 6 s, which starts the dither: over the last second the tau_ext_hat output is
    within 3 % of the plant's torque and ripples by less than 0.1 mN m, while the
    observer's own estimate ripples by more than 0.4 mN m (the dither's friction square
    wave on it)."""
    rig = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=15)
    cfg = ControllerConfig.from_parameters({
        "mode": 2, "k_hat_start": rig.k, "B_hat_start": rig.B,
        "tau_coulomb_start": 0.8 * rig.tau_coulomb, "encoder_cpr": 8000, "controlled_mass": 3})
    ctrl, plant = SensorlessController(cfg), FlexibleDriveModel(rig)
    u, out, raw = 0.0, [], []
    for i in range(int(round(12.0 / H))):
        y = plant.outputs
        o = ctrl.step(y.i_a, y.omega_m)
        plant.step(u, 2e-3 if i * H >= 6.0 else 0.0, H)
        u = o.i_ref
        if i * H >= 11.0:
            out.append(o.tau_ext_hat)
            raw.append(ctrl.observers.kalman_est.tau_ext)
    assert ctrl.law.dithering
    assert abs(np.mean(out) - 2e-3) <= 0.03 * 2e-3
    assert np.ptp(out) < 1e-4
    assert np.ptp(raw) > 4e-4
