"""Metrics of a recorded run against the plant's ground truth.

A trace is a mapping ``name -> numpy array`` with ``"time"`` (s) and the recorded
variables prefixed by their FMU (``plant.theta[3]``, ``controller.theta_hat[3]``).
Angles in the results are in degrees where the name says ``_deg``; everything else SI.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from flexdrive_common.errors import FlexDriveError

Trace = Mapping[str, np.ndarray]

#: Controller phase in which the loop controls the loads (INTERFACE.md: `phase` 4, control).
CONTROL_PHASE = 4


class MetricError(FlexDriveError):
    """A metric cannot be computed from the trace (a signal or a phase is missing)."""


def signal(trace: Trace, name: str) -> np.ndarray:
    """The recorded signal ``name``, or a :class:`MetricError` naming what is there."""
    try:
        return np.asarray(trace[name], dtype=float)
    except KeyError:
        near = [k for k in trace if name.split(".")[-1].split("[")[0] in k][:8]
        raise MetricError(f"signal {name!r} was not recorded (similar: {near})") from None


def control_start(trace: Trace) -> float:
    """Time (s) at which the controller entered its control phase."""
    phase = signal(trace, "controller.phase")
    idx = np.flatnonzero(phase == CONTROL_PHASE)
    if idx.size == 0:
        raise MetricError("the controller never entered its control phase")
    return float(signal(trace, "time")[idx[0]])


def window(trace: Trace, t0: float, t1: float | None = None) -> np.ndarray:
    """Boolean mask of the samples with ``t0 <= time <= t1``."""
    t = signal(trace, "time")
    mask = t >= t0 - 1e-12
    if t1 is not None:
        mask &= t <= t1 + 1e-12
    if not mask.any():
        raise MetricError(f"no samples between {t0} s and {t1} s")
    return mask


def rms(x: np.ndarray) -> float:
    """Root mean square."""
    return float(np.sqrt(np.mean(np.square(x))))


def estimation_errors(trace: Trace, n: int, observer: str = "", t0: float = 0.0,
                      t1: float | None = None) -> list[float]:
    """RMS error (rad) of each load's estimate against the truth over [t0, t1].

    ``observer`` is ``""`` (the estimate fed back), ``"kalman"`` or ``"recursive"``.
    """
    m = window(trace, t0, t1)
    name = "controller.theta_hat" + (f"_{observer}" if observer else "")
    return [rms(signal(trace, f"{name}[{i}]")[m] - signal(trace, f"plant.theta[{i}]")[m])
            for i in range(1, n + 1)]


@dataclass(frozen=True)
class SetpointMetrics:
    """How a set-point move ended, on the plant's true angles."""

    final_error_deg: float
    residual_p2p_deg: tuple[float, ...]
    settling_time: float
    overshoot_pct: float


def setpoint_metrics(trace: Trace, load: int, n: int, theta_ref: float,
                     band_deg: float = 0.05, last: float = 1.0) -> SetpointMetrics:
    """Final error, residual vibration, settling time and overshoot of a set-point run.

    Args:
        load: the controlled load (1..n).
        theta_ref: its set-point (rad).
        band_deg: settling band around the set-point (deg).
        last: length of the final window for the error and the peak-to-peak (s).
    """
    t = signal(trace, "time")
    t_start = control_start(trace)
    end = window(trace, t[-1] - last)
    th = signal(trace, f"plant.theta[{load}]")
    final = math.degrees(float(np.mean(th[end])) - theta_ref)
    p2p = tuple(math.degrees(float(np.ptp(signal(trace, f"plant.theta[{i}]")[end])))
                for i in range(1, n + 1))
    ctl = window(trace, t_start)
    err = np.degrees(th[ctl] - theta_ref)
    outside = np.flatnonzero(np.abs(err) > band_deg)
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] == err.size - 1:
        settle = math.inf
    else:
        settle = float(t[ctl][outside[-1] + 1] - t_start)
    start_angle = float(th[ctl][0])
    move = theta_ref - start_angle
    if abs(move) > 0:
        over = float(np.max((th[ctl] - theta_ref) * math.copysign(1.0, move)))
        overshoot = max(0.0, 100.0 * over / abs(move))
    else:
        overshoot = 0.0
    return SetpointMetrics(final, p2p, settle, overshoot)


def tracking_errors(trace: Trace, load: int, t0: float, t1: float | None = None) -> tuple[float, float]:
    """RMS and peak (deg) of the true angle of ``load`` minus the controller's reference."""
    m = window(trace, t0, t1)
    e = signal(trace, f"plant.theta[{load}]")[m] - signal(trace, "controller.theta_ref_traj")[m]
    return math.degrees(rms(e)), math.degrees(float(np.max(np.abs(e))))


def relative_error(estimate: float, truth: float) -> float:
    """``(estimate - truth) / truth``."""
    return (estimate - truth) / truth


def final_value(trace: Trace, name: str) -> float:
    """The last recorded value of ``name``."""
    return float(signal(trace, name)[-1])


def spread(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation."""
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def rigid_motion_fitted(trace: Trace, phase: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The rigid-motion estimate of Eq. (10) with its integration constants fitted.

    The FMU's ``theta_hat_rigid`` runs on line with ``c1 = c2 = 0``; any constant bias
    of ``tau_ref_hat`` (friction left over, N m) then grows as ``t^2``.  As in the
    identification, ``c1 t + c2`` and a constant-torque term ``c0 t^2`` are fitted by
    least squares to the motor angle over the experiment (the joint deflection the
    motor angle adds averages out).  Returns the experiment's mask and the estimate
    (rad).
    """
    m = signal(trace, "controller.phase") == phase
    if not m.any():
        raise MetricError(f"phase {phase} is not in the trace")
    t = signal(trace, "time")[m]
    raw = signal(trace, "controller.theta_hat_rigid")[m]
    tt = t - t[0]
    A = np.column_stack([np.ones_like(tt), tt, tt ** 2])
    c, *_ = np.linalg.lstsq(A, signal(trace, "plant.theta_m")[m] - raw, rcond=None)
    return m, raw + A @ c
