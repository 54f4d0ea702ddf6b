"""The two off-line identification experiments against the plant's true parameters.

Each plant runs experiment 1 then experiment 2 in a plain Python closed loop with the
drive's one-step delay (the command computed at step k acts over [t_{k+1}, t_{k+2}]).
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from sensorless.config import DriveData, IdentificationConfig
from sensorless.estimates import ActuatorEstimate, ChainEstimate, identify
from sensorless.experiments import ActuatorExperiment, ChainExperiment
from sensorless.fits import (driving_point_impedance, fit_actuator, fit_chain, stiffness_gamma,
                             told_stiffness)
from sensorless.measurement import FirstOrderLag, Measurement
from plant_models.flexible_drive_model import DEFAULT_J, DriveParameters, FlexibleDriveModel
from plain_loops import chain_experiment

H = 1e-3
REAL = dict(encoder_cpr=8000, current_noise=2e-3, tau_coulomb=2e-4, seed=7)
J3 = (DEFAULT_J[0], DEFAULT_J[1], 1.2e-3)
PLANTS = {
    "realistic": (DriveParameters(**REAL), DEFAULT_J),
    "realistic_bw2000": (DriveParameters(**REAL, current_bandwidth=2000.0), DEFAULT_J),
    "k0.12": (DriveParameters(**REAL, k=0.12), DEFAULT_J),
    "k0.22_B5e-5": (DriveParameters(**REAL, k=0.22, B=5e-5), DEFAULT_J),
    "J3": (DriveParameters(**REAL, J=J3), J3),
    "kt5_Jm10": (DriveParameters(**REAL, k_t=0.0406 * 1.05, J_m=2.09e-5 * 1.1), DEFAULT_J),
    "friction": (DriveParameters(**{**REAL, "tau_coulomb": 1e-3}, b_visc=1e-5), DEFAULT_J),
    # a static torque on the last load from the start, of either sign, and a Coulomb
    # torque on it (bearing friction: it flips with the direction of motion)
    "load+1mNm": (DriveParameters(**REAL, tau_load=(0.0, 0.0, 1e-3)), DEFAULT_J),
    "load-1mNm": (DriveParameters(**REAL, tau_load=(0.0, 0.0, -1e-3)), DEFAULT_J),
    "load_coulomb": (DriveParameters(**REAL, tau_coulomb_load=(0.0, 0.0, 3e-4)), DEFAULT_J),
    # a cheap drive: a 2000-count encoder and 3x the rig's Coulomb friction
    "coarse": (DriveParameters(**{**REAL, "encoder_cpr": 2000, "tau_coulomb": 6e-4}), DEFAULT_J),
}
#: a rig whose load inertias the controller is told 2 % off each (as the random rigs'
#: range allows), with its k_t 5 % and J_m 10 % off the data sheet
TOLD_OFF = (DriveParameters(**REAL, k_t=0.0406 * 1.05, J_m=2.09e-5 * 1.1),
            (DEFAULT_J[0] * 1.02, DEFAULT_J[1] * 0.98, DEFAULT_J[2] * 1.02))


G_DIST = 100.0
MULTISINE, SINE = 1, 0


def _run(exp, plant: FlexibleDriveModel, meas: Measurement) -> list[float]:
    """Closed loop with the one-step delay; returns the commands."""
    u_prev = 0.0
    y = plant.outputs
    out = []
    while not exp.done:
        u = exp.step(meas.step(y.i_a, y.omega_m))
        out.append(u)
        y = plant.step(u_prev, 0.0, H)
        u_prev = u
    return out


def chain_fit(exp: ChainExperiment, drive: DriveData, act: ActuatorEstimate) -> ChainEstimate:
    return fit_chain(exp.records(), exp.windows, exp.lines_w, drive, act, G_DIST, exp.multisine)


_CACHE: dict[tuple, tuple] = {}


def identified(name: str, excitation: int = MULTISINE):
    key = (name, excitation)
    if key not in _CACHE:
        p, J = (TOLD_OFF if name == "told_off" else PLANTS[name] if name in PLANTS
                else (DriveParameters(), DEFAULT_J))
        drive = DriveData(J=J)
        plant = FlexibleDriveModel(p)
        e1, m1 = ActuatorExperiment(drive), Measurement(G_DIST, H)
        _run(e1, plant, m1)
        act = fit_actuator(e1.records(), e1.plateaus, e1.J_total)
        end1 = plant.outputs
        e2, m2 = chain_experiment(drive, act, excitation, theta_m0=m1.angle.value)
        _run(e2, plant, m2)
        _CACHE[key] = (p, drive, e1, act, end1, e2, chain_fit(e2, drive, act), plant.outputs)
    return _CACHE[key]


@pytest.mark.parametrize("name", list(PLANTS))
def test_stiffness_within_half_percent_and_in_ci(name: str) -> None:
    p, cfg, _, act, _, _, ch, _ = identified(name)
    assert abs(ch.k_hat / p.k - 1) < 0.005, ch.k_hat
    assert abs(ch.k_hat - p.k) <= ch.k_ci, (ch.k_hat, ch.k_ci)
    assert ch.k_ci / p.k < 0.005  # the interval is informative too
    model = identify(act, ch, cfg)
    assert model.k == ch.k_hat and model.J == tuple(cfg.J) and model.J_m == cfg.J_m_nom
    # the torque scale gives k_t (5 % off the nominal in "kt5_Jm10")
    assert abs(model.k_t / p.k_t - 1) < 0.003, model.k_t


def test_a_scaled_plant_is_invisible_from_the_motor() -> None:
    """Why k_hat cannot beat the inertias the controller is told: scaling every
    inertia, k, B, k_t and every friction of a plant by the same c leaves its equations
    (divided by c) and so its currents and counts as they were.  Both experiments on
    the rig and on the rig scaled by 1.02 (the controller told the rig's inertias for
    both) record the same motor-side signals and identify the same k_hat, so on the
    scaled plant k_hat is 2 % low: the told inertias set the scale (benchmarks/
    random_rigs.py: with each told within 2 %, k_hat's error follows their sum's)."""
    c = 1.02
    base = DriveParameters(**REAL)
    scaled = replace(base, J_m=c * base.J_m, J=tuple(c * j for j in base.J), k=c * base.k,
                     B=c * base.B, k_t=c * base.k_t, tau_coulomb=c * base.tau_coulomb,
                     b_visc=c * base.b_visc)
    drive = DriveData(J=DEFAULT_J)
    out = []
    for p in (base, scaled):
        plant = FlexibleDriveModel(p)
        e1, m1 = ActuatorExperiment(drive), Measurement(G_DIST, H)
        _run(e1, plant, m1)
        act = fit_actuator(e1.records(), e1.plateaus, e1.J_total)
        e2, m2 = chain_experiment(drive, act, MULTISINE, theta_m0=m1.angle.value)
        _run(e2, plant, m2)
        out.append((e2.records(), chain_fit(e2, drive, act), act))
    (r0, ch0, a0), (r1, ch1, a1) = out
    assert np.max(np.abs(r1.omega_m - r0.omega_m)) <= 1e-9 * np.max(np.abs(r0.omega_m))
    assert abs(ch1.k_hat / ch0.k_hat - 1) < 1e-6 and abs(a1.k_t / a0.k_t - 1) < 1e-6
    assert abs(ch0.k_hat / base.k - 1) < 0.005  # the rig itself: identified
    assert abs(ch1.k_hat / scaled.k - (1 / c)) < 0.005  # its scaled copy: 2 % low


def test_stiffness_is_as_exact_as_the_told_inertias_allow() -> None:
    """With the load inertias told 2 % off (+, -, +), k_hat is off the true k by more
    than 0.5 %, and within 0.1 % of the stiffness the fit finds on the exact, noise-free
    impedance of the same plant with the same told inertias (fits.told_stiffness): the
    error is what the controller is told, not the identification's.  Over 200 random
    rigs (benchmarks/random_rigs.py, seed 3) k_hat is within 0.26 % of it, median
    0.055 %."""
    p, drive, _, act, _, e2, ch, _ = identified("told_off")
    k_told = told_stiffness(e2.lines_w, p.J_m, p.J, p.k, p.B, p.b_visc, drive)
    assert abs(k_told / p.k - 1) > 0.005, k_told  # the told inertias' share: > 0.5 %
    assert abs(ch.k_hat / k_told - 1) < 0.001, (ch.k_hat, k_told)


@pytest.mark.parametrize("name", ["realistic", "load+1mNm", "load-1mNm", "friction"])
def test_load_torque_is_an_unknown_of_the_fit(name: str) -> None:
    """Experiment 1's momentum balance carries a constant load-side torque as its own
    unknown: it is found to 0.05 mN m (5 % of 1 mN m; 0 where there is none) and does
    not leak into the friction (Coulomb within 0.05 mN m of the truth)."""
    p, _, _, act, _, _, _, _ = identified(name)
    truth = sum(p.tau_load) if p.tau_load else 0.0
    assert abs(act.tau_load - truth) < 5e-5, (act.tau_load, truth)
    assert abs(act.tau_coulomb - p.tau_coulomb) < 5e-5, act.tau_coulomb


@pytest.mark.parametrize("name", ["realistic", "friction", "load+1mNm", "load-1mNm", "coarse"])
def test_friction(name: str) -> None:
    """Coulomb within 15 % + 2e-5 N m; viscous within 1e-5 N m s/rad (6e-5 N m at the
    top plateau speed): the viscous part is the weak one (see the report)."""
    p, cfg, _, act, _, _, ch, _ = identified(name)
    model = identify(act, ch, cfg)
    assert abs(model.tau_coulomb - p.tau_coulomb) <= 0.15 * p.tau_coulomb + 2e-5
    assert abs(act.b_visc - p.b_visc) <= 1e-5
    assert abs(act.k_t / p.k_t - 1) < 0.01  # experiment 1 alone


def test_b_is_reported_with_an_interval() -> None:
    """B is barely identifiable below the first mode (NOTES.md): only its interval is
    asserted to be finite and positive; the report gives the numbers."""
    *_, ch, _ = identified("k0.22_B5e-5")
    assert np.isfinite(ch.B_hat) and 0.0 < ch.B_ci < 1e-3


@pytest.mark.parametrize("excitation", [SINE, MULTISINE])
def test_paper_regression_bias_and_gamma_correction_on_ideal_data(excitation: int) -> None:
    """Eq. (15) as printed returns k/gamma (NOTES.md: -38 % on the rig); gamma fixes it.

    Ideal data: ideal plant and exact actuator data (k_t true, no friction), so that
    only the rigid-motion assumption is tested, not experiment 1 (the paper's method
    moves k by ~60 % per 1 % of k_t error at 1 rad/s, NOTES.md)."""
    p = DriveParameters()
    drive = DriveData()
    act = ActuatorEstimate(k_t=p.k_t, i_coulomb=0.0, i_visc=0.0, tau_coulomb=0.0, b_visc=0.0)
    exp, meas = chain_experiment(drive, act, excitation)
    _run(exp, FlexibleDriveModel(p), meas)
    ch = chain_fit(exp, drive, act)
    g = stiffness_gamma(drive.J)
    assert g == pytest.approx(1.61, abs=0.01)
    assert ch.k_hat_paper_raw / p.k - 1 == pytest.approx(1 / g - 1, abs=0.04)
    assert abs(ch.k_hat_paper / p.k - 1) < 0.05
    if excitation == MULTISINE:
        assert abs(ch.k_hat / p.k - 1) < 0.001  # the impedance fit: no rigid assumption


def test_durations_and_return_to_start() -> None:
    p, _, e1, _, end1, e2, _, end2 = identified("realistic")
    assert e1.duration <= 10.0 and e2.duration <= 30.0
    assert abs(end1.theta_m) < 0.1 and np.max(np.abs(end1.theta)) < 0.1
    assert np.max(np.abs(end1.omega)) < 0.5
    assert abs(end2.theta_m) < 0.05 and np.max(np.abs(end2.theta)) < 0.05
    assert np.max(np.abs(end2.omega)) < 0.2


@pytest.mark.parametrize("n_loads", [1, 3])
def test_the_multisine_takes_its_share_of_the_torque_at_any_sample_time(n_loads: int) -> None:
    """On a band above the rig's (a stiffer chain) the multi-sine's lines take the same
    share of the peak torque whatever the sample time (their angle falls with the band
    squared): the experiments' time, no shorter than the rig's in samples, sets the
    ramps and settling, not the torque.  (A single load at 2 ms had its lines at a fifth
    of that share, on a 500-count encoder a fraction of a count: k undetermined.)  The
    peak current is the reference's rigid-body torque (plan.chain_needs), the same
    quantity on both."""
    from sensorless.plan import chain_needs
    from sensorless.config import ControllerConfig

    def share(h: float) -> float:
        cfg = ControllerConfig.from_parameters({"J": list(DEFAULT_J[:n_loads]), "sample_time": h,
                                                "controlled_mass": 1})
        e = ChainExperiment(cfg.drive, cfg.identification, ActuatorEstimate.nominal(cfg.drive),
                            f_init=8.0)
        return chain_needs(cfg, e).peak_current / cfg.drive.i_max

    assert share(2e-3) == pytest.approx(share(1e-3), rel=0.05)
    assert share(1e-3) > 0.2


def test_no_reversal_in_analysis_windows() -> None:
    *_, e2, _, _ = identified("realistic")
    w = np.asarray(e2.omega_m)
    for a, b in e2.windows:
        assert np.all(np.sign(w[a:b]) == np.sign(w[a]))


def test_impedance_is_rigid_at_low_frequency() -> None:
    """Z(jw) -> -w^2 (J_m + sum J) as w -> 0; next term -w^4 sum S_j^2 / k."""
    J, k = DEFAULT_J, 0.1627
    w = np.array([0.01, 0.1])
    Z = driving_point_impedance(w, 0.0, J, k, 0.0)
    S = np.cumsum(np.asarray(J)[::-1])[::-1]
    approx = -w ** 2 * S[0] - w ** 4 * np.sum(S ** 2) / k
    assert np.allclose(Z.real, approx, rtol=1e-6)


@pytest.mark.parametrize("cls", ["actuator", "chain"])
def test_state_restore_is_bit_exact(cls: str) -> None:
    drive = DriveData()
    p = DriveParameters(**REAL)
    act = ActuatorEstimate(k_t=0.0406, i_coulomb=2e-4 / 0.0406, i_visc=0.0,
                           tau_coulomb=2e-4, b_visc=0.0)
    # The restored chain experiment is built as the supervisor rebuilds it (without
    # theta_m0): the state must carry everything.
    def make(**kw):
        if cls == "actuator":
            m = Measurement(G_DIST, H)
            return ActuatorExperiment(drive), m
        return chain_experiment(drive, act, t_settle=0.5, **kw)
    (exp, meas), plant = make(theta_m0=0.25), FlexibleDriveModel(p)
    u_prev, y = 0.0, plant.outputs
    for _ in range(2500):
        u = exp.step(meas.step(y.i_a, y.omega_m))
        y = plant.step(u_prev, 0.0, H)
        u_prev = u
    saved = json.loads(json.dumps((exp.get_state(), meas.get_state())))
    psaved = json.loads(json.dumps(plant.get_state()))
    runs = []
    for attempt in range(2):
        if attempt:
            exp, meas = make()
            exp.set_state(saved[0])
            meas.set_state(saved[1])
            plant.set_state(psaved)
        up, yy, us = u_prev, plant.outputs, []
        for _ in range(1500):
            u = exp.step(meas.step(yy.i_a, yy.omega_m))
            us.append(u)
            yy = plant.step(up, 0.0, H)
            up = u
        if cls == "chain":
            us.append(exp.theta_hat_rigid)
            us += [exp.theta_m0, exp.tau_hat[-1], exp.i_a[-1]]
        runs.append(us)
    assert runs[0] == runs[1]


def test_results_round_trip() -> None:
    _, _, _, act, _, _, ch, _ = identified("realistic")
    assert ActuatorEstimate.from_dict(json.loads(json.dumps(act.to_dict()))) == act
    assert ChainEstimate.from_dict(json.loads(json.dumps(ch.to_dict()))) == ch


@pytest.mark.parametrize("f_init", [1.0, 4.0])
def test_online_rigid_motion_estimate_fig5(f_init: float) -> None:
    """Eq. (10) with c1 = c2 = 0 follows every load (lagged by the DOB's filter) at
    1 rad/s within 3 % of the sine's amplitude; at 4 rad/s the chain flexes and it does
    not (paper Fig. 5).  Exact actuator data, ideal plant: only the rigid assumption
    is tested."""
    p = DriveParameters()
    drive = DriveData()
    act = ActuatorEstimate(k_t=p.k_t, i_coulomb=0.0, i_visc=0.0, tau_coulomb=0.0, b_visc=0.0)
    meas = Measurement(G_DIST, H)
    meas.set_actuator(drive.J_m_nom, act.k_t, *act.friction_coefficients)
    exp = ChainExperiment(drive, IdentificationConfig(f_init=f_init, excitation=SINE), act,
                          t_settle=0.0, sine_amplitude=2.0)
    plant = FlexibleDriveModel(p)
    lags = [FirstOrderLag(G_DIST, H) for _ in p.J]
    u_prev, y, err = 0.0, plant.outputs, 0.0
    for _ in range(8000):
        u = exp.step(meas.step(y.i_a, y.omega_m))
        for lag, th in zip(lags, y.theta):
            err = max(err, abs(exp.theta_hat_rigid - lag.step(float(th))))
        y = plant.step(u_prev, 0.0, H)
        u_prev = u
    if f_init == 1.0:
        assert err < 0.03 * 2.0
    else:
        assert err > 0.1 * 2.0


def test_bad_parameters_are_refused() -> None:
    from flexdrive_common.errors import ParameterError

    drive = DriveData()
    act = ActuatorEstimate(k_t=0.0406, i_coulomb=0.0, i_visc=0.0, tau_coulomb=0.0, b_visc=0.0)
    with pytest.raises(ParameterError, match="excitation = 2"):
        IdentificationConfig(excitation=2)
    with pytest.raises(ParameterError, match="drift"):
        ChainExperiment(drive, IdentificationConfig(), act, drift=0.9)
    with pytest.raises(ParameterError, match="speeds"):
        ActuatorExperiment(drive, speeds=(6.0, 2.0))
    with pytest.raises(ParameterError, match="before done"):
        ActuatorExperiment(drive).records()  # not done yet


def test_fits_are_pure_functions_of_the_records() -> None:
    """A fit neither needs nor changes anything but its arguments: the same records
    give the same estimate twice, with either window first, and the records stay."""
    p, drive, _, act, _, e2, ch, _ = identified("realistic")
    rec = e2.records()
    before = rec.i_a.copy()
    again = fit_chain(rec, e2.windows, e2.lines_w, drive, act, G_DIST, True)
    assert again == ch
    swapped = fit_chain(rec, e2.windows[::-1], e2.lines_w, drive, act, G_DIST, True)
    # the same minimum reached along another path: least_squares stops at xtol = 1e-8
    assert swapped.k_hat == pytest.approx(ch.k_hat, rel=1e-7)
    assert np.array_equal(rec.i_a, before)


def test_an_undetermined_parameter_has_an_infinite_interval() -> None:
    """A Jacobian column that is exactly zero (the fit's residual does not move with k:
    a band far below a very stiff chain's first mode) gives k an infinite half-width,
    not an error that stopped the identification; the other parameters keep the
    half-widths of the fit without k (the same least squares on the remaining columns)."""
    from scipy.stats import t as student_t
    from sensorless.fits import half_widths
    rng = np.random.default_rng(3)
    J = rng.normal(size=(10, 3))
    fun = rng.normal(size=10)
    J[:, 0] = 0.0
    ci = half_widths(J, fun)
    assert ci[0] == np.inf
    Jl = J[:, 1:]
    cov = float(np.sum(fun ** 2)) / 7 * np.linalg.inv(Jl.T @ Jl)
    assert ci[1:] == pytest.approx(student_t.ppf(0.975, 7) * np.sqrt(np.diag(cov)), rel=1e-9)
