"""No hidden units in sensorless/: every module-level constant and dataclass default is
listed here as dimensionless, as the user's choice, as data the user tells, as the
paper's, or as a rig value the drive's scales carry (sensorless.scales) with its
dimension; a new one that is not listed fails.  The carried ones are checked for their
dimension: on a drive scaled in torque by S and in time by F they scale by
S^a F^(2a - b) (a torque is N m, a time s; the current is the same on both drives).
tests/test_invariance.py shows the whole controller then behaves as on the rig.
"""
from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import pkgutil

import pytest

import sensorless
from sensorless.config import ControllerConfig, DriveData
from sensorless.damped_pid import ControlOptions, LqrWeights
from sensorless.kalman import KalmanTuning
from sensorless.monitor import MonitorConfig
from sensorless.scales import DriveScales

DIMENSIONLESS = "dimensionless (a count, a ratio, a choice, an angle in rad, a per-step pole)"
USER = "the user's choice (an FMU parameter, documented with its default)"
TOLD = "what the user tells of the drive (an FMU parameter)"
OUTPUT = "an output or a result (starts at 0)"
PAPER = "the paper's rig, for the paper's own method (k_source 1, 2; Eq. 15's band)"
RIG = "the rig's data, the calibration the scales are relative to"
CARRIED = "a rig value the drive's scales carry (dimension checked below)"

KIND = {
    # config
    "config.NOMINAL_J": TOLD, "config.DriveData.J_m_nom": TOLD, "config.DriveData.k_t_nom": TOLD,
    "config.DriveData.J": TOLD, "config.DriveData.i_max": TOLD, "config.DriveData.sample_time": TOLD,
    "config.DriveData.encoder_cpr": TOLD,
    "config.MeasurementConfig.g_dist": USER, "config.MeasurementConfig.g_lpf": USER,
    "config.IdentificationConfig.travel_limit": USER,
    "config.StartValues.k_hat_start": USER, "config.StartValues.B_hat_start": USER,
    "config.StartValues.tau_coulomb_start": USER, "config.StartValues.b_visc_start": USER,
    "config.StartValues.current_bandwidth_start": USER,
    "config.ControlConfig.theta_ref": USER, "config.ControlConfig.kp": USER,
    "config.ControlConfig.ki": USER, "config.ControlConfig.kd": USER,
    "config.ControlConfig.trajectory_time": USER, "config.ControlConfig.trajectory_freq": USER,
    "config.ControlConfig.integral_hold": USER,
    "config.EstimationTestConfig.forcing_amplitude": USER,
    # the rig's calibration
    "experiments.F_INIT_RIG": RIG, "scales.RIG_SAMPLE_TIME": RIG, "scales.RIG_MOTOR_INERTIA": RIG, "experiments.W1_RIG": RIG,
    "fits.B_UNIT_RIG": CARRIED, "fits.PAPER_BAND": PAPER,
    "excitation.MOTOR_LOOP_WN": CARRIED, "excitation.MOTOR_LOOP_KD": CARRIED,
    "excitation.MOTOR_LOOP_KI_PER_KP": CARRIED, "excitation.MOTOR_LOOP_GVEL_H": DIMENSIONLESS,
    "excitation.MOTOR_LOOP_KD_MAX_H": DIMENSIONLESS, "excitation.MOTOR_LOOP_PASSIVE_H": DIMENSIONLESS,
    "excitation.MOTOR_LOOP_GVEL_MAX_H": DIMENSIONLESS,
    "excitation.MOTOR_LOOP_COUNT_TORQUE_SHARE": DIMENSIONLESS,
    "laws.FORCING_LINES": CARRIED, "laws.FORCING_WB": CARRIED,
    "kalman.W_EXT": CARRIED,
    **{f"damped_pid.LqrWeights.{f}": CARRIED for f in ("w_energy", "w_pos", "w_int")},
    **{f"damped_pid.ControlOptions.{f}": CARRIED for f in (
        "friction_eps", "hunt_after", "hunt_window", "hold_torque", "hold_tau", "hold_again",
        "dither_ramp", "integral_hold")},
    **{f"kalman.KalmanTuning.{f}": CARRIED for f in ("w_motor", "w_load", "w_dm", "t_leak", "t_bias")},
    **{f"monitor.MonitorConfig.{f}": CARRIED for f in ("t_limit", "t_window", "t_settle")},
}


def _found() -> dict[str, object]:
    """Every module-level constant (upper case) and dataclass default that is a number or
    a tuple of numbers, by ``module.NAME`` / ``module.Class.field``."""
    out: dict[str, object] = {}
    for m in pkgutil.iter_modules(sensorless.__path__):
        mod = importlib.import_module(f"sensorless.{m.name}")
        tree = ast.parse(inspect.getsource(mod))
        own = {t.id for node in tree.body if isinstance(node, (ast.Assign, ast.AnnAssign))
               for t in (node.targets if isinstance(node, ast.Assign) else [node.target])
               if isinstance(t, ast.Name)} | {e.id for node in tree.body if isinstance(node, ast.Assign)
                                               for t in node.targets if isinstance(t, ast.Tuple)
                                               for e in t.elts if isinstance(e, ast.Name)}
        for name, v in vars(mod).items():
            if name not in own:  # imported from another module: listed there
                continue
            if name.isupper() and isinstance(v, (int, float, tuple)) and not isinstance(v, bool):
                if not (isinstance(v, tuple) and not all(isinstance(x, (int, float)) for x in v)):
                    out[f"{m.name}.{name}"] = v
        for name, obj in vars(mod).items():
            if inspect.isclass(obj) and dataclasses.is_dataclass(obj) and obj.__module__ == mod.__name__:
                for f in dataclasses.fields(obj):
                    if isinstance(f.default, (int, float, tuple)) and not isinstance(f.default, bool):
                        out[f"{m.name}.{name}.{f.name}"] = f.default
    return out


def _is_zero_or_flag(name: str, v: object) -> bool:
    """Outputs and results that start at 0, integer switches and enumerations, -1 'auto'
    markers, and angles, counts and ratios are dimensionless."""
    return v == 0 or v == () or isinstance(v, int) or v == -1.0


#: dimensionless by what they are (ratios, counts, angles, per-step poles) - named, so a
#: new one must be looked at
RATIOS = {
    "config.DITHER_FROM_REST", "config.DITHER_FROM_REST_FINE", "config.DITHER_TRIGGER_COUNTS", "config.FF_SHARE",
    "current.POLE_IDEAL", "current.POLE_MAX", "damped_pid.LqrWeights.r_du",
    "damped_pid.ControlOptions.demand_eps", "dither.DITHER_PER_TOP_MODE",
    "dither.DITHER_FRICTION_RATIO", "excitation.MOTOR_LOOP_KD_PER_SQRT_KJ",
    "experiments.BAND_TOLERANCE_OCTAVES", "excitation.MULTISINE_MIN_STEPS", "dither.HIGH_FRICTION_COUNTS", "fits._DECADE_20",
    "kalman.KalmanTuning.sigma_angle", "monitor.MonitorConfig.duty_limit",
    "monitor.MonitorConfig.margin", "monitor.MonitorConfig.angle_still",
    "monitor.MonitorConfig.still_counts", "monitor.MonitorConfig.innovation_counts",
    "monitor.MonitorConfig.sigma", "monitor.MonitorConfig.k_ci_max", "monitor.MonitorConfig.scale_range",
    # the prediction check's horizon and window, in periods of the identified first mode
    "monitor.MonitorConfig.prediction_horizon", "monitor.MonitorConfig.prediction_window",
    # shares of i_max, per top mode, counts; a share of a run's samples
    "dither.DITHER_CURRENT_SHARE", "dither.DITHER_MIN_PER_TOP_MODE", "dither.DITHER_MIN_COUNTS",
    "experiments.SATURATION_SHARE_MAX", "experiments.DUTY_MAX", "experiments.EXP1_SLOWDOWN_STEP",
    "fault_reaction.HOLD_DUTY_MAX", "fault_reaction.HOLD_SLOWDOWN_MAX",
    # an unmodelled motor damping per the drive's inertia / time; fractions of it
    "robustness.MOTOR_DAMPING_MARGIN", "robustness.MARGIN_POINTS", "robustness.LIMIT_CYCLE_COUNTS",
    # the count noise's command per i_max; experiment 1's current-loop probe per i_max
    "robustness.COUNT_NOISE_COMMAND_SHARE", "experiments.CURRENT_PROBE_SHARE",
}


def test_every_constant_is_accounted_for() -> None:
    found = _found()
    unlisted = [n for n, v in found.items()
                if n not in KIND and n not in RATIOS and not _is_zero_or_flag(n, v)]
    assert not unlisted, f"constants with a unit nobody derived or documented: {unlisted}"
    stale = [n for n in [*KIND, *RATIOS] if n not in found]
    assert not stale, f"listed here but gone from sensorless/: {stale}"


def _scaled_drive(S: float, F: float) -> DriveScales:
    d = DriveData()
    return DriveScales.of(DriveData(J_m_nom=S * d.J_m_nom, k_t_nom=S * F * F * d.k_t_nom,
                                    J=tuple(S * j for j in d.J), sample_time=d.sample_time / F))


@pytest.mark.parametrize("S,F", [(8.0, 1.0), (1.0, 4.0), (0.125, 0.5)])
def test_the_carried_defaults_scale_with_their_dimension(S: float, F: float) -> None:
    """N m^a s^b scales by S^a F^(2a - b) (a torque by S F^2, a time by 1/F)."""
    sc = _scaled_drive(S, F)

    def check(value: float, rig: float, torque: float = 0.0, time: float = 0.0) -> None:
        assert value == pytest.approx(rig * S ** torque * F ** (2 * torque - time), rel=1e-12)

    w, w0 = LqrWeights().scaled(sc), LqrWeights()
    check(w.w_energy, w0.w_energy, torque=-1)  # per J = N m (the command in A on both)
    check(w.w_pos, w0.w_pos)
    check(w.w_int, w0.w_int, time=-2)
    o, o0 = ControlOptions().scaled(sc), ControlOptions()
    check(o.friction_eps, o0.friction_eps, time=-1)
    for name in ("hunt_after", "hunt_window", "hold_tau", "hold_again", "dither_ramp"):
        check(getattr(o, name), getattr(o0, name), time=1)
    # a time, never shorter than the rig's (ControlOptions.integral_hold)
    assert o.integral_hold == pytest.approx(o0.integral_hold * max(1.0, 1.0 / F), rel=1e-12)
    check(o.hold_torque, o0.hold_torque, torque=1)
    k, k0 = KalmanTuning().scaled(sc), KalmanTuning()
    check(k.w_motor, k0.w_motor, torque=1, time=0.5)
    check(k.w_dm, k0.w_dm, torque=1, time=-0.5)
    check(k.w_ext, k0.w_ext, torque=1, time=-0.5)
    check(k.t_leak, k0.t_leak, time=1)
    m, m0 = MonitorConfig().scaled(sc), MonitorConfig()
    check(m.t_window, m0.t_window, time=1)
    assert m.t_limit == pytest.approx(min(m0.t_limit, m0.t_limit / F), rel=1e-12)


def test_the_rig_is_its_own_scale() -> None:
    """On the rig every factor is exactly 1: its defaults are the measured values."""
    sc = DriveScales.of(ControllerConfig().drive)
    assert sc.factor(torque=1, time=1, current=2) == 1.0
    assert LqrWeights().scaled(sc) == LqrWeights()
    assert KalmanTuning().scaled(sc) == KalmanTuning()
