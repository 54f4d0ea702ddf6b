"""Trace primitives the kinds' metrics share (:mod:`harness.kinds`: each kind's own
metrics are in its module).

A trace is a mapping ``name -> numpy array`` with ``"time"`` (s) and the recorded
variables prefixed by their FMU (``plant.theta[3]``, ``controller.theta_hat[3]``).
Angles in the results are in degrees where the name says ``_deg``; everything else SI.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from flexdrive_common.errors import FlexDriveError

Trace = Mapping[str, np.ndarray]

#: The controller's phases (INTERFACE.md, its `phase` output): identified, the motor
#: released (mode 1 ends here); control of the loads; the forcing test (Fig. 7); fault.
IDENTIFIED_PHASE, CONTROL_PHASE, FORCING_PHASE, FAULT_PHASE = 3, 4, 5, 9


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
        last = int(phase[-1]) if phase.size else None
        why = ("it stopped itself (phase 9, fault: `flexdrive run` prints its message)"
               if last == FAULT_PHASE else f"its last phase was {last}")
        raise MetricError(f"the controller never entered its control phase ({CONTROL_PHASE}): "
                          + why)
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
