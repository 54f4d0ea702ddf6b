"""Properties of every block of the controller (``sensorless/``) under drawn inputs.

For bounded measurement sequences (currents within +-i_max, velocities within
+-W_MAX, smooth parts, white noise, jumps to the bounds, optionally quantised to whole
encoder counts), each block's outputs stay finite and every current command stays
within +-i_max; and a state saved at a drawn sample, passed through JSON (as an FMU
serialises it) and restored into a freshly built block (as an FMU restores into a
fresh instance) gives the same outputs bit for bit for the rest of the sequence, and
the same final state.  Law 0's feed-forward is checked against its share of i_max
(``config.FF_SHARE``).

Hypothesis is derandomised (the examples are a function of the test) and keeps no
example database in the tree.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from typing import Any, Callable, Sequence

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, example, given, reject, settings
from hypothesis import strategies as st

from flexdrive_common.errors import ParameterError
from sensorless.config import FF_SHARE, ControllerConfig, DriveData, IdentificationConfig
from sensorless.damped_pid import DampedPid
from sensorless.estimates import ActuatorEstimate
from sensorless.experiments import ActuatorExperiment, ChainExperiment
from sensorless.kalman import ChainEstimates, KalmanChainObserver, KalmanTuning
from sensorless.laws import ControlStart, PaperPid
from sensorless.measurement import CountAngle, Measurement, ReflectedTorqueObserver, Sample
from sensorless.model import DiscreteModel, IdentifiedModel
from sensorless.observers import ObserverBank
from sensorless.supervisor import P_CONTROL, P_FAULT, SensorlessController

H = 1e-3
#: Physical bound of the motor velocity in the drawn sequences (rad/s).
W_MAX = 50.0
#: One count of the 8000 counts/rev encoder (rad).
Q = 2.0 * math.pi / 8000
NOMINAL_J = (5.15299e-4, 5.15299e-4, 6.192707e-4)


def examples(n: int) -> settings:
    """``n`` derandomised examples, no deadline (block construction solves Riccati
    equations), no database."""
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ------------------------------------------------------------------ helpers
def through_json(state: Any) -> Any:
    """The state as an FMU's serialised state gives it back."""
    return json.loads(json.dumps(state))


def bits(x: Any) -> Any:
    """Exact representation for bit-for-bit comparison (NaN and -0.0 included)."""
    kind = type(x)
    if kind is float:  # the common cases first (what the checks below give them)
        return x.hex()
    if kind is list or kind is tuple:
        return [bits(v) for v in x]
    if isinstance(x, bool | int | str) or x is None:
        return x
    if isinstance(x, float | np.floating):
        return float(x).hex()
    if isinstance(x, dict):
        return {k: bits(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return [bits(float(v)) for v in x.ravel()]
    return [bits(v) for v in x]


def flat_floats(x: Any) -> list[float]:
    """Every number in a nested output (bools and ints included)."""
    if type(x) is float:  # the common case first
        return [x]
    if isinstance(x, dict):
        return [v for item in x.values() for v in flat_floats(item)]
    if isinstance(x, list | tuple | np.ndarray):
        return [v for item in x for v in flat_floats(item)]
    return [float(x)]


def restore_check(make: Callable[[], Any], step: Callable[[Any, Any], Any],
                  inputs: Sequence[Any], k: int,
                  same_final_state: Callable[[list[Any]], bool] = lambda outs: True,
                  save_when: Callable[[Any], bool] = lambda block: True) -> list[Any]:
    """Run ``inputs`` through ``make()``, saving its state (through JSON) before the
    first input ``i >= k`` at which ``save_when(block)`` holds (else after the last); a
    second ``make()`` restored from it runs ``inputs[i:]``.  Asserts the same outputs
    bit for bit and (if ``same_final_state(outputs)``) the same final state; returns
    the first run's outputs."""
    a = make()
    outs: list[Any] = []
    saved, at = None, len(inputs)
    for i, x in enumerate(inputs):
        if saved is None and i >= k and save_when(a):
            saved, at = through_json(a.get_state()), i
        outs.append(step(a, x))
    if saved is None:
        saved = through_json(a.get_state())
    b = make()
    b.set_state(saved)
    rest = [step(b, x) for x in inputs[at:]]
    assert bits(rest) == bits(outs[at:]), f"outputs differ after a restore at sample {at}"
    if same_final_state(outs):
        assert json.dumps(b.get_state()) == json.dumps(a.get_state()), "final states differ"
    return outs


@st.composite
def measurements(draw, n_min: int, n_max: int, i_max: float = 2.0) -> list[tuple[float, float]]:
    """(i_a A, omega_m rad/s) per sample: a smooth part, white noise and jumps to the
    bounds, clipped to +-i_max and +-W_MAX; velocities optionally whole counts per
    step.  Long sequences come from a drawn seed (numpy), short ones may be drawn
    value by value."""
    if n_max <= 60 and draw(st.booleans()):
        pairs = draw(st.lists(st.tuples(st.floats(-i_max, i_max), st.floats(-W_MAX, W_MAX)),
                              min_size=n_min, max_size=n_max))
        return [(float(i), float(w)) for i, w in pairs]
    n = draw(st.integers(n_min, n_max))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    t = np.arange(n) * H
    i_smooth, w_smooth = draw(st.floats(0.0, 1.0)), draw(st.floats(0.0, 1.0))
    i_noise, w_noise = draw(st.floats(0.0, 0.5)), draw(st.floats(0.0, 0.5))
    jumps = draw(st.floats(0.0, 0.05))  # share of samples at a bound
    f_i, f_w = rng.uniform(0.5, 60.0, 2)
    i_a = (i_smooth * i_max * np.sin(f_i * t + rng.uniform(0, 6.3))
           + i_noise * i_max * rng.standard_normal(n))
    w = (w_smooth * W_MAX * np.sin(f_w * t + rng.uniform(0, 6.3))
         + w_noise * W_MAX * rng.standard_normal(n))
    for v, bound in ((i_a, i_max), (w, W_MAX)):
        at = rng.random(n) < jumps
        v[at] = bound * rng.choice([-1.0, 1.0], at.sum())
    i_a, w = np.clip(i_a, -i_max, i_max), np.clip(w, -W_MAX, W_MAX)
    if draw(st.booleans()):  # count-difference velocity: whole counts per step
        w = np.trunc(w * H / Q) * Q / H
    return list(zip(i_a.tolist(), w.tolist()))


@st.composite
def models(draw, n: int | None = None) -> IdentifiedModel:
    """An identified model near the rig's (Table 1) with drawn k, B, k_t, friction."""
    n = draw(st.integers(1, 3)) if n is None else n
    B = draw(st.sampled_from([0.0, 1e-6, 8.82e-6, 3e-5]))
    return IdentifiedModel(J_m=2.09e-5, J=NOMINAL_J[:n], k=draw(st.floats(0.08, 0.3)), B=B,
                           k_t=draw(st.floats(0.038, 0.043)),
                           tau_coulomb=draw(st.sampled_from([0.0, 2e-4, 1e-3])),
                           b_visc=draw(st.sampled_from([0.0, 1e-6, 1e-5])))


def samples_of(meas: Measurement, seq: Sequence[tuple[float, float]]) -> list[Sample]:
    """The samples a measurement block makes of ``seq``."""
    return [meas.step(i, w) for i, w in seq]


def assert_finite(outs: Sequence[Any]) -> None:
    vals = np.array(flat_floats(list(outs)), dtype=float)
    bad = np.flatnonzero(~np.isfinite(vals))
    assert bad.size == 0, f"non-finite output(s), first at flat index {bad[:1]}"


def assert_within(u: Sequence[float], i_max: float) -> None:
    u = np.asarray(u, dtype=float)
    assert np.all(np.abs(u) <= i_max), f"command {u[np.argmax(np.abs(u))]} beyond +-{i_max} A"


# ------------------------------------------------------------------ measurement
@examples(40)
@given(w=st.lists(st.floats(-W_MAX, W_MAX), min_size=1, max_size=400),
       theta0=st.floats(-100.0, 100.0), data=st.data())
def test_count_angle_is_the_compensated_sum(w: list[float], theta0: float, data) -> None:
    """The angle is the sum of omega_m h to within rounding of the result (Neumaier:
    |error| <= 2 u |sum| + n u^2 sum|d|), whatever the order of magnitudes; restore."""
    k = data.draw(st.integers(0, len(w)))

    def make() -> CountAngle:
        return CountAngle(theta0)

    outs = restore_check(make, lambda a, x: a.step(x, H), w, k)
    d = [x * H for x in w]
    exact = math.fsum([theta0, *d])
    bound = 2 * math.ulp(abs(exact)) + len(d) * 2.0 ** -104 * (abs(theta0) + math.fsum(map(abs, d)))
    assert abs(outs[-1] - exact) <= bound, (outs[-1], exact)
    assert_finite(outs)


@examples(30)
@given(seq=measurements(1, 400), model=models(), data=st.data())
def test_reflected_torque_observer_bounded_and_restores(seq, model: IdentifiedModel, data) -> None:
    """``tau_hat = lag(u) - J_m g omega`` with ``u = k_t i - friction + J_m g omega``;
    the lag is a convex combination of its inputs (from 0), so |tau_hat| <= max|u| +
    J_m g max|omega|; restore."""
    g = data.draw(st.floats(1.0, 1000.0))
    k = data.draw(st.integers(0, len(seq)))

    def make() -> ReflectedTorqueObserver:
        return ReflectedTorqueObserver(model.J_m, model.k_t, g, H)

    outs = restore_check(make, lambda o, x: o.step(x[0], x[1], model.friction(x[1])), seq, k)
    assert_finite(outs)
    u = [model.k_t * i - model.friction(w) + model.J_m * g * w for i, w in seq]
    bound = max(map(abs, u)) + model.J_m * g * max(abs(w) for _, w in seq)
    assert max(map(abs, outs)) <= bound * (1 + 1e-12)


@examples(30)
@given(seq=measurements(1, 400), model=models(), actuator=st.booleans(), data=st.data())
def test_measurement_finite_and_restores(seq, model: IdentifiedModel, actuator: bool,
                                         data) -> None:
    """Samples are finite, counted (k, t = k h), their angle is the count angle of
    the velocities alone; restore into a fresh block given the same actuator model."""
    k = data.draw(st.integers(0, len(seq)))

    def make() -> Measurement:
        m = Measurement(100.0, H)
        if actuator:
            m.set_actuator(model.J_m, model.k_t, model.tau_coulomb, model.b_visc)
        return m

    outs = restore_check(make, lambda m, x: m.step(*x)._asdict(), seq, k)
    assert_finite(outs)
    angle = CountAngle()
    for j, (o, (i, w)) in enumerate(zip(outs, seq)):
        assert o["k"] == j and o["t"] == j * H and o["i_a"] == i and o["omega_m"] == w
        assert o["theta_m"] == angle.step(w, H)
        if not actuator:
            assert o["tau_ref_hat"] == 0.0


# ------------------------------------------------------------------ experiments
@examples(15)
@given(data=st.data(), i_max=st.floats(0.2, 4.0))
def test_actuator_experiment_bounded_and_restores(data, i_max: float) -> None:
    """Experiment 1 on a short profile (every segment and the end within a few hundred
    samples): commands finite and within +-i_max; records finite, one per sample;
    restore into a fresh experiment."""
    drive = DriveData(i_max=i_max)
    kw = dict(t_ramp=data.draw(st.floats(0.01, 0.06)), t_plateau=data.draw(st.floats(0.02, 0.05)),
              t_rest=data.draw(st.floats(0.0, 0.03)), t_final=data.draw(st.floats(0.0, 0.03)),
              cycloidal=data.draw(st.booleans()))
    kw["t_window"] = 0.5 * kw["t_plateau"]
    n_steps = ActuatorExperiment(drive, **kw).n_steps
    seq = data.draw(measurements(n_steps, n_steps + 20, i_max))
    k = data.draw(st.integers(0, len(seq)))
    samples = samples_of(Measurement(100.0, H), seq)

    first = ActuatorExperiment(drive, **kw)
    made = [first]

    def make() -> ActuatorExperiment:
        return made.pop() if made else ActuatorExperiment(drive, **kw)

    u = restore_check(make, lambda e, s: e.step(s), samples, k)
    assert_finite(u)
    assert_within(u, i_max)
    rec = first.records()
    assert len(rec.i_a) == len(rec.omega_m) == n_steps
    assert_finite([rec.i_a, rec.omega_m])


@examples(15)
@given(data=st.data(), i_max=st.floats(0.2, 4.0), excitation=st.sampled_from([0, 1]))
def test_chain_experiment_bounded_and_restores(data, i_max: float, excitation: int) -> None:
    """Experiment 2 on a short profile (high f_init, short ramps): commands finite and
    within +-i_max, the rigid-motion estimate finite; restore into an experiment built
    as the supervisor rebuilds it (without theta_m0: the state carries it)."""
    drive = DriveData(i_max=i_max)
    ident = IdentificationConfig(f_init=data.draw(st.floats(25.0, 60.0)), excitation=excitation)
    act = ActuatorEstimate(k_t=data.draw(st.floats(0.038, 0.043)), i_coulomb=5e-3, i_visc=1e-4,
                           tau_coulomb=2e-4, b_visc=4e-6)
    kw = dict(t_ramp=data.draw(st.floats(0.02, 0.1)), t_settle=data.draw(st.floats(0.0, 0.1)),
              t_final=data.draw(st.floats(0.0, 0.05)))
    theta_m0 = data.draw(st.floats(-10.0, 10.0))
    n_steps = ChainExperiment(drive, ident, act, **kw).n_steps
    seq = data.draw(measurements(n_steps, n_steps + 20, i_max))
    k = data.draw(st.integers(0, len(seq)))
    meas = Measurement(100.0, H)
    meas.angle.theta = theta_m0
    meas.set_actuator(drive.J_m_nom, act.k_t, *act.friction_coefficients)
    samples = samples_of(meas, seq)
    first = ChainExperiment(drive, ident, act, theta_m0=theta_m0, **kw)
    made = [first]

    def make() -> ChainExperiment:
        return made.pop() if made else ChainExperiment(drive, ident, act, **kw)

    def step(e: ChainExperiment, s: Sample) -> tuple[float, float, float, float]:
        return e.step(s), e.w_hat, e.theta_hat_rigid, e.theta_m0  # theta_m0: the fits read it

    outs = restore_check(make, step, samples, k)
    assert_finite(outs)
    assert_within([o[0] for o in outs], i_max)
    rec = first.records()
    assert rec.theta_m0 == theta_m0 and len(rec.tau_hat) == n_steps


# ------------------------------------------------------------------ observers
def _observer_inputs(data, model: IdentifiedModel, seq, i_max: float) -> list[tuple]:
    """(sample, command applied over the coming step, known motor torque) per step."""
    meas = Measurement(100.0, H)
    meas.set_actuator(model.J_m, model.k_t, model.tau_coulomb, model.b_visc)
    rng = np.random.default_rng(data.draw(st.integers(0, 2 ** 32 - 1)))
    u = np.clip(rng.normal(0.0, data.draw(st.floats(0.0, 1.0)) * i_max, len(seq)), -i_max, i_max)
    tau = [-model.friction(w) for _, w in seq]
    return list(zip(samples_of(meas, seq), u.tolist(), tau))


def _estimates(e: ChainEstimates) -> dict[str, Any]:
    return {"theta": e.theta, "omega": e.omega, "tau_ext": e.tau_ext, "d_motor": e.d_motor,
            "x_next": e.x_next, "theta_count": e.theta_count}


@examples(20)
@given(model=models(), seq=measurements(50, 600), data=st.data())
def test_kalman_observer_finite_and_restores(model: IdentifiedModel, seq, data) -> None:
    """Every estimate finite; restore into a fresh observer on a freshly discretised
    model that started at another angle."""
    tuning = KalmanTuning(encoder_cpr=data.draw(st.sampled_from([0, 8000])))
    theta0 = data.draw(st.floats(-5.0, 5.0))
    inputs = _observer_inputs(data, model, seq, 2.0)
    k = data.draw(st.integers(0, len(inputs)))
    made = [theta0]

    def make() -> KalmanChainObserver:
        return KalmanChainObserver(DiscreteModel(model, H, tuning.t_leak), tuning,
                                   initial_angle=made.pop() if made else 0.0)

    outs = restore_check(make, lambda o, x: _estimates(o.step(*x)), inputs, k)
    assert_finite(outs)


@examples(20)
@given(model=models(), seq=measurements(50, 600), selected=st.sampled_from([0, 1]),
       data=st.data())
def test_observer_bank_finite_and_restores(model: IdentifiedModel, seq, selected: int,
                                           data) -> None:
    """The Kalman filter and the recursive chain (RecursiveObserver) side by side: both
    estimates finite (the recursion's missing velocities are the filter's); restore
    into a fresh bank."""
    cfg = ControllerConfig.from_parameters({"J": model.J, "controlled_mass": model.n,
                                            "observer": selected})
    tuning = KalmanTuning()
    theta0 = data.draw(st.floats(-5.0, 5.0))
    inputs = _observer_inputs(data, model, seq, cfg.drive.i_max)
    k = data.draw(st.integers(0, len(inputs)))
    made = [theta0]

    def make() -> ObserverBank:
        return ObserverBank(cfg, DiscreteModel(model, H, tuning.t_leak), tuning,
                            made.pop() if made else 0.0)

    def step(b: ObserverBank, x: tuple) -> dict[str, Any]:
        sel = b.step(*x)
        assert sel is (b.recursive_est if selected == 1 else b.kalman_est)
        return {"kalman": _estimates(b.kalman_est), "recursive": _estimates(b.recursive_est)}

    outs = restore_check(make, step, inputs, k)
    assert_finite(outs)


# ------------------------------------------------------------------ control laws
@st.composite
def control_params(draw, law: int) -> dict[str, Any]:
    """Flat parameters of the control section: load, set-point, trajectory, gains."""
    par: dict[str, Any] = {"control_law": law, "controlled_mass": draw(st.integers(1, 3)),
                           "trajectory": draw(st.sampled_from([0, 0, 1, 2])),
                           "trajectory_time": draw(st.floats(0.0, 0.3)),
                           "i_max": draw(st.floats(0.3, 3.0))}
    # small set-points make short moves: the end of the move and the hold are reached
    par["theta_ref"] = draw(st.one_of(st.floats(-0.02, 0.02), st.floats(-1.0, 1.0)))
    if par["trajectory"] == 2:
        par["trajectory_time"] = max(par["trajectory_time"], 0.05)
        par["trajectory_freq"] = draw(st.floats(1.0, 3.0))
        par["theta_ref"] = min(abs(par["theta_ref"]), par["i_max"]) or 0.01  # feed-forward <= i_max/2
    if law == 1:  # Eq. 22 needs gains and takes any
        par.update(kp=draw(st.floats(0.1, 3.0)), ki=draw(st.floats(0.0, 3.0)),
                   kd=draw(st.floats(0.0, 0.3)))
    elif draw(st.booleans()):  # law 0 with given gains: mostly ones it can damp
        par.update(kp=draw(st.floats(0.1, 1.5)), ki=draw(st.floats(0.0, 0.5)),
                   kd=draw(st.floats(0.05, 0.3)))
    return par


def require_designable(cfg: ControllerConfig, model: IdentifiedModel) -> None:
    """Reject the example if law 0 refuses the given gains (documented: a closed loop no
    damping can stabilise is refused; the supervisor faults at the start of control)."""
    if cfg.control.control_law != 0 or not cfg.control.gains_given:
        return
    try:
        DampedPid(cfg, DiscreteModel(model, H, KalmanTuning().t_leak), ControlStart(0, 0, 0, 0))
    except ParameterError as err:
        if "unstable" not in str(err):
            raise
        reject()


def _law_inputs(data, n: int, ref: float, steps: int, start: float) -> list[tuple]:
    """(t, estimates, sample) per step: every body's angle converging from ``start``
    towards ``ref`` (rad) with drawn noise, the count angle on the count grid, bounded
    velocities and disturbance torques."""
    rng = np.random.default_rng(data.draw(st.integers(0, 2 ** 32 - 1)))
    noise = data.draw(st.sampled_from([0.0, 1e-5, 1e-3, 0.1]))
    tau_c = data.draw(st.floats(0.005, 0.2))
    m = n + 1
    out = []
    for k in range(steps):
        t = k * H
        base = ref + (start - ref) * math.exp(-t / tau_c)
        theta = base + noise * rng.standard_normal(m)
        omega = np.clip(-(start - ref) / tau_c * math.exp(-t / tau_c)
                        + 100 * noise * rng.standard_normal(m), -W_MAX, W_MAX)
        count = math.floor(theta[0] / Q) * Q
        est = ChainEstimates(theta=theta, omega=omega, tau_ext=float(0.01 * rng.standard_normal()),
                             d_motor=float(0.01 * rng.standard_normal()),
                             x_next=np.concatenate((theta + H * omega, omega)), theta_count=count)
        s = Sample(k, t, float(np.clip(rng.normal(), -2, 2)), float(omega[0]), count, 0.0)
        out.append((t, est, s))
    return out


def _law_test(law_cls, law: int, par: dict[str, Any], model: IdentifiedModel, data) -> None:
    cfg = ControllerConfig.from_parameters({"mode": 2, **par})
    ref = cfg.control.theta_ref
    # a start near the set-point makes a short move: the law reaches its hold
    rigid = data.draw(st.one_of(st.floats(-1.0, 1.0), st.floats(ref - 0.01, ref + 0.01)))
    start = ControlStart(0.0, 0.0, data.draw(st.floats(-1.0, 1.0)), rigid)
    inputs = _law_inputs(data, model.n, ref, data.draw(st.integers(50, 900)), rigid)
    k = data.draw(st.integers(0, len(inputs)))
    tuning = KalmanTuning()
    require_designable(cfg, model)

    def make():
        dm = DiscreteModel(model, H, tuning.t_leak)
        return law_cls(cfg, dm, start) if law == 0 else law_cls(cfg, model, start)

    def step(lw, x: tuple) -> tuple:
        u = lw.step(*x)
        return u, lw.known_torque(), lw.theta_ref_now

    outs = restore_check(make, step, inputs, k)
    assert_finite(outs)
    assert_within([o[0] for o in outs], cfg.drive.i_max)


@examples(20)
@given(par=control_params(0), model=models(n=3), data=st.data())
def test_damped_pid_bounded_and_restores(par: dict[str, Any], model: IdentifiedModel, data) -> None:
    """Law 0 (product tuning or given gains, every trajectory): command finite and
    within +-i_max, also once arrived; restore into a freshly designed law."""
    _law_test(DampedPid, 0, par, model, data)


@examples(20)
@given(par=control_params(1), model=models(n=3), data=st.data())
def test_paper_pid_bounded_and_restores(par: dict[str, Any], model: IdentifiedModel, data) -> None:
    """Law 1 (Eq. 22 as printed): command finite and within +-i_max; restore."""
    _law_test(PaperPid, 1, par, model, data)


@settings(max_examples=10, deadline=None, derandomize=True, database=None,
          phases=[Phase.explicit, Phase.generate])
@example(par={"controlled_mass": 1, "theta_ref": 0.0, "trajectory": 0, "trajectory_time": 0.0,
              "i_max": 2.0}, rigid=0.0025)
@given(par=st.fixed_dictionaries({"controlled_mass": st.integers(1, 3),
                                  "theta_ref": st.floats(-1.5, 1.5),
                                  "trajectory": st.sampled_from([0, 1]),
                                  "trajectory_time": st.floats(0.0, 2.0),
                                  "i_max": st.floats(0.3, 3.0)}),
       rigid=st.floats(-1.5, 1.5))
def test_damped_pid_feedforward_within_its_share(par: dict[str, Any], rigid: float) -> None:
    """config.FF_SHARE is the share of i_max a trajectory's feed-forward may take (the
    rest is the feedback's): law 0's feed-forward current, where it evaluates it (the
    middle of each step), stays within FF_SHARE i_max over the whole reference."""
    cfg = ControllerConfig.from_parameters({"mode": 2, **par})
    model = IdentifiedModel(J_m=2.09e-5, J=NOMINAL_J, k=0.1627, B=0.0, k_t=0.0406)
    law = DampedPid(cfg, DiscreteModel(model, H, KalmanTuning().t_leak),
                    ControlStart(0.0, 0.0, rigid, rigid))
    steps = int(math.ceil(law.traj.t_end / H)) + 2
    peak = max(abs(law.reference((k + 1.5) * H)[1]) for k in range(steps)) / model.k_t
    assert peak <= FF_SHARE * cfg.drive.i_max, (peak, law.traj.to_dict())


# ------------------------------------------------------------------ the whole controller
@pytest.mark.parametrize("law,observer", [(0, 0), (0, 1), (1, 0), (1, 1)])
@examples(6)
@given(data=st.data())
def test_controller_mode2_bounded_and_restores(law: int, observer: int, data) -> None:
    """The supervisor in mode 2 (start values drawn): every output finite, the command
    within +-i_max, a fault final with the command 0 (``fault_reaction`` 0); restore into a fresh controller
    (as an FMU instance)."""
    par = data.draw(control_params(law))
    par.update(mode=2, observer=observer, fault_reaction=0, k_hat_start=data.draw(st.floats(0.08, 0.3)),
               B_hat_start=data.draw(st.sampled_from([0.0, 8.82e-6, 3e-5])),
               tau_coulomb_start=data.draw(st.sampled_from([0.0, 2e-4])),
               b_visc_start=data.draw(st.sampled_from([0.0, 1e-6])))
    cfg = ControllerConfig.from_parameters(par)
    st_ = cfg.start
    require_designable(cfg, IdentifiedModel(J_m=cfg.drive.J_m_nom, J=cfg.drive.J,
                                            k=st_.k_hat_start, B=st_.B_hat_start,
                                            k_t=cfg.drive.k_t_nom, tau_coulomb=st_.tau_coulomb_start,
                                            b_visc=st_.b_visc_start))
    seq = data.draw(measurements(20, 400, cfg.drive.i_max))
    k = data.draw(st.integers(0, len(seq)))

    def step(c: SensorlessController, x: tuple[float, float]) -> dict[str, Any]:
        return asdict(c.step(*x))

    # after a fault the restored controller's measurement block has no disturbance
    # observer (set_state rebuilds none in phase 9) while the original's still has one:
    # no output depends on it, so only the outputs are compared then
    outs = restore_check(lambda: SensorlessController(cfg), step, seq, k,
                         same_final_state=lambda outs: not any(o["fault"] for o in outs))
    assert_finite(outs)
    assert_within([o["i_ref"] for o in outs], cfg.drive.i_max)
    # drawn measurements need not fit the model: the fail-safe may stop the controller,
    # and then it stays stopped with the command 0
    phases = [o["phase"] for o in outs]
    assert set(phases) <= {P_CONTROL, P_FAULT}, set(phases)
    if P_FAULT in phases:
        first = phases.index(P_FAULT)
        assert all(p == P_FAULT and o["fault"] and o["i_ref"] == 0.0
                   for p, o in zip(phases[first:], outs[first:]))
