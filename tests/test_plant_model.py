"""The plain plant model against independent truth: an ODE solution of the chain
written here, the chain's eigenanalysis, energy balances, and the sensors' definitions.

Nothing below imports the chain's matrices or propagators from the project: M, D, K and
the reference solutions are built in this file.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import eigh

from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

H = 1e-3  # communication step (s)
PAPER_J = (5.15299e-4, 5.15299e-4, 6.192707e-4)  # Table 1, g cm^2 * 1e-7
PAPER = dict(J_m=2.09e-5, k=0.1627, B=8.82e-6, k_t=0.0406)


# ---------------------------------------------------------------- independent reference
def reference_matrices(J_m: float, J: tuple[float, ...], k: float, B: float,
                       b_visc: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M, D, K of motor - J_1 - ... - J_n joined by identical (k, B) joints, by hand."""
    m = len(J) + 1
    M = np.diag([J_m, *J])
    K = np.zeros((m, m))
    for a in range(m - 1):  # joint a joins body a and body a+1
        K[np.ix_([a, a + 1], [a, a + 1])] += np.array([[1.0, -1.0], [-1.0, 1.0]])
    D = B * K
    D[0, 0] += b_visc
    return M, D, k * K


def reference_rhs(p: DriveParameters):
    """x' = f(x, i_ref, tau_ext) with x = [q, q', (i)]; the current loop is first order."""
    M, D, K = reference_matrices(p.J_m, p.J, p.k, p.B, p.b_visc)
    m = M.shape[0]
    Minv = np.linalg.inv(M)
    wc = p.current_bandwidth

    def f(_t: float, x: np.ndarray, i_ref: float, tau_ext: float) -> np.ndarray:
        q, w = x[:m], x[m:2 * m]
        i_mot = x[2 * m] if wc > 0 else i_ref
        T = np.zeros(m)
        T[0] = p.k_t * i_mot
        T[-1] += tau_ext
        acc = Minv @ (T - D @ w - K @ q)
        dx = [w, acc]
        if wc > 0:
            dx.append([wc * (i_ref - i_mot)])
        return np.concatenate(dx)

    return f, m


def reference_run(p: DriveParameters, i_ref: np.ndarray, tau_ext: np.ndarray) -> np.ndarray:
    """States after each step, by solve_ivp (DOP853, rtol 1e-10) with the inputs held
    constant over each step (zero-order hold)."""
    f, m = reference_rhs(p)
    x = np.zeros(2 * m + (1 if p.current_bandwidth > 0 else 0))
    out = np.empty((len(i_ref), x.size))
    for k, (u, d) in enumerate(zip(i_ref, tau_ext)):
        sol = solve_ivp(f, (0.0, H), x, method="DOP853", rtol=1e-10, atol=1e-14,
                        args=(float(u), float(d)))
        x = sol.y[:, -1]
        out[k] = x
    return out


def excitation(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Chirp (1 -> 150 rad/s) plus a multi-sine in the current; a torque pulse on the last load."""
    t = np.arange(N) * H
    T = N * H
    w0, w1 = 1.0, 150.0
    chirp = 0.3 * np.sin(w0 * t + (w1 - w0) * t ** 2 / (2 * T))
    multi = 0.1 * np.sin(3.0 * t + 0.2) + 0.08 * np.sin(17.0 * t + 1.0) + 0.05 * np.sin(45.0 * t)
    tau = np.where((t >= 0.3 * T) & (t < 0.35 * T), 0.02, 0.0)
    return chirp + multi, tau


def simulate(model: FlexibleDriveModel, i_ref: np.ndarray, tau_ext: np.ndarray) -> dict[str, np.ndarray]:
    """Run the plant, return the ground-truth signals by name."""
    rows = {"theta_m": [], "omega_m_true": [], "tau_ref": [], "i_a": [], "omega_m": [],
            "i_motor": [], "count": []}
    th, om = [], []
    for u, d in zip(i_ref, tau_ext):
        o = model.step(float(u), float(d), H)
        rows["theta_m"].append(o.theta_m)
        rows["omega_m_true"].append(o.omega_m_true)
        rows["tau_ref"].append(o.tau_ref)
        rows["i_a"].append(o.i_a)
        rows["omega_m"].append(o.omega_m)
        rows["i_motor"].append(o.i_motor)
        rows["count"].append(o.encoder_count)
        th.append(o.theta.copy())
        om.append(o.omega.copy())
    res = {k: np.array(v) for k, v in rows.items()}
    res["theta"] = np.array(th)
    res["omega"] = np.array(om)
    return res


def max_rel_err(a: np.ndarray, b: np.ndarray) -> float:
    """Max |a - b| relative to the range of b."""
    return float(np.max(np.abs(a - b)) / np.ptp(b))


# ---------------------------------------------------------------- ideal chain = ODE truth
@pytest.mark.parametrize("J, wc", [
    (PAPER_J, 0.0),
    (PAPER_J, 2000.0),
    ((7.0e-4,), 0.0),
    ((5.15299e-4, 3.0e-4, 5.15299e-4, 4.0e-4, 6.192707e-4), 500.0),
], ids=["n3", "n3-current-loop", "n1", "n5-current-loop"])
def test_ideal_plant_equals_ode_solution(J: tuple[float, ...], wc: float) -> None:
    N = 800
    p = DriveParameters(J=J, current_bandwidth=wc, **PAPER)
    i_ref, tau = excitation(N)
    sim = simulate(FlexibleDriveModel(p), i_ref, tau)
    ref = reference_run(p, i_ref, tau)
    m = len(J) + 1
    errs = {
        "theta_m": max_rel_err(sim["theta_m"], ref[:, 0]),
        "omega_m_true": max_rel_err(sim["omega_m_true"], ref[:, m]),
        "tau_ref": max_rel_err(sim["tau_ref"], p.k * (ref[:, 0] - ref[:, 1])
                               + p.B * (ref[:, m] - ref[:, m + 1])),
    }
    for i in range(len(J)):
        errs[f"theta[{i + 1}]"] = max_rel_err(sim["theta"][:, i], ref[:, 1 + i])
        errs[f"omega[{i + 1}]"] = max_rel_err(sim["omega"][:, i], ref[:, m + 1 + i])
    if wc > 0:
        errs["i_motor"] = max_rel_err(sim["i_motor"], ref[:, 2 * m])
    worst = max(errs, key=errs.get)
    assert errs[worst] <= 1e-6, f"{worst}: relative error {errs[worst]:.3g} (all: {errs})"
    # the ideal sensors: no noise, exact mean velocity over the step
    np.testing.assert_array_equal(sim["i_a"], sim["i_motor"])


# ---------------------------------------------------------------- modes and energy
def reference_modes(J_m: float, J: tuple[float, ...], k: float) -> np.ndarray:
    M, _, K = reference_matrices(J_m, J, k, 0.0)
    w2 = eigh(K, M, eigvals_only=True)
    return np.sqrt(np.sort(w2)[1:])


def test_modes_match_eigenanalysis_and_paper() -> None:
    modes = reference_modes(PAPER["J_m"], PAPER_J, PAPER["k"])
    # NOTES.md: about 16.8, 30.2 and 90 rad/s for the paper's rig
    np.testing.assert_allclose(modes, [16.8, 30.2, 90.0], rtol=0.01)
    # the model's discrete propagator: eigenvalues exp(s h) of its exact ZOH
    p = DriveParameters(B=0.0)
    model = FlexibleDriveModel(p)
    lam = np.linalg.eigvals(model.discretisation(H)[0])
    s = np.log(lam.astype(complex)) / H
    osc = np.sort(np.abs(s.imag[s.imag > 1e-6]))
    np.testing.assert_allclose(osc, modes, rtol=1e-9)
    np.testing.assert_allclose(np.abs(lam), 1.0, atol=1e-12)  # undamped: on the unit circle


def test_free_response_spectrum_peaks_at_the_modes() -> None:
    """The plant's simulated free response (B = 0, after a current pulse) has its
    spectral peaks at the eigen-frequencies (parabolic peak interpolation)."""
    p = DriveParameters(B=0.0)
    model = FlexibleDriveModel(p)
    N = 2 ** 15  # 32.8 s: bin width 0.19 rad/s
    u = np.zeros(N)
    u[:3] = 0.5
    sim = simulate(model, u, np.zeros(N))
    sig = sim["tau_ref"] * np.hanning(N)
    spec = np.abs(np.fft.rfft(sig))
    w = 2 * np.pi * np.fft.rfftfreq(N, H)
    dw = w[1]
    peaks = []
    for target in reference_modes(p.J_m, p.J, p.k):
        lo, hi = np.searchsorted(w, [0.8 * target, 1.2 * target])
        j = lo + int(np.argmax(spec[lo:hi]))
        a, b, c = np.log(spec[j - 1:j + 2])
        peaks.append(w[j] + dw * 0.5 * (a - c) / (a - 2 * b + c))
        assert spec[j] > 10 * np.median(spec[lo:hi]), "no clear peak near the mode"
    np.testing.assert_allclose(peaks, reference_modes(p.J_m, p.J, p.k), rtol=2e-3)


def chain_energy(p: DriveParameters, q: np.ndarray, w: np.ndarray) -> float:
    """Kinetic plus spring energy (J), written here."""
    M, _, K = reference_matrices(p.J_m, p.J, p.k, 0.0)
    return float(0.5 * w @ M @ w + 0.5 * q @ K @ q)


def state_of(o) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    return np.r_[o.theta_m, o.theta], np.r_[o.omega_m_true, o.omega]


def test_energy_conserved_without_damping() -> None:
    p = DriveParameters(B=0.0)
    model = FlexibleDriveModel(p)
    for _ in range(5):
        model.step(0.5, 0.01, H)
    E0 = chain_energy(p, *state_of(model.outputs))
    assert E0 > 0
    drift = 0.0
    for _ in range(20000):
        o = model.step(0.0, 0.0, H)
        drift = max(drift, abs(chain_energy(p, *state_of(o)) - E0) / E0)
    assert drift <= 1e-9, f"energy drift {drift:.3g}"


# ---------------------------------------------------------------- friction
TC = 2e-3  # N m, well above the realistic 0.2 mN m to see the physics clearly


def test_stuck_motor_below_coulomb_stays_exactly_at_rest() -> None:
    p = DriveParameters(tau_coulomb=TC)
    model = FlexibleDriveModel(p)
    i = 0.99 * TC / p.k_t
    for k in range(2000):
        o = model.step(i if k % 2 == 0 else -i, 0.0, H)
        assert o.omega_m_true == 0.0 and o.theta_m == 0.0
        assert np.all(o.theta == 0.0) and np.all(o.omega == 0.0)
        assert o.omega_m == 0.0


def test_breakaway_above_coulomb_accelerates_at_net_torque_over_total_inertia() -> None:
    """Above tau_c the motor breaks away.  While it slips forward, friction is the
    constant tau_c, so the centre of inertia accelerates at exactly
    (k_t i - tau_c) / J_total; with a well-damped chain the motor follows it (the
    default chain's 5e-4 damping lets the motor oscillate against the loads and stop)."""
    p = DriveParameters(tau_coulomb=TC, B=1e-2)  # first mode's damping ratio ~0.5
    J_total = p.J_m + sum(p.J)
    i = 3.0 * TC / p.k_t
    expected = (p.k_t * i - TC) / J_total
    model = FlexibleDriveModel(p)
    N = 600
    J = np.r_[p.J_m, p.J]
    for k in range(1, N + 1):
        o = model.step(i, 0.0, H)
        assert o.omega_m_true > 0.0
        w = np.r_[o.omega_m_true, o.omega]
        assert float(J @ w) / J_total == pytest.approx(expected * k * H, rel=1e-9)
    # the motor itself, once the start transient has decayed: its mean acceleration
    # over the next 0.4 s is the rigid one
    v0 = o.omega_m_true
    for _ in range(400):
        o = model.step(i, 0.0, H)
    assert (o.omega_m_true - v0) / 0.4 == pytest.approx(expected, rel=1e-2)
    # and at the very start only the motor's own inertia resists
    a0 = FlexibleDriveModel(p).step(i, 0.0, 1e-6).omega_m_true / 1e-6
    assert a0 == pytest.approx((p.k_t * i - TC) / p.J_m, rel=1e-2)


def test_breakaway_on_the_default_chain_moves_and_loads_follow() -> None:
    p = DriveParameters(tau_coulomb=TC)
    J_total = p.J_m + sum(p.J)
    i = 3.0 * TC / p.k_t
    model = FlexibleDriveModel(p)
    N = 500
    for _ in range(N):
        o = model.step(i, 0.0, H)
    J = np.r_[p.J_m, p.J]
    v_mean = float(J @ np.r_[o.omega_m_true, o.omega]) / J_total
    # friction supplies at most tau_c: the centre of inertia gains at least the rigid
    # breakaway velocity, and (sticking only for short moments) not much more
    assert v_mean >= (p.k_t * i - TC) / J_total * N * H * (1 - 1e-12)
    assert v_mean <= p.k_t * i / J_total * N * H
    assert o.theta_m > 0 and np.all(o.theta > 0)


def test_no_chattering_at_zero_speed() -> None:
    """Drive forward, then hold with |k_t i| below tau_c: the motor stops, stays at
    exactly zero speed, and its speed never changes sign on the way."""
    tc = 5e-2
    p = DriveParameters(tau_coulomb=tc, B=2e-3)  # damped chain, so the loads settle
    model = FlexibleDriveModel(p)
    i_move, i_hold = 1.2 * tc / p.k_t, 0.4 * tc / p.k_t
    for _ in range(300):
        o = model.step(i_move, 0.0, H)
    assert o.omega_m_true > 0.0
    speeds, holding = [], []
    for _ in range(3000):
        o = model.step(i_hold, 0.0, H)
        speeds.append(o.omega_m_true)
        holding.append(p.k_t * i_hold - o.tau_ref)
    speeds = np.array(speeds)
    assert np.all(speeds >= 0.0), "the motor's speed changed sign (chattering)"
    stop = int(np.argmax(speeds == 0.0))
    assert speeds[stop] == 0.0, "the motor never stopped"
    # precondition of sticking: the holding torque stays inside the friction cone
    assert np.max(np.abs(holding[stop:])) < tc
    assert np.all(speeds[stop:] == 0.0), "the motor left zero speed while held"


def test_friction_never_creates_energy() -> None:
    """E(t) - E(0) <= work of the inputs, at every step (friction and B only dissipate).
    Input torques are constant over a step, so their work is torque * angle increment."""
    p = DriveParameters(tau_coulomb=TC, b_visc=1e-5)
    model = FlexibleDriveModel(p)
    N = 4000
    t = np.arange(N) * H
    i_ref = 0.08 * np.sin(2 * np.pi * 0.7 * t) + 0.03 * np.sin(23 * t)  # reverses often
    tau = 5e-3 * np.sin(5 * t)
    q_prev, _ = state_of(model.outputs)
    work = 0.0
    worst = -np.inf
    sticks = 0
    for u, d in zip(i_ref, tau):
        o = model.step(float(u), float(d), H)
        q, w = state_of(o)
        work += p.k_t * u * (q[0] - q_prev[0]) + d * (q[-1] - q_prev[-1])
        q_prev = q
        excess = chain_energy(p, q, w) - work
        worst = max(worst, excess)
        sticks += o.omega_m_true == 0.0
    assert sticks > 10, "the scenario should stick at the reversals"
    assert worst <= 1e-15, f"energy exceeded the input work by {worst:.3g} J"


# ---------------------------------------------------------------- sensors
def test_encoder_velocity_sums_to_the_count_angle_and_is_quantised() -> None:
    cpr = 8000
    p = DriveParameters(encoder_cpr=cpr)
    model = FlexibleDriveModel(p)
    N = 3000
    i_ref, tau = excitation(N)
    sim = simulate(model, i_ref, tau)
    q = 2 * math.pi / cpr
    counts = np.floor(sim["theta_m"] / q)
    np.testing.assert_array_equal(sim["count"], counts)
    angle = np.cumsum(sim["omega_m"] * H)
    np.testing.assert_allclose(angle, counts * q, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(counts * q))) + 1e-11)
    steps = sim["omega_m"] / (q / H)
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-9)
    assert len(np.unique(np.round(steps))) > 5


def test_ideal_encoder_reports_exact_mean_velocity() -> None:
    p = DriveParameters()
    sim = simulate(FlexibleDriveModel(p), *excitation(1000))
    mean_v = np.diff(np.r_[0.0, sim["theta_m"]]) / H
    np.testing.assert_allclose(sim["omega_m"], mean_v, rtol=0, atol=1e-12 * np.ptp(mean_v))
    # and it is not the end-of-step velocity (the point of reporting the mean)
    assert np.max(np.abs(sim["omega_m"] - sim["omega_m_true"])) > 1e-4 * np.ptp(mean_v)


def test_current_noise_has_the_stated_standard_deviation() -> None:
    """N = 20000 samples of i_a - i_motor: with Gaussian noise, (N-1) s^2 / sigma^2 is
    chi-square(N-1); the bounds below are its 1e-6 and 1 - 1e-6 quantiles (so a correct
    plant fails with probability 2e-6), and the mean is within 5 standard errors."""
    from scipy.stats import chi2

    sigma, N = 2e-3, 20000
    p = DriveParameters(current_noise=sigma, seed=7)
    sim = simulate(FlexibleDriveModel(p), *excitation(N))
    e = sim["i_a"] - sim["i_motor"]
    s2 = np.var(e, ddof=1)
    lo, hi = chi2.ppf([1e-6, 1 - 1e-6], N - 1) / (N - 1)
    assert lo * sigma ** 2 <= s2 <= hi * sigma ** 2, f"std {math.sqrt(s2):.4g} A"
    assert abs(np.mean(e)) <= 5 * sigma / math.sqrt(N)
    # white: lag-1 autocorrelation within 5 / sqrt(N)
    r1 = np.corrcoef(e[:-1], e[1:])[0, 1]
    assert abs(r1) <= 5 / math.sqrt(N)


REALISTIC = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4,
                 current_bandwidth=2000.0)


def test_same_seed_same_trace_other_seed_other_trace() -> None:
    u, d = excitation(1500)
    a = simulate(FlexibleDriveModel(DriveParameters(seed=3, **REALISTIC)), u, d)
    b = simulate(FlexibleDriveModel(DriveParameters(seed=3, **REALISTIC)), u, d)
    c = simulate(FlexibleDriveModel(DriveParameters(seed=4, **REALISTIC)), u, d)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert not np.array_equal(a["i_a"], c["i_a"])


def test_get_set_state_reproduces_bit_for_bit() -> None:
    import json

    u, d = excitation(1200)
    model = FlexibleDriveModel(DriveParameters(seed=11, **REALISTIC))
    simulate(model, u[:600], d[:600])
    state = json.loads(json.dumps(model.get_state()))
    first = simulate(model, u[600:], d[600:])
    model.set_state(state)
    again = simulate(model, u[600:], d[600:])
    for key in first:
        np.testing.assert_array_equal(first[key], again[key], err_msg=key)


# ---------------------------------------------------------------- friction vs hybrid ODE
def hybrid_reference(p: DriveParameters, i_ref: np.ndarray, tau_ext: np.ndarray) -> np.ndarray:
    """Stick/slip written here as a hybrid ODE: solve_ivp with events at the motor's
    zero crossing (slip -> stop) and where the holding torque reaches tau_c
    (stick -> slip).  Ideal current loop.  Returns the states after each step."""
    M, D, K = reference_matrices(p.J_m, p.J, p.k, p.B, p.b_visc)
    m = M.shape[0]
    Minv = np.linalg.inv(M)
    tc = p.tau_coulomb

    def holding(x: np.ndarray, u: float) -> float:
        return p.k_t * u - float(K[0] @ x[:m] + D[0] @ x[m:])

    def rhs(mode: int, u: float, d: float):  # mode: +1/-1 slipping, 0 stuck
        def f(_t: float, x: np.ndarray) -> np.ndarray:
            T = np.zeros(m)
            T[0] = p.k_t * u - tc * mode if mode else 0.0
            T[-1] += d
            acc = Minv @ (T - D @ x[m:] - K @ x[:m])
            dx = np.r_[x[m:], acc]
            if mode == 0:  # the motor is held: friction supplies the holding torque
                dx[0] = dx[m] = 0.0
            return dx
        return f

    x = np.zeros(2 * m)
    out = np.empty((len(i_ref), 2 * m))
    for k, (u, d) in enumerate(zip(i_ref, tau_ext)):
        t, t_end = 0.0, H
        for _ in range(100):  # switches per step; more would be a Zeno loop
            if t >= t_end:
                break
            if x[m] != 0.0:
                mode = 1 if x[m] > 0 else -1
            else:
                th = holding(x, u)
                mode = 0 if abs(th) <= tc else (1 if th > 0 else -1)
                if mode:  # break away: nudge the speed off zero in the pushing direction
                    x[m] = mode * 1e-12
            if mode:
                ev = lambda _t, y: y[m]  # noqa: E731
                ev.direction = -mode
            else:
                # just past tau_c, so that the break-away is decided without ambiguity
                ev = lambda _t, y: abs(holding(y, u)) - tc * (1 + 1e-9)  # noqa: E731
                ev.direction = 1
            ev.terminal = True
            sol = solve_ivp(rhs(mode, u, d), (t, t_end), x, method="DOP853", rtol=1e-10,
                            atol=1e-13, events=ev)
            x = sol.y[:, -1].copy()
            t = sol.t[-1]
            if sol.status == 1 and mode:  # stopped (the next pass decides stick or slip)
                x[m] = 0.0
        else:
            raise RuntimeError(f"hybrid reference: no progress in step {k}")
        out[k] = x
    return out


def test_stick_slip_matches_hybrid_ode() -> None:
    """Reversing drive with strong friction, then free ringing held by friction: the
    plant's sub-step rule against an event-located hybrid solution.  A switch is
    located to within one sub-step (20 us) and only the motor's speed is reset there,
    so the error is second order in the sub-step (measured 7e-8 of the ranges at 50
    sub-steps, 2e-9 at 500): 1e-6 leaves a margin of ten."""
    p = DriveParameters(tau_coulomb=5e-3, B=2e-4)
    N = 1500
    t = np.arange(N) * H
    i_ref = 0.25 * np.sin(2 * np.pi * 1.5 * t) * (t < 1.0)
    tau = np.zeros(N)
    model = FlexibleDriveModel(p)
    sim = simulate(model, i_ref, tau)
    ref = hybrid_reference(p, i_ref, tau)
    m = p.n + 1
    stuck_ref = ref[:, m] == 0.0
    stuck = sim["omega_m_true"] == 0.0
    assert stuck_ref.sum() > 100, "the scenario should stick"
    assert np.sum(stuck != stuck_ref) <= 2, "stick/slip decided differently"
    errs = {"theta_m": max_rel_err(sim["theta_m"], ref[:, 0]),
            "omega_m_true": max_rel_err(sim["omega_m_true"], ref[:, m])}
    for i in range(p.n):
        errs[f"theta[{i + 1}]"] = max_rel_err(sim["theta"][:, i], ref[:, 1 + i])
        errs[f"omega[{i + 1}]"] = max_rel_err(sim["omega"][:, i], ref[:, m + 1 + i])
    worst = max(errs, key=errs.get)
    assert errs[worst] <= 1e-6, f"{worst}: {errs[worst]:.3g} ({errs})"
