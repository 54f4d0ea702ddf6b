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

from flexdrive_common import native
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel

H = 1e-3  # communication step (s)
PAPER_J = (5.15299e-4, 5.15299e-4, 6.192707e-4)  # Table 1, g cm^2 * 1e-7
PAPER = dict(J_m=2.09e-5, k=0.1627, B=8.82e-6, k_t=0.0406)


# ---------------------------------------------------------------- independent reference
def reference_matrices(J_m: float, J: tuple[float, ...], k: float, B: float,
                       b_visc: float = 0.0, b_visc_load: tuple[float, ...] = ()
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M, D, K of motor - J_1 - ... - J_n joined by identical (k, B) joints, by hand;
    viscous friction b_visc on the motor and b_visc_load[i] on load i+1."""
    m = len(J) + 1
    M = np.diag([J_m, *J])
    K = np.zeros((m, m))
    for a in range(m - 1):  # joint a joins body a and body a+1
        K[np.ix_([a, a + 1], [a, a + 1])] += np.array([[1.0, -1.0], [-1.0, 1.0]])
    D = B * K
    D[0, 0] += b_visc
    for i, b in enumerate(b_visc_load, start=1):
        D[i, i] += b
    return M, D, k * K


def matrices_of(p: DriveParameters) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return reference_matrices(p.J_m, p.J, p.k, p.B, p.b_visc, p.b_visc_load)


def reference_rhs(p: DriveParameters):
    """x' = f(x, i_ref, tau_ext) with x = [q, q', (i)]; the current loop is first order;
    the static load torques act on the loads (no Coulomb friction here)."""
    M, D, K = matrices_of(p)
    m = M.shape[0]
    Minv = np.linalg.inv(M)
    wc = p.current_bandwidth
    static = np.r_[0.0, p.tau_load] if p.tau_load else np.zeros(m)

    def f(_t: float, x: np.ndarray, i_ref: float, tau_ext: float) -> np.ndarray:
        q, w = x[:m], x[m:2 * m]
        i_mot = x[2 * m] if wc > 0 else i_ref
        T = static.copy()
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
LOADED = dict(b_visc_load=(2e-5, 0.0, 5e-5), tau_load=(1e-3, 0.0, -2e-3))


@pytest.mark.parametrize("J, wc, extra", [
    (PAPER_J, 0.0, {}),
    (PAPER_J, 2000.0, {}),
    ((7.0e-4,), 0.0, {}),
    ((5.15299e-4, 3.0e-4, 5.15299e-4, 4.0e-4, 6.192707e-4), 500.0, {}),
    (PAPER_J, 0.0, LOADED),
    (PAPER_J, 2000.0, dict(b_visc=1e-5, **LOADED)),
], ids=["n3", "n3-current-loop", "n1", "n5-current-loop", "n3-load-viscous-static",
        "n3-current-loop-load-viscous-static"])
def test_ideal_plant_equals_ode_solution(J: tuple[float, ...], wc: float, extra: dict) -> None:
    """Linear cases (no Coulomb friction): the plant is the exact ZOH solution; load
    viscous friction and static load torques included."""
    N = 800
    p = DriveParameters(J=J, current_bandwidth=wc, **PAPER, **extra)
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


def test_variable_steps_are_exact_and_the_cache_stays_bounded() -> None:
    """Steps of 12 different lengths in turn: the ideal plant still equals the ODE
    solution step by step, and with friction the cache keeps at most 8 step lengths."""
    lengths = [H * (0.5 + 0.1 * j) for j in range(12)]
    p = DriveParameters(**PAPER)
    f, m = reference_rhs(p)
    model = FlexibleDriveModel(p)
    x = np.zeros(2 * m)
    for k in range(240):
        h, u = lengths[k % 12], 0.3 * math.sin(0.02 * k)
        o = model.step(u, 0.0, h)
        x = solve_ivp(f, (0.0, h), x, method="DOP853", rtol=1e-10, atol=1e-14,
                      args=(u, 0.0)).y[:, -1]
        np.testing.assert_allclose(np.r_[o.theta_m, o.theta, o.omega_m_true, o.omega], x,
                                   rtol=1e-7, atol=1e-12)
    fric = FlexibleDriveModel(DriveParameters(tau_coulomb=TC, tau_coulomb_load=(0, 0, TC)))
    for k in range(240):
        fric.step(0.2 * math.sin(0.05 * k), 0.0, lengths[k % 12])
        assert len(fric._cache) <= 8 and set(fric._powers) == set(fric._cache)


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


def test_noise_is_the_generators_sequence_one_draw_per_step() -> None:
    """With the motor current 0, i_a is sigma times the seed's PCG64 normal draws taken
    one at a time (the plant draws them in blocks: the same sequence), across block
    boundaries and across a state saved and restored in the middle of a block."""
    import json

    sigma, seed = 2e-3, 21
    gen = np.random.Generator(np.random.PCG64(seed))
    expected = [sigma * gen.standard_normal() for _ in range(700)]
    model = FlexibleDriveModel(DriveParameters(current_noise=sigma, seed=seed))
    got = [model.step(0.0, 0.0, H).i_a for _ in range(300)]
    state = json.loads(json.dumps(model.get_state()))
    other = FlexibleDriveModel(DriveParameters(current_noise=sigma, seed=5))
    other.set_state(state)
    got += [other.step(0.0, 0.0, H).i_a for _ in range(400)]
    assert got == expected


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
    """Stick/slip of every body with Coulomb friction (motor and loads), written here as
    a hybrid ODE: solve_ivp with events where a slipping body's speed crosses zero
    (slip -> stop) and where a stuck body's holding torque reaches its friction
    (stick -> slip).  Static load torques and viscous friction included; ideal current
    loop.  Returns the states after each step."""
    M, D, K = matrices_of(p)
    m = M.shape[0]
    Minv = 1.0 / np.diag(M)
    tc = np.r_[p.tau_coulomb, p.tau_coulomb_load or [0.0] * p.n]
    static = np.r_[0.0, p.tau_load or [0.0] * p.n]
    F = [j for j in range(m) if tc[j] > 0]

    def torques(x: np.ndarray, u: float, d: float) -> np.ndarray:
        """Every torque on each body but Coulomb friction."""
        T = static.copy()
        T[0] += p.k_t * u
        T[-1] += d
        return T - D @ x[m:] - K @ x[:m]

    def rhs(modes: dict[int, int], u: float, d: float):  # +1/-1 slipping, 0 stuck
        def f(_t: float, x: np.ndarray) -> np.ndarray:
            T = torques(x, u, d)
            for j in F:
                T[j] -= tc[j] * modes[j]
            dx = np.r_[x[m:], Minv * T]
            for j in F:
                if modes[j] == 0:  # held: friction supplies the holding torque
                    dx[j] = dx[m + j] = 0.0
            return dx
        return f

    def speed_event(j: int, mode: int):
        ev = lambda _t, y: y[m + j]  # noqa: E731
        ev.direction, ev.terminal = -mode, True
        return ev

    def loose_event(j: int, u: float, d: float):
        # just past tau_c, so that the break-away is decided without ambiguity
        ev = lambda _t, y: abs(torques(y, u, d)[j]) - tc[j] * (1 + 1e-9)  # noqa: E731
        ev.direction, ev.terminal = 1, True
        return ev

    x = np.zeros(2 * m)
    out = np.empty((len(i_ref), 2 * m))
    for k, (u, d) in enumerate(zip(i_ref, tau_ext)):
        t, t_end = 0.0, H
        for _ in range(100):  # switches per step; more would be a Zeno loop
            if t >= t_end:
                break
            modes, events = {}, []
            held = torques(x, u, d)
            for j in F:
                if x[m + j] != 0.0:
                    modes[j] = 1 if x[m + j] > 0 else -1
                elif abs(held[j]) <= tc[j]:
                    modes[j] = 0
                else:  # break away: nudge the speed off zero in the pushing direction
                    modes[j] = 1 if held[j] > 0 else -1
                    x[m + j] = modes[j] * 1e-12
                events.append(loose_event(j, u, d) if modes[j] == 0
                              else speed_event(j, modes[j]))
            sol = solve_ivp(rhs(modes, u, d), (t, t_end), x, method="DOP853", rtol=1e-10,
                            atol=1e-13, events=events)
            x = sol.y[:, -1].copy()
            t = sol.t[-1]
            if sol.status == 1:  # a body stopped (the next pass decides stick or slip)
                for j, te in zip(F, sol.t_events):
                    if len(te) and modes[j]:
                        x[m + j] = 0.0
        else:
            raise RuntimeError(f"hybrid reference: no progress in step {k}")
        out[k] = x
    return out


def compare_with_hybrid(p: DriveParameters, i_ref: np.ndarray, tau: np.ndarray
                        ) -> tuple[dict[str, float], dict[int, tuple[int, int]]]:
    """Relative errors of every signal against :func:`hybrid_reference`, and per
    friction body (steps stuck in the reference, steps decided differently)."""
    sim = simulate(FlexibleDriveModel(p), i_ref, tau)
    ref = hybrid_reference(p, i_ref, tau)
    m = p.n + 1
    errs = {"theta_m": max_rel_err(sim["theta_m"], ref[:, 0]),
            "omega_m_true": max_rel_err(sim["omega_m_true"], ref[:, m])}
    for i in range(p.n):
        errs[f"theta[{i + 1}]"] = max_rel_err(sim["theta"][:, i], ref[:, 1 + i])
        errs[f"omega[{i + 1}]"] = max_rel_err(sim["omega"][:, i], ref[:, m + 1 + i])
    speeds = np.column_stack([sim["omega_m_true"], sim["omega"]])
    tc = (p.tau_coulomb, *(p.tau_coulomb_load or [0.0] * p.n))
    stuck = {j: (int(np.sum(ref[:, m + j] == 0.0)),
                 int(np.sum((ref[:, m + j] == 0.0) != (speeds[:, j] == 0.0))))
             for j in range(m) if tc[j] > 0}
    return errs, stuck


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
    errs, stuck = compare_with_hybrid(p, i_ref, np.zeros(N))
    assert stuck[0][0] > 100, "the scenario should stick"
    assert stuck[0][1] <= 2, "stick/slip decided differently"
    worst = max(errs, key=errs.get)
    assert errs[worst] <= 1e-6, f"{worst}: {errs[worst]:.3g} ({errs})"


def test_load_friction_stick_slip_matches_hybrid_ode() -> None:
    """Bearing friction on loads 1 and 3 (Coulomb and viscous), a static torque on
    load 3 held by its friction at rest, motor friction too; a reversing drive, then
    ringing that friction stops body by body.  Every body's stick/slip against the
    event-located hybrid solution, same tolerance as the motor's.  Loads ring through
    zero speed and go on the other way (the motor mostly stops and sticks): the speed
    kept after a reversal inside a sub-step is what makes this second order."""
    p = DriveParameters(tau_coulomb=2e-3, B=2e-4, tau_coulomb_load=(1e-3, 0.0, 3e-3),
                        b_visc_load=(1e-5, 0.0, 2e-5), tau_load=(0.0, 0.0, 1e-3))
    N = 1500
    t = np.arange(N) * H
    i_ref = 0.25 * np.sin(2 * np.pi * 1.5 * t) * (t < 1.0)
    errs, stuck = compare_with_hybrid(p, i_ref, np.zeros(N))
    # measured: 3.9e-7 at 50 sub-steps, 3.2e-9 at 500 (second order, as the motor's)
    for j, (n_stuck, n_differ) in stuck.items():
        assert n_stuck > 50, f"body {j} should stick in this scenario ({stuck})"
        assert n_differ <= 2, f"body {j}: stick/slip decided differently ({stuck})"
    worst = max(errs, key=errs.get)
    assert errs[worst] <= 1e-6, f"{worst}: {errs[worst]:.3g} ({errs})"


# ---------------------------------------------------------------- load friction, static load
def test_load_held_by_its_friction_below_breakaway_stays_exactly_at_rest() -> None:
    """A static torque on load 3 below its Coulomb friction: nothing moves, exactly;
    the motor pushes the chain gently (the spring torque on load 3 stays inside the
    cone) and load 3 still does not move."""
    p = DriveParameters(tau_coulomb_load=(0.0, 0.0, 2e-3), tau_load=(0.0, 0.0, 1.9e-3))
    model = FlexibleDriveModel(p)
    for _ in range(500):
        o = model.step(0.0, 0.0, H)
        assert o.theta_m == 0.0 and o.omega_m_true == 0.0
        assert np.all(o.theta == 0.0) and np.all(o.omega == 0.0)
    p = DriveParameters(B=1e-2, tau_coulomb_load=(0.0, 0.0, 2e-3), tau_load=(0.0, 0.0, 1e-3))
    model = FlexibleDriveModel(p)
    # the motor pulls back with 0.5 mN m, which joint 3 carries to load 3: with the
    # overshoot at most twice that, load 3's holding torque stays in 0..1 mN m < 2 mN m
    i = -0.5e-3 / p.k_t
    moved = 0.0
    for _ in range(2000):
        o = model.step(i, 0.0, H)
        assert o.thetas[2] == 0.0 and o.omegas[2] == 0.0
        moved = max(moved, abs(o.theta_m))
    assert moved > 1e-3, "the motor should move the rest of the chain"


def test_load_breakaway_accelerates_the_chain_at_net_torque_over_total_inertia() -> None:
    """A static torque on load 3 above its friction: it breaks away, and while it slips
    forward the momentum of the chain grows at exactly tau_load - tau_c (the only
    external torques: the joints are internal)."""
    tl, tc = 2.5e-3, 2e-3
    p = DriveParameters(B=1e-2, tau_coulomb_load=(0.0, 0.0, tc), tau_load=(0.0, 0.0, tl))
    model = FlexibleDriveModel(p)
    J = np.r_[p.J_m, p.J]
    for k in range(1, 601):
        o = model.step(0.0, 0.0, H)
        assert o.omegas[2] > 0.0
        momentum = float(J @ np.r_[o.omega_m_true, o.omega])
        assert momentum == pytest.approx((tl - tc) * k * H, rel=1e-9)
    # at the very start only load 3's own inertia resists
    a0 = FlexibleDriveModel(p).step(0.0, 0.0, 1e-6).omegas[2] / 1e-6
    assert a0 == pytest.approx((tl - tc) / p.J[2], rel=1e-2)


def static_deflections(tau: tuple[float, ...], k: float) -> np.ndarray:
    """theta_j - theta_(j-1) at rest: joint j carries the sum of the torques beyond it."""
    beyond = np.cumsum(np.asarray(tau)[::-1])[::-1]
    return beyond / k


def test_static_load_torque_deflects_each_joint_by_the_torque_beyond_it() -> None:
    """Static torques on the loads with the motor held by its friction: the damped
    chain settles to theta_j - theta_(j-1) = sum_(i>=j) tau_i / k (a torque tau on the
    last load alone: load j at j tau / k), the motor exactly at 0.  Then without motor
    friction, the current balancing the loads' torques: the same deflections, and the
    chain's momentum stays 0 (no net external torque)."""
    tau = (1e-3, -2e-3, 3e-3)
    p = DriveParameters(B=3e-2, tau_coulomb=0.1, tau_load=tau)  # the motor never slips
    model = FlexibleDriveModel(p)
    for _ in range(8000):
        o = model.step(0.0, 0.0, H)
        assert o.theta_m == 0.0 and o.omega_m_true == 0.0
    expected = static_deflections(tau, p.k)
    np.testing.assert_allclose(np.diff(np.r_[o.theta_m, o.theta]), expected, rtol=1e-9)
    np.testing.assert_allclose(o.omega, 0.0, atol=1e-12)
    p = DriveParameters(B=3e-2, tau_load=tau)
    model = FlexibleDriveModel(p)
    J = np.r_[p.J_m, p.J]
    i_bal = -sum(tau) / p.k_t
    for _ in range(8000):
        o = model.step(i_bal, 0.0, H)
        assert abs(float(J @ np.r_[o.omega_m_true, o.omega])) <= 1e-15
    np.testing.assert_allclose(np.diff(np.r_[o.theta_m, o.theta]), expected, rtol=1e-9)
    # tau_ext on the last load (the input) alone: load j rests at j tau / k
    model = FlexibleDriveModel(DriveParameters(B=3e-2, tau_coulomb=0.1))
    for _ in range(8000):
        o = model.step(0.0, 2e-3, H)
    np.testing.assert_allclose(o.theta, np.arange(1, 4) * 2e-3 / p.k, rtol=1e-9)


def test_load_friction_and_static_torque_never_create_energy() -> None:
    """E(t) - E(0) <= work of the inputs and the static load torques, at every step,
    with Coulomb and viscous friction on the motor and every load."""
    tl = (5e-4, 0.0, -1e-3)
    p = DriveParameters(tau_coulomb=TC, b_visc=1e-5, tau_coulomb_load=(1e-3, 2e-3, 1.5e-3),
                        b_visc_load=(1e-5, 0.0, 3e-5), tau_load=tl)
    model = FlexibleDriveModel(p)
    N = 4000
    t = np.arange(N) * H
    i_ref = 0.15 * np.sin(2 * np.pi * 0.7 * t) + 0.05 * np.sin(23 * t)
    tau = 5e-3 * np.sin(5 * t)
    q_prev, _ = state_of(model.outputs)
    work, worst, sticks = 0.0, -np.inf, np.zeros(4)
    for u, d in zip(i_ref, tau):
        o = model.step(float(u), float(d), H)
        q, w = state_of(o)
        dq = q - q_prev
        work += p.k_t * u * dq[0] + d * dq[-1] + float(np.dot(tl, dq[1:]))
        q_prev = q
        worst = max(worst, chain_energy(p, q, w) - work)
        sticks += w == 0.0
    assert np.all(sticks > 10), f"every body should stick at times ({sticks})"
    assert worst <= 1e-15, f"energy exceeded the work by {worst:.3g} J"


@pytest.mark.parametrize("kw, name", [
    (dict(tau_coulomb_load=(0.0, -1e-4, 0.0)), "tau_coulomb_load[2]"),
    (dict(b_visc_load=(0.0, 0.0, -1e-6)), "b_visc_load[3]"),
    (dict(tau_load=(math.nan, 0.0, 0.0)), "tau_load[1]"),
    (dict(tau_load=(0.0, math.inf, 0.0)), "tau_load[2]"),
    (dict(tau_coulomb_load=(1e-3, 1e-3)), "tau_coulomb_load"),
], ids=["coulomb-negative", "viscous-negative", "static-nan", "static-inf", "wrong-length"])
def test_invalid_load_parameters_are_refused_by_name(kw: dict, name: str) -> None:
    from flexdrive_common.errors import ParameterError

    with pytest.raises(ParameterError) as err:
        FlexibleDriveModel(DriveParameters(**kw))
    assert err.value.name == name
    assert f"invalid parameter {name} = " in str(err.value)


# ---------------------------------------------------------------- the per-step path
def test_a_step_far_from_zero_speed_is_one_propagation() -> None:
    """A motor slipping one way all along, or held all along, uses only the whole-step
    map of its regime: no sub-step map is ever built."""
    p = DriveParameters(tau_coulomb=TC, B=1e-2)
    model = FlexibleDriveModel(p)
    for _ in range(1000):
        model.step(3.0 * TC / p.k_t, 0.0, H)
    assert set(model._cache[H]) == {(p.friction_substeps, 0)}
    model = FlexibleDriveModel(p)
    for _ in range(1000):
        model.step(0.5 * TC / p.k_t, 0.0, H)
    assert set(model._cache[H]) == {(p.friction_substeps, 1)}  # the motor (bit 0) stuck
    assert model.outputs.theta_m == 0.0


def test_fixed_order_expm_matches_scipy() -> None:
    """The BLAS-free discretisation against scipy's Pade-13 (LAPACK) on the plant's own
    augmented matrices, slip and stick, at a sub-step, a step and 50 ms; and the bare
    exponential on a random matrix of norm 30.  Against a 40-digit mpmath.expm (not a
    test dependency) the BLAS-free one was off by 2.3e-16 of the largest entry at 1 ms
    and 1.9e-15 at 50 ms, scipy's by 1.5e-16 and 9e-15."""
    from scipy.linalg import expm

    from plant_models.fixed_order_linalg import expm_fixed, matmul_fixed

    rng = np.random.default_rng(5)
    X = rng.standard_normal((9, 9))
    np.testing.assert_allclose(matmul_fixed(X, X.T), X @ X.T, rtol=0, atol=1e-13)
    p = DriveParameters(current_bandwidth=2000.0, tau_coulomb=TC, tau_coulomb_load=(0, 0, TC))
    model = FlexibleDriveModel(p)
    nx, nu = model._G.shape
    for mask in (0, 1, 9):
        A, G = model._A.copy(), model._G.copy()
        for j in range(p.n + 1):
            if mask >> j & 1:
                A[[j, p.n + 1 + j], :] = 0.0
                G[[j, p.n + 1 + j], :] = 0.0
        for h, tol in ((2e-5, 2e-15), (1e-3, 2e-15), (0.05, 4e-14)):
            Phi, Gam = model.discretisation(h, mask)
            aug = np.zeros((nx + nu, nx + nu))
            aug[:nx, :nx], aug[:nx, nx:] = A * h, G * h
            E = expm(aug)
            for mine, ref in ((Phi, E[:nx, :nx]), (Gam, E[:nx, nx:])):
                np.testing.assert_allclose(mine, ref, rtol=0, atol=tol * np.abs(ref).max())
            # stuck bodies: their rows are exactly rows of the identity / zero
            for j in range(p.n + 1):
                if mask >> j & 1:
                    for r in (j, p.n + 1 + j):
                        assert np.array_equal(Phi[r], np.eye(nx)[r]) and not Gam[r].any()
    Y = rng.standard_normal((7, 7))
    Y *= 30.0 / np.abs(Y).sum(axis=0).max()
    np.testing.assert_allclose(expm_fixed(Y), expm(Y), rtol=0, atol=1e-12 * np.abs(expm(Y)).max())


def test_interpreted_and_compiled_maps_give_the_same_bits(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without the C path a sub-step map is evaluated term by term for its first uses,
    then compiled to Python: the two must agree bit for bit with each other and with
    the C map (a trace must not depend on when compilation happens, nor on whether C
    runs), and all equal Phi x + Gamma u to rounding.  The doubled sub-step matrices agree
    with a direct exponential over 32 sub-steps."""
    from plant_models.fixed_order_linalg import compile_affine, lazy_affine, zoh_double

    rng = np.random.default_rng(2)
    Phi, Gam = rng.standard_normal((9, 9)), rng.standard_normal((9, 4))
    Phi[2, :] = 0.0
    Phi[2, 2] = 1.0  # a frozen row
    Gam[2, :] = 0.0
    Phi[5, 3] = Gam[7, 1] = 0.0
    installed = []
    in_c = compile_affine(Phi, Gam)
    assert isinstance(in_c, native.fastpath.Affine)
    monkeypatch.setattr(native, "fastpath", None)  # the fallback from here on
    lazy = lazy_affine(Phi, Gam, installed.append, compile_after=3)
    fast = compile_affine(Phi, Gam)
    for k in range(5):
        x, u = rng.standard_normal(9).tolist(), rng.standard_normal(4).tolist()
        a, b = lazy(x, u), fast(x, u)
        assert a == b == in_c(x, u) and all(type(v) is float for v in a)
        np.testing.assert_allclose(a, Phi @ x + Gam @ u, rtol=1e-14, atol=1e-14)
        assert a[2] == x[2]
    assert len(installed) == 1  # compiled once, at the 4th call; kept and used after
    x, u = rng.standard_normal(9).tolist(), rng.standard_normal(4).tolist()
    assert lazy(x, u) == installed[0](x, u) == fast(x, u) == in_c(x, u)
    model = FlexibleDriveModel(DriveParameters(tau_coulomb=TC, current_bandwidth=2000.0))
    P, G = model.discretisation(H / 50, 1)
    for _ in range(5):
        P, G = zoh_double(P, G)
    P32, G32 = model.discretisation(H / 50 * 32, 1)
    # five doublings, each a 9-term product: a few 1e-15 (measured 3.8e-15)
    np.testing.assert_allclose(P, P32, rtol=0, atol=1e-14 * np.abs(P32).max())
    np.testing.assert_allclose(G, G32, rtol=0, atol=1e-14 * np.abs(G32).max())


DETERMINISM_SCRIPT = """
import hashlib, sys
import numpy as np
from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
H = 1e-3
p = DriveParameters(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, b_visc=1e-6,
                    current_bandwidth=2000.0, seed=1, tau_coulomb_load=(1e-4, 0.0, 3e-4),
                    b_visc_load=(1e-6, 0.0, 2e-6), tau_load=(0.0, 0.0, 1e-4))
m = FlexibleDriveModel(p)
out = []
for k in range(6000):
    t = k * H
    u = 0.2 * np.sin(6.0 * t) + 0.05 * np.sin(17.0 * t) + 0.03 * np.sin(95.0 * t)
    o = m.step(float(u) * (t < 4.0), 2e-3 * (2.0 < t < 2.5), H)
    out.append((o.i_a, o.omega_m, o.theta_m, o.omega_m_true, *o.thetas, *o.omegas, o.tau_ref))
# a control: a BLAS product, whose bits do depend on the kernel
r = np.random.default_rng(0)
a, v = r.standard_normal((9, 9)), r.standard_normal(9)
for _ in range(200):
    v = a @ v / 3
print(hashlib.sha256(np.array(out).tobytes()).hexdigest(), hashlib.sha256(v.tobytes()).hexdigest())
"""


def test_trace_bit_identical_under_every_openblas_kernel() -> None:
    """The plant (friction on every body, noise, encoder) run in subprocesses under the
    OpenBLAS kernels this CPU can run: the trace's bytes are the same.  The control (a
    BLAS product computed alongside) shows that the kernels do differ."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    traces, controls, cores = {}, set(), set()
    for core in ("Prescott", "Nehalem", "Sandybridge", "Haswell", "SkylakeX"):
        env = dict(os.environ, OPENBLAS_CORETYPE=core, OPENBLAS_VERBOSE="2",
                   PYTHONPATH=str(root))
        res = subprocess.run([sys.executable, "-c", DETERMINISM_SCRIPT], env=env, cwd=root,
                             capture_output=True, text=True, timeout=300, check=True)
        chosen = [ln for ln in (res.stdout + res.stderr).splitlines() if ln.startswith("Core")]
        cores.add(chosen[0] if chosen else core)
        trace, control = res.stdout.split()[-2:]
        traces[core] = trace
        controls.add(control)
    assert len(cores) >= 3, f"OpenBLAS did not switch kernels: {cores}"
    assert len(controls) >= 2, "the kernels gave the same BLAS bits: the test shows nothing"
    assert len(set(traces.values())) == 1, f"traces differ between kernels: {traces}"


# ---------------------------------------------------------------- properties over drawn rigs
def _drawn_rig():
    """Rigs with Coulomb and viscous friction on drawn bodies, drawn static load torques
    and a drawn current loop, with a drawn current sequence (held 50 ms each)."""
    from hypothesis import strategies as st

    torque = st.floats(0.0, 3e-3)
    return st.tuples(
        st.floats(0.08, 0.3),                           # k
        st.floats(0.0, 5e-4),                           # B
        st.tuples(torque, torque, torque, torque),      # Coulomb on motor, loads 1-3
        st.tuples(*[st.floats(0.0, 2e-5)] * 3),         # load viscous
        st.tuples(*[st.floats(-2e-3, 2e-3)] * 3),       # static load torques
        st.sampled_from([0.0, 0.0, 3000.0]),            # current loop (ideal twice as often)
        st.lists(st.floats(-0.3, 0.3), min_size=10, max_size=10))


def test_drawn_rigs_never_create_energy_and_hold_stuck_bodies_exactly() -> None:
    """Over drawn rigs: at every step the chain's energy never exceeds the work of the
    motor torque and the static torques (checked with the ideal current loop, where the
    motor torque is constant over a step and its work exact); a body at zero speed sits
    exactly still until it moves again; and a JSON state restores bit for bit."""
    import json

    from hypothesis import HealthCheck, given, settings

    @settings(max_examples=25, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(_drawn_rig())
    def check(rig) -> None:  # noqa: ANN001
        k, B, tc, bl, tl, wc, currents = rig
        p = DriveParameters(k=k, B=B, tau_coulomb=tc[0], tau_coulomb_load=tc[1:],
                            b_visc_load=bl, tau_load=tl, current_bandwidth=wc)
        model = FlexibleDriveModel(p)
        q_prev, w_prev = state_of(model.outputs)
        work, worst, saved = 0.0, -np.inf, None
        for k_step in range(500):
            u = currents[k_step // 50]
            if k_step == 250:
                saved = json.loads(json.dumps(model.get_state()))
            o = model.step(u, 0.0, H)
            q, w = state_of(o)
            dq = q - q_prev
            work += p.k_t * u * dq[0] + float(np.dot(tl, dq[1:]))
            worst = max(worst, chain_energy(p, q, w) - work)
            for j in range(4):  # a body at rest now and before has not moved
                if w[j] == 0.0 and w_prev[j] == 0.0:
                    assert q[j] == q_prev[j]
            q_prev, w_prev = q, w
            if k_step == 499:
                last = (o.theta_m, o.thetas, o.omega_m_true, o.omegas)
        if wc == 0.0:
            assert worst <= 1e-15, f"energy exceeded the work by {worst:.3g} J"
        again = FlexibleDriveModel(p)
        again.set_state(saved)
        for k_step in range(250, 500):
            o = again.step(currents[k_step // 50], 0.0, H)
        assert (o.theta_m, o.thetas, o.omega_m_true, o.omegas) == last

    check()
