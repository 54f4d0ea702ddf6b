"""The paper's recursive flexible-motion estimate (Sec. 3.1, Eq. 16-20) against ground truth.

Truth is independent of the observer: the exact chain (flexdrive_common.chain) for the
transfer functions, the plant model's ground-truth angles for the closed-loop runs, and
scipy.signal.lsim (its own first-order-hold simulation) for the known lag
``F_i L`` that the estimate is designed to carry.

Forcing (paper Fig. 7: "energy at the resonances"): a multi-sine current on a 4 s period,
lines 4.7..34.6 rad/s (both modes that move the loads, 16.8 and 30.2 rad/s), with a PD on
the count angle keeping the motor bounded, in the project's one-step-delay loop.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.signal import lsim

from flexdrive_common.chain import chain_state_space
from flexdrive_common.errors import ParameterError
from sensorless.measurement import CountAngle, FirstOrderLag, ReflectedTorqueObserver
from sensorless.model import IdentifiedModel
from sensorless.recursive import RecursiveChainObserver
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

H = 1e-3
G_DIST = G_LPF = 100.0
N_STEPS = 12000
SKIP = 4000  # first 4 s: start-up transient of the PD loop
W0 = 2.0 * math.pi / 4.0
LINES = np.arange(3, 23) * W0  # 4.7 .. 34.6 rad/s
W_MAX = float(LINES[-1])

IDEAL = DriveParameters(seed=3)
REALISTIC = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=3)


def _model(p: DriveParameters) -> IdentifiedModel:
    return IdentifiedModel(J_m=p.J_m, J=p.J, k=p.k, B=p.B, k_t=p.k_t, tau_coulomb=p.tau_coulomb)


def _run(p: DriveParameters) -> dict[str, np.ndarray]:
    """Closed loop (one-step delay) of plant, DOB, count angle and the observer."""
    plant = FlexibleDriveModel(p)
    dob = ReflectedTorqueObserver(p.J_m, p.k_t, G_DIST, H)
    angle = CountAngle()
    vel_lag = FirstOrderLag(G_DIST, H)  # the DOB's own lag of omega_m (for the error budget)
    obs = RecursiveChainObserver(_model(p), G_DIST, G_LPF, H)
    rng = np.random.default_rng(1)
    phase = rng.uniform(0.0, 2.0 * math.pi, len(LINES))
    amp = 0.15 * math.sqrt(2.0 / len(LINES))  # 0.15 A RMS
    y = plant.outputs
    u_prev = 0.0
    rec: dict[str, list] = {key: [] for key in
                            ("est", "west", "th", "w", "thm", "thc", "wm", "wmt", "tau", "tauhat", "lw")}
    for k in range(N_STEPS):
        t = k * H
        thc = angle.step(y.omega_m, H)
        tau_f = p.tau_coulomb * math.copysign(1.0, y.omega_m) if y.omega_m != 0.0 else 0.0
        tau_hat = dob.step(y.i_a, y.omega_m, tau_f)
        rec["est"].append(obs.step(tau_hat, thc, y.omega_m).copy())
        rec["west"].append(obs.omega_hat.copy())
        rec["lw"].append(vel_lag.step(y.omega_m))
        for key, v in (("th", y.theta.copy()), ("w", y.omega.copy()), ("thm", y.theta_m),
                       ("thc", thc), ("wm", y.omega_m), ("wmt", y.omega_m_true),
                       ("tau", y.tau_ref), ("tauhat", tau_hat)):
            rec[key].append(v)
        i_cmd = amp * float(np.sum(np.sin(LINES * t + phase))) - 2.0 * thc - 0.05 * y.omega_m
        y = plant.step(u_prev, 0.0, H)
        u_prev = i_cmd
    out = {key: np.array(v) for key, v in rec.items()}
    out["obs"] = obs  # type: ignore[assignment]
    return out


def _lagged_truth(obs: RecursiveChainObserver, r: dict, i: int) -> np.ndarray:
    """What the estimate promises: ``theta_m + F_i L (theta_i - theta_m)``, by lsim."""
    t = np.arange(N_STEPS) * H
    _, defl, _ = lsim(obs.lag_filter(i + 1), r["th"][:, i] - r["thm"], t)
    return r["thm"] + defl


def _rel_rms(err: np.ndarray, ref: np.ndarray) -> float:
    e, x = err[SKIP:], ref[SKIP:]
    return float(np.sqrt(np.mean(e ** 2)) / np.std(x))


def _dob_sampling_error(r: dict) -> np.ndarray:
    """``tau_ref_hat - L tau_ref`` that the DOB's held-velocity discretisation makes.

    Derivation (sensorless.measurement: ``tau_hat = Lag[k_t i + J_m g w~] - J_m g w~`` with the
    current exactly held and ``k_t i = J_m w' + tau_ref``):
    ``tau_hat_k = (L tau_ref)(t_k) + J_m [g (w - L w)(t_k) - g (w~_k - Lag[w~]_k)]``,
    ``w`` the true velocity, ``w~`` the count-difference one.  Computed from the truth.
    """
    t = np.arange(N_STEPS) * H
    _, lw_true, _ = lsim(([G_DIST], [1.0, G_DIST]), r["wmt"], t)
    return IDEAL.J_m * G_DIST * ((r["wmt"] - lw_true) - (r["wm"] - r["lw"]))


@pytest.fixture(scope="module")
def ideal_run() -> dict:
    return _run(IDEAL)


@pytest.fixture(scope="module")
def realistic_run() -> dict:
    return _run(REALISTIC)


# ----------------------------------------------------------------------- structure
@pytest.mark.parametrize("J,k,B", [
    ((5.15299e-4, 5.15299e-4, 6.192707e-4), 0.1627, 8.82e-6),
    ((4e-4,), 0.12, 2e-5),
    ((3e-4, 6e-4), 0.22, 8.82e-6),
    ((5e-4, 4e-4, 6e-4, 3e-4), 0.1627, 1e-5),
    ((5e-4, 6e-4), 0.1627, 0.0),  # no joint damping: Eq. (16) degenerates to a static law
])
def test_chain_transfer_is_the_exact_chain(J, k, B):
    """Eq. (16)-(20) as transfer functions: ``P_i th_m + Q_i tau_ref = th_i`` for the chain
    driven at the motor, and the realised filtered system is ``th_m + F_i L (th_i - th_m)``."""
    J_m = 2.09e-5
    A, G = chain_state_space(J_m, J, k, B)
    n = len(J)
    obs = RecursiveChainObserver(IdentifiedModel(J_m, tuple(J), k, B, 0.0406), G_DIST, G_LPF, H)
    obs_lagged = RecursiveChainObserver(IdentifiedModel(J_m, tuple(J), k, B, 0.0406), G_DIST, G_LPF, H,
                                        lag_motor_angle=True)
    for w in (0.5, 3.0, 11.0, 25.0, 40.0):
        s = 1j * w
        X = np.linalg.solve(s * np.eye(A.shape[0]) - A, G[:, 0])
        thm, th = X[0], X[1:n + 1]
        tau = (k + B * s) * (X[0] - X[1])
        P, Q = obs.chain_response(w)
        np.testing.assert_allclose(P * thm + Q * tau, th, rtol=1e-8, atol=1e-12 * abs(thm))
        Hm, Ht = obs.filtered_response(w)
        want = thm + obs.lag_response(w) * (th - thm)
        got = Hm * thm + Ht * (G_DIST / (s + G_DIST)) * tau
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-10 * abs(thm))
        Hm, Ht = obs_lagged.filtered_response(w)  # every angle lagged: F_i L th_i
        got = Hm * thm + Ht * (G_DIST / (s + G_DIST)) * tau
        np.testing.assert_allclose(got, obs.lag_response(w) * th, rtol=1e-7, atol=1e-10 * abs(thm))


def test_load_one_is_eq17_integrated_exactly():
    """n = 1, no extra filter: th_1 = th_m - tau_hat/(B s + k) (Eq. 16-17), the stiff law
    (k/B h = 18) integrated exactly: equal to scipy's lsim of the same law on the same
    piecewise-linear inputs (explicit Euler would diverge at k/B h = 18)."""
    J_m, k, B = 2.09e-5, 0.1627, 8.82e-6
    assert k / B * H > 2.0  # Euler would be unstable
    obs = RecursiveChainObserver(IdentifiedModel(J_m, (5e-4,), k, B, 0.0406), G_DIST, G_LPF, H)
    assert obs.filter_orders == [0]
    rng = np.random.default_rng(7)
    N = 3000
    t = np.arange(N) * H
    thm = np.cumsum(rng.normal(0.0, 1e-3, N))
    tau = 0.05 * np.sin(7.0 * t) + rng.normal(0.0, 1e-3, N)
    thm[0] = tau[0] = 0.0
    est = np.array([obs.step(a, b)[0] for a, b in zip(tau, thm)])
    _, defl, _ = lsim(([1.0], [B, k]), tau, t)
    np.testing.assert_allclose(est, thm - defl, rtol=0.0, atol=1e-12 + 1e-10 * np.max(np.abs(thm)))


def test_state_round_trip_is_bit_exact():
    obs = RecursiveChainObserver(_model(IDEAL), G_DIST, G_LPF, H)
    rng = np.random.default_rng(2)
    u = rng.normal(size=(800, 2)) * [1e-2, 1e-3]
    for a, b in u[:500]:
        obs.step(b, a)
    state = json.loads(json.dumps(obs.get_state()))
    first = [(obs.step(b, a).copy(), obs.omega_hat.copy()) for a, b in u[500:]]
    obs.set_state(state)
    again = [(obs.step(b, a).copy(), obs.omega_hat.copy()) for a, b in u[500:]]
    for (t1, w1), (t2, w2) in zip(first, again):
        assert np.array_equal(t1, t2) and np.array_equal(w1, w2)


def test_bad_parameters_are_rejected():
    m = _model(IDEAL)
    with pytest.raises(ParameterError):
        RecursiveChainObserver(m, 0.0, G_LPF, H)
    with pytest.raises(ParameterError):
        RecursiveChainObserver(m, G_DIST, G_LPF, H, filter_orders=[0, 1])
    with pytest.raises(ParameterError):  # load 3's sixth derivative left unfiltered
        RecursiveChainObserver(m, G_DIST, G_LPF, H, filter_orders=[0, 0, 0])
    obs = RecursiveChainObserver(m, G_DIST, G_LPF, H)
    with pytest.raises(ParameterError):
        obs.set_state({"x": [0.0], "theta_hat": [0.0] * 3, "omega_hat": [0.0] * 3})


# ----------------------------------------------------------------------- closed loop
def test_ideal_sensors_give_the_lagged_truth(ideal_run):
    """Ideal sensors, exact parameters: the estimate is the truth through the known lag
    ``F_i L`` on the joint deflection; what is left is the DOB's sampling error, pushed
    through the observer (derived in ``_dob_sampling_error``), plus the first-order-hold
    error of order ``(w h)^2/12`` of the inputs."""
    r = ideal_run
    obs: RecursiveChainObserver = r["obs"]
    probe = RecursiveChainObserver(_model(IDEAL), G_DIST, G_LPF, H)
    e_tau = _dob_sampling_error(r)
    _, tau_lag, _ = lsim(([G_DIST], [1.0, G_DIST]), r["tau"], np.arange(N_STEPS) * H)
    # the derivation holds up to the (w h)^2 first-order-hold terms of lsim itself
    assert np.std((r["tauhat"] - e_tau - tau_lag)[SKIP:]) < 0.1 * np.std(e_tau[SKIP:])
    pred = np.array([probe.step(e, 0.0).copy() for e in e_tau])  # linear: DOB error alone
    foh = (W_MAX * H) ** 2 / 12.0
    for i in range(obs.n):
        ref = _lagged_truth(obs, r, i)
        err = r["est"][:, i] - ref
        rel = _rel_rms(err, r["th"][:, i])
        rel_pred = _rel_rms(pred[:, i], r["th"][:, i])
        resid = _rel_rms(err - pred[:, i], r["th"][:, i])
        raw = _rel_rms(r["est"][:, i] - r["th"][:, i], r["th"][:, i])
        print(f"ideal load {i + 1}: rel RMS err vs lagged truth {rel:.2e} "
              f"(DOB sampling predicts {rel_pred:.2e}, residual {resid:.1e}); vs raw truth {raw:.3f}")
        assert resid < 2.0 * foh
        assert rel < rel_pred + 2.0 * foh
        # Eq. 17's DOB term alone: e_tau/k on load 1, grows down the chain but stays small
        assert rel < 2e-3
    # the lag alone explains the distance to the raw truth
    for i in range(obs.n):
        lag_err = _rel_rms(_lagged_truth(obs, r, i) - r["th"][:, i], r["th"][:, i])
        raw = _rel_rms(r["est"][:, i] - r["th"][:, i], r["th"][:, i])
        assert abs(raw - lag_err) < 2e-3


def test_ideal_sensors_velocities(ideal_run):
    """``omega_hat_i = omega_m + s F_i L (th_i - th_m)``: off the lagged true velocity by
    the count-difference velocity's half-step delay, ``h/2 |omega_m'|``."""
    r = ideal_run
    obs: RecursiveChainObserver = r["obs"]
    t = np.arange(N_STEPS) * H
    acc = np.gradient(r["wmt"], H)
    for i in range(obs.n):
        num, den = obs.lag_filter(i + 1)
        _, dv, _ = lsim((np.polymul(num, [1.0, 0.0]), den), r["th"][:, i] - r["thm"], t)
        ref = r["wmt"] + dv
        rel = _rel_rms(r["west"][:, i] - ref, r["w"][:, i])
        bound = _rel_rms(0.5 * H * acc, r["w"][:, i])
        print(f"ideal load {i + 1}: velocity rel RMS err vs lagged truth {rel:.2e} (h/2 bound {bound:.2e})")
        assert rel < 1.5 * bound + 2e-3


def test_realistic_sensors_accuracy(realistic_run):
    """Encoder 8000 counts, 2 mA current noise, 0.2 mN m Coulomb friction (compensated with
    the identified value).  A priori noise budget, from the observer's and the DOB's own
    impulse responses: the count angle's error (uniform, variance q^2/12, white) enters
    the observer directly and through the DOB's velocity term; the current noise through
    ``k_t Lag``; the friction compensation's sign errors (from the truth) through the DOB.
    The DOB's sampling error (ideal run: < 1e-3) is negligible beside these.  Load 1
    good, load 3 much worse."""
    r = realistic_run
    obs: RecursiveChainObserver = r["obs"]
    p = REALISTIC
    q = 2.0 * math.pi / p.encoder_cpr if p.encoder_cpr else 0.0
    L_imp = 3000
    # impulse responses of the error paths (linear blocks, fresh instances)
    o_q, d_q = RecursiveChainObserver(_model(p), G_DIST, G_LPF, H), ReflectedTorqueObserver(p.J_m, p.k_t, G_DIST, H)
    o_i, d_i = RecursiveChainObserver(_model(p), G_DIST, G_LPF, H), ReflectedTorqueObserver(p.J_m, p.k_t, G_DIST, H)
    e_prev = 0.0
    hq, hi = [], []
    for k in range(L_imp):
        e = 1.0 if k == 1 else 0.0  # angle error impulse (its velocity: its difference / h)
        hq.append(o_q.step(d_q.step(0.0, (e - e_prev) / H), e).copy())
        e_prev = e
        hi.append(o_i.step(d_i.step(1.0 if k == 1 else 0.0, 0.0), 0.0).copy())
    hq, hi = np.array(hq), np.array(hi)
    sigma = np.sqrt(q ** 2 / 12.0 * np.sum(hq ** 2, axis=0) + p.current_noise ** 2 * np.sum(hi ** 2, axis=0))
    # friction compensation with the sign of the count-difference velocity (0 below one
    # count per step): its error tau_c (sign w - sign w~) acts like a current error
    sgn = np.sign
    e_f = p.tau_coulomb * (sgn(r["wmt"]) - sgn(r["wm"]))
    d_f = ReflectedTorqueObserver(p.J_m, p.k_t, G_DIST, H)
    o_f = RecursiveChainObserver(_model(p), G_DIST, G_LPF, H)
    fric = np.array([o_f.step(d_f.step(e / p.k_t, 0.0), 0.0).copy() for e in e_f])
    rels = []
    for i in range(obs.n):
        ref = _lagged_truth(obs, r, i)
        rel = _rel_rms(r["est"][:, i] - ref, r["th"][:, i])
        raw = _rel_rms(r["est"][:, i] - r["th"][:, i], r["th"][:, i])
        noise = sigma[i] / np.std(r["th"][SKIP:, i])
        friction = _rel_rms(fric[:, i], r["th"][:, i])
        budget = math.hypot(noise, friction)
        print(f"realistic load {i + 1}: rel RMS err vs lagged truth {rel:.3f} (budget {budget:.3f}: "
              f"sensor noise {noise:.3f}, friction sign {friction:.3f}); vs raw truth {raw:.3f}")
        assert rel < 1.5 * budget + 0.005
        rels.append(rel)
    assert rels[0] < 0.05  # load 1: good
    assert rels[-1] > 3.0 * rels[0]  # down the chain the noise grows
