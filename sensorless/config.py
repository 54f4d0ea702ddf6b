"""Configuration of the sensorless controller: one section per block, each validated once.

The FMU's parameters (``docs/interface.md`` names, SI units) are flat; the blocks
take only their own section.  :meth:`ControllerConfig.from_parameters` maps the flat
names onto the sections and :meth:`ControllerConfig.parameters` back, so the facade
never lists them twice.  Every section checks itself in ``__post_init__``; the few
checks that need two sections (a sine trajectory's current against ``i_max``,
``g_dist`` against the sample time) are in :class:`ControllerConfig`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

from flexdrive_common.errors import ParameterError, require_non_negative, require_positive

#: Table 1 of the paper (SI units): the known load inertias of the rig.
NOMINAL_J = (5.15299e-4, 5.15299e-4, 6.192707e-4)

MODE_FULL, MODE_IDENTIFY, MODE_CONTROL = 0, 1, 2
OBSERVER_KALMAN, OBSERVER_RECURSIVE = 0, 1
LAW_PRODUCT, LAW_PAPER = 0, 1
#: Stiffness used: the impedance fit, Eq. 15 corrected for n loads, Eq. 15 as printed.
K_IMPEDANCE, K_PAPER_CORRECTED, K_PAPER_PRINTED = 0, 1, 2
TRAJ_MOVE, TRAJ_SEGMENTS, TRAJ_SINE = 0, 1, 2
#: Lines of experiment 2's multi-sine: f_init, 2 f_init, ... MULTISINE_LINES f_init.
MULTISINE_LINES = 5
#: ``f_init`` value that asks the chain to place experiment 2's band.
F_INIT_AUTO = -1.0
#: ``dither`` and ``dither_trigger`` value that asks for the encoder's default
#: (:func:`auto_dither_counts`, :func:`auto_dither_trigger`).
DITHER_AUTO = -1.0
#: ``integral_hold``'s default: derived (:attr:`ControlConfig.integral_hold`).
INTEGRAL_HOLD_AUTO = -1.0

#: The resolutions (counts/rev: from, below) where the default dither runs from the
#: moment of rest (:func:`auto_dither_trigger`): around 2000 and 4000 counts/rev, bounded
#: by the geometric means with 1000 and 8000, where the hunting trigger does better
#: (docs/design.md, section 3.7).
DITHER_FROM_REST = (1000.0 * math.sqrt(2.0), 4000.0 * math.sqrt(2.0))
#: From this resolution (counts/rev) on the default dither runs from rest as well: the
#: geometric mean of the rig's 8000 and 16384.  A count there is under half the loads'
#: 0.05 deg, so the dither's own count toggling costs little, while the friction holds a
#: sitting motor off its set-point or lets a soft chain settle by stick-slip without a
#: count moving that the hunting detector would see (widened benchmark, the same saved
#: identifications: 16384-2^20 counts 15 drives better, none worse, over three seeds).
DITHER_FROM_REST_FINE = 8000.0 * math.sqrt(2.0)


def auto_dither_counts(encoder_cpr: int) -> float:
    """The default dither's amplitude (encoder counts) for an encoder of ``encoder_cpr``
    counts/rev: 2 below ``DITHER_FROM_REST[0]`` (1415 counts/rev; there the dither starts
    only once the motor hunts, and a hunting motor needs more), 1.5 from there to 2000,
    2 at 4000, 1.5 from 8000 on, linear between.  A trade: more keeps the motor sliding,
    less feeds the observer less quantisation noise; the best amplitude per resolution
    was measured on the random rigs (docs/design.md, section 3.7)."""
    if encoder_cpr < DITHER_FROM_REST[0]:
        return 2.0
    if encoder_cpr <= 2000:
        return 1.5
    if encoder_cpr <= 4000:
        return 1.5 + 0.5 * (encoder_cpr - 2000) / 2000.0
    if encoder_cpr >= 8000:
        return 1.5
    return 2.0 - 0.5 * (encoder_cpr - 4000) / 4000.0


#: The default hunting trigger (counts) outside :data:`DITHER_FROM_REST`.
DITHER_TRIGGER_COUNTS = 1.5


def auto_dither_trigger(encoder_cpr: int) -> float:
    """When the default dither starts for an encoder of ``encoder_cpr`` counts/rev, as a
    ``dither_trigger`` (counts; 0: from the moment of rest): from rest within
    :data:`DITHER_FROM_REST` (1415-5656 counts/rev) and from
    :data:`DITHER_FROM_REST_FINE` (11314) on, elsewhere once the motor hunts (more than
    :data:`DITHER_TRIGGER_COUNTS` counts).  Why: at 2000 and 4000 counts a motor that
    toggles one count edge, which no hunting window sees, still carries the count
    noise's command into the chain; on a finer encoder the friction holds a motor that
    no window sees move off its set-point; at the rig's 8000 counts and at 1000 a motor
    that sits is best left alone (docs/design.md, section 3.7)."""
    if DITHER_FROM_REST[0] <= encoder_cpr < DITHER_FROM_REST[1] or encoder_cpr >= DITHER_FROM_REST_FINE:
        return 0.0
    return DITHER_TRIGGER_COUNTS


#: Share of ``i_max`` a trajectory's feed-forward may take (the rest is the feedback's):
#: the LQR of a flexible chain is not stable under a saturated command.
FF_SHARE = 0.5


def _choice(name: str, value: int, allowed: dict[int, str]) -> None:
    if value not in allowed:
        raise ParameterError(name, value, "must be " + ", ".join(f"{k} ({v})" for k, v in allowed.items()))


@dataclass(frozen=True)
class DriveData:
    """What the data sheet and the user know of the drive (not the plant's truth).

    Attributes:
        J_m_nom: nominal rotor inertia (kg m^2).
        k_t_nom: nominal torque constant (N m/A).
        J: known load inertias (kg m^2), n >= 1.
        i_max: current limit of the command (A).
        sample_time: the communication step every block is designed for (s).
        encoder_cpr: encoder resolution (counts/rev); 0 = ideal encoder.
    """

    J_m_nom: float = 2.09e-5
    k_t_nom: float = 0.0406
    J: tuple[float, ...] = NOMINAL_J
    i_max: float = 2.0
    sample_time: float = 1e-3
    encoder_cpr: int = 8000

    def __post_init__(self) -> None:
        require_positive("J_m_nom", self.J_m_nom)
        require_positive("k_t_nom", self.k_t_nom)
        if len(self.J) < 1:
            raise ParameterError("J", self.J, "at least one load inertia")
        for i, Ji in enumerate(self.J, start=1):
            require_positive(f"J[{i}]", Ji)
        require_positive("i_max", self.i_max)
        require_positive("sample_time", self.sample_time)
        if int(self.encoder_cpr) != self.encoder_cpr or self.encoder_cpr < 0:
            raise ParameterError("encoder_cpr", self.encoder_cpr, "must be an integer >= 0")

    @property
    def n(self) -> int:
        """Number of load inertias."""
        return len(self.J)

    @property
    def count(self) -> float:
        """One encoder count (rad); 0 for an ideal encoder."""
        return 2.0 * math.pi / self.encoder_cpr if self.encoder_cpr > 0 else 0.0


@dataclass(frozen=True)
class MeasurementConfig:
    """Disturbance-observer and velocity-filter cut-offs (rad/s), Table 1: 100, 100."""

    g_dist: float = 100.0
    g_lpf: float = 100.0

    def __post_init__(self) -> None:
        require_positive("g_dist", self.g_dist)
        require_positive("g_lpf", self.g_lpf)


@dataclass(frozen=True)
class IdentificationConfig:
    """The off-line experiments.

    Attributes:
        f_init: fundamental of experiment 2's excitation (rad/s), Table 1: 1.  -1 (the
            default, :data:`F_INIT_AUTO`): placed by the chain itself
            (:func:`sensorless.experiments.band_for`): a first run at 1 rad/s, then
            again on the band whose top line sits where the rig's does against the
            identified first mode, until the band stands.
        excitation: 0 the paper's single sine at ``f_init``; 1 a multi-sine on
            ``f_init .. MULTISINE_LINES f_init``.
        k_source: the stiffness the controller uses: 0 the impedance fit, 1 Eq. 15
            corrected for n loads, 2 Eq. 15 as printed (both on the band below 4 rad/s).
        travel_limit: the farthest the motor's reference may turn from its start in the
            experiments (rad; 0: it turns freely); within it both oscillate about the start
            (:class:`~sensorless.experiments.ActuatorExperiment`,
            :class:`~sensorless.experiments.ChainExperiment`), and one that cannot fit is
            refused before it starts (:func:`sensorless.plan.check_travel`).  The user's choice.
    """

    f_init: float = -1.0
    excitation: int = 1
    k_source: int = K_IMPEDANCE
    travel_limit: float = 0.0

    def __post_init__(self) -> None:
        if self.f_init != F_INIT_AUTO:
            require_positive("f_init", self.f_init)
        _choice("excitation", self.excitation, {0: "sine", 1: "multi-sine"})
        require_non_negative("travel_limit", self.travel_limit)
        _choice("k_source", self.k_source, {K_IMPEDANCE: "impedance fit",
                                            K_PAPER_CORRECTED: "Eq. 15 corrected for n",
                                            K_PAPER_PRINTED: "Eq. 15 as printed"})

    @property
    def auto_band(self) -> bool:
        """True when the chain places the band (``f_init`` -1)."""
        return self.f_init == F_INIT_AUTO

    def top_line(self, f_init: float) -> float:
        """Highest excitation line (rad/s) at the fundamental ``f_init``."""
        return f_init * (MULTISINE_LINES if self.excitation == 1 else 1)


@dataclass(frozen=True)
class StartValues:
    """Mode 2's model: what an earlier identification found (SI units)."""

    k_hat_start: float = 0.1627
    B_hat_start: float = 8.82e-6
    tau_coulomb_start: float = 0.0
    b_visc_start: float = 0.0
    current_bandwidth_start: float = 0.0

    def __post_init__(self) -> None:
        # k_hat_start > 0 only where it is used: mode 2 (ControllerConfig)
        for f in ("k_hat_start", "B_hat_start", "tau_coulomb_start", "b_visc_start",
                  "current_bandwidth_start"):
            require_non_negative(f, getattr(self, f))


@dataclass(frozen=True)
class ObserverConfig:
    """The observers.

    Attributes:
        observer: which flexible-motion estimate is fed back: 0 Kalman, 1 the recursive chain.
        model_current: what drives the Kalman observer's model: 0 the controller's own
            command, 1 the measured current ``i_a`` (it includes the current loop's lag
            and the current limit).
        observers: which observers run: 0 only the one fed back (the recursive chain
            needs the Kalman filter beside it), 1 both (the FMU outputs both estimates;
            with 0 the other's outputs are NaN).
    """

    observer: int = OBSERVER_KALMAN
    model_current: int = 1
    observers: int = 1

    def __post_init__(self) -> None:
        _choice("observers", self.observers, {0: "the selected one", 1: "both"})
        _choice("model_current", self.model_current, {0: "command", 1: "measured i_a"})
        _choice("observer", self.observer, {OBSERVER_KALMAN: "Kalman",
                                            OBSERVER_RECURSIVE: "recursive chain"})


@dataclass(frozen=True)
class ControlConfig:
    """The control law and the reference.

    Attributes:
        control_law: 0 the product's (PID on the estimate with active damping of every
            mode, feed-forward); 1 Eq. 22 exactly as printed.
        controlled_mass: which load's estimate is fed back, 1..n.
        theta_ref: set-point of the controlled load (rad), relative to the start.
        kp, ki, kd: PID gains on the estimated error (A/rad, A/(rad s), A s/rad);
            all three 0 in law 0: the product's own tuning.
        trajectory: 0 a move to ``theta_ref`` (law 0: smooth over ``trajectory_time``;
            law 1: a step), 1 the multi-segment trajectory of Fig. 10a, 2 a sine of
            amplitude ``theta_ref`` at ``trajectory_freq`` (Fig. 10b).
        trajectory_time: duration of the smooth move (s), or the sine's fade-in.
        trajectory_freq: angular frequency of the sine (rad/s).
        fail_safe: 1 the controller checks that its model fits and stops itself where it
            does not (:mod:`sensorless.monitor`); 0 never (to measure a law as it is).
        dither: law 0, once the reference has come to rest: the motor's amplitude of a
            sinusoidal dither (encoder counts; 0 off, and off with an ideal encoder), so
            the motor never sticks in its friction and its count keeps crossing edges
            (:mod:`sensorless.dither`); -1 (:data:`DITHER_AUTO`, the default): the
            amplitude measured best for the encoder (:func:`auto_dither_counts`; 2
            counts against a high friction, :func:`sensorless.dither.dither_counts`).
        dither_freq: the dither's frequency (Hz), above twice the chain's highest mode;
            the period is rounded to a whole number of samples.  -1 (the default):
            :data:`~sensorless.dither.DITHER_PER_TOP_MODE` times the identified chain's
            highest mode (50 Hz on the rig), at most a quarter of the sample rate, lower
            (and then the default amplitude smaller) where the dither's current would
            exceed 0.8 of ``i_max`` (:func:`~sensorless.dither.dither_plan`).
        dither_trigger: the dither starts once the motor, 1 s after the reference came
            to rest, spans more than this many counts within three of the last six 0.25 s
            windows (it hunts; a motor that sits toggles one count edge), and runs on;
            0: it runs from the moment of rest; -1 (:data:`DITHER_AUTO`, the default):
            the start measured best for the encoder (:func:`auto_dither_trigger`: from
            rest from 1415 to 5656 and from 11314 counts/rev on, 1.5 counts elsewhere).
        integral_hold: law 0: the integrator holds its value from this long (s) after
            the reference came to rest, and integrates again for a while when the torque
            the observer holds changes (:mod:`sensorless.integral`: at rest the integral
            and the motor's friction make a stick-slip limit cycle); 0: it always
            integrates; -1 (:data:`INTEGRAL_HOLD_AUTO`, the default): the rig's 2 s in the
            law's time, which follows the identified first mode
            (:attr:`sensorless.damped_pid.ControlOptions.integral_hold`): a softer chain
            settles its integral more slowly.
        fault_reaction: on a fault (phase 9): 1 hold the motor at its angle at the fault
            (:mod:`sensorless.fault_reaction`), 0 release it (command 0 at once).
        fault_hold_time: the hold releases this long after the fault (s); 0: never.
        tau_load_start: mode 2's static load-side torque (N m, +theta, like
            ``tau_ext``; ``tau_load_hat`` of an identification): the observer starts
            with the chain deflected by it.
    """

    control_law: int = LAW_PRODUCT
    controlled_mass: int = 3
    theta_ref: float = math.pi / 2
    kp: float = 0.0
    ki: float = 0.0
    kd: float = 0.0
    trajectory: int = TRAJ_MOVE
    trajectory_time: float = 2.0
    trajectory_freq: float = 2.0
    fail_safe: int = 1
    dither: float = DITHER_AUTO
    dither_freq: float = DITHER_AUTO
    dither_trigger: float = DITHER_AUTO
    integral_hold: float = -1.0
    fault_reaction: int = 1
    fault_hold_time: float = 0.0
    tau_load_start: float = 0.0

    def __post_init__(self) -> None:
        _choice("fail_safe", self.fail_safe, {0: "off", 1: "on"})
        _choice("fault_reaction", self.fault_reaction, {0: "release", 1: "hold"})
        require_non_negative("fault_hold_time", self.fault_hold_time)
        if not math.isfinite(self.tau_load_start):
            raise ParameterError("tau_load_start", self.tau_load_start, "must be finite")
        if self.integral_hold != INTEGRAL_HOLD_AUTO:
            require_non_negative("integral_hold", self.integral_hold)
        if self.dither != DITHER_AUTO:
            require_non_negative("dither", self.dither)
        if self.dither_freq != DITHER_AUTO:
            require_positive("dither_freq", self.dither_freq)
        if self.dither_trigger != DITHER_AUTO:
            require_non_negative("dither_trigger", self.dither_trigger)
        _choice("control_law", self.control_law, {LAW_PRODUCT: "the product's",
                                                  LAW_PAPER: "Eq. 22 as printed"})
        if not math.isfinite(self.theta_ref):
            raise ParameterError("theta_ref", self.theta_ref, "must be finite")
        for f in ("kp", "ki", "kd", "trajectory_time"):
            require_non_negative(f, getattr(self, f))
        if self.control_law == LAW_PAPER and self.kp == self.ki == self.kd == 0.0:
            raise ParameterError("kp", self.kp, "Eq. 22 (control_law = 1) needs gains: kp, ki, "
                                 "kd are all 0")
        _choice("trajectory", self.trajectory, {TRAJ_MOVE: "move", TRAJ_SEGMENTS: "segments",
                                                TRAJ_SINE: "sine"})
        if self.trajectory == TRAJ_SINE:
            require_positive("trajectory_freq", self.trajectory_freq)
            require_positive("trajectory_time", self.trajectory_time)

    @property
    def gains_given(self) -> bool:
        """True when the user chose the PID gains (any of them non-zero)."""
        return not (self.kp == self.ki == self.kd == 0.0)


@dataclass(frozen=True)
class EstimationTestConfig:
    """Fig. 7's estimation test: ``forcing_amplitude`` > 0 (A) replaces control by a
    multi-sine current through the resonances."""

    forcing_amplitude: float = 0.0

    def __post_init__(self) -> None:
        require_non_negative("forcing_amplitude", self.forcing_amplitude)


_SECTIONS = ("drive", "measurement", "identification", "start", "observer", "control", "test")


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controller is told, by section; nothing about the plant's truth."""

    mode: int = MODE_FULL
    drive: DriveData = field(default_factory=DriveData)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    identification: IdentificationConfig = field(default_factory=IdentificationConfig)
    start: StartValues = field(default_factory=StartValues)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    test: EstimationTestConfig = field(default_factory=EstimationTestConfig)

    def __post_init__(self) -> None:
        _choice("mode", self.mode, {MODE_FULL: "identify then control",
                                    MODE_IDENTIFY: "identify only", MODE_CONTROL: "control only"})
        d, c = self.drive, self.control
        if self.mode == MODE_CONTROL:
            require_positive("k_hat_start", self.start.k_hat_start)
        if not 1 <= c.controlled_mass <= d.n:
            raise ParameterError("controlled_mass", c.controlled_mass, f"must be in 1..{d.n}")
        if self.measurement.g_dist * d.sample_time > 1.0:
            raise ParameterError("g_dist", self.measurement.g_dist,
                                 f"too high for the sample time {d.sample_time} s "
                                 "(g_dist * sample_time must be <= 1)")
        if c.trajectory == TRAJ_SINE:
            need = (d.J_m_nom + sum(d.J)) * abs(c.theta_ref) * c.trajectory_freq ** 2 / d.k_t_nom
            if need > FF_SHARE * d.i_max:
                raise ParameterError("trajectory_freq", c.trajectory_freq,
                                     f"a sine of {c.theta_ref:g} rad at this frequency needs "
                                     f"{need:.3g} A of feed-forward, more than {FF_SHARE:g} x "
                                     f"i_max = {FF_SHARE * d.i_max:g} A")

    @property
    def n(self) -> int:
        """Number of load inertias."""
        return self.drive.n

    @property
    def h(self) -> float:
        """Sample time (s)."""
        return self.drive.sample_time

    # ------------------------------------------------------------ flat parameters
    @classmethod
    def from_parameters(cls, par: dict[str, Any]) -> "ControllerConfig":
        """Build from the FMU's flat parameter names (``J`` a sequence); unknown names
        raise :class:`ParameterError`."""
        rest = dict(par)
        kw: dict[str, Any] = {}
        if "mode" in rest:
            kw["mode"] = int(rest.pop("mode"))
        for sec, typ in _section_types().items():
            names = {f.name: f.type for f in fields(typ)}
            args = {k: rest.pop(k) for k in list(rest) if k in names}
            if "J" in args:
                args["J"] = tuple(float(v) for v in args["J"])
            kw[sec] = typ(**args)
        if rest:
            name = sorted(rest)[0]
            raise ParameterError(name, rest[name], "is not a parameter of the controller")
        return cls(**kw)

    def parameters(self) -> dict[str, Any]:
        """The flat parameter names and values (inverse of :meth:`from_parameters`)."""
        out: dict[str, Any] = {"mode": self.mode}
        for sec in _SECTIONS:
            part = getattr(self, sec)
            out.update({f.name: getattr(part, f.name) for f in fields(part)})
        return out


def _section_types() -> dict[str, type]:
    return {"drive": DriveData, "measurement": MeasurementConfig,
            "identification": IdentificationConfig, "start": StartValues,
            "observer": ObserverConfig, "control": ControlConfig, "test": EstimationTestConfig}
