"""Configuration of the sensorless controller: one small dataclass, validated once.

Names follow ``../shared/INTERFACE.md``; SI units throughout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flexdrive_common.errors import ParameterError, require_non_negative, require_positive

#: Table 1 of the paper (SI units): nominal actuator data and the known load inertias.
NOMINAL_J = (5.15299e-4, 5.15299e-4, 6.192707e-4)

MODE_FULL, MODE_IDENTIFY, MODE_CONTROL = 0, 1, 2
#: Lines of experiment 2's multi-sine: f_init, 2 f_init, ... MULTISINE_LINES f_init.
MULTISINE_LINES = 5
#: Highest excitation line allowed, as a fraction of the first mode of the chain
#: (J_m_nom, J, k_hat_start): the rigid-motion range of the paper's Fig. 5.
MAX_LINE_OF_FIRST_MODE = 0.6
#: Share of ``i_max`` a trajectory's feed-forward may take (the rest is the feedback's):
#: the LQR of a flexible chain is not stable under a saturated command.
FF_SHARE = 0.5
OBSERVER_KALMAN, OBSERVER_RECURSIVE = 0, 1


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controller is told; nothing about the plant's true values.

    Attributes:
        J_m_nom: nominal rotor inertia (kg m^2), the data sheet's.
        k_t_nom: nominal torque constant (N m/A), the data sheet's.
        J: known load inertias (kg m^2), n >= 1.
        g_dist: disturbance-observer cut-off (rad/s), Table 1: 100.
        g_lpf: velocity-filter cut-off (rad/s), Table 1: 100.
        f_init: fundamental of the identification excitation (rad/s), Table 1: 1.
        mode: 0 identify then control, 1 identify only, 2 control with the start values.
        k_hat_start, B_hat_start: stiffness (N m/rad) and damping (N m s/rad) for mode 2.
        tau_coulomb_start, b_visc_start: motor friction (N m, N m s/rad) for mode 2
            (what experiment 1 identified; 0 = none known).
        controlled_mass: which load's estimate is controlled, 1..n.
        theta_ref: set-point of the controlled load (rad), relative to the start.
        kp, ki, kd: dimensionless factors on the designed LQR weights of the controlled
            load's position, integral and velocity (1 = as designed; 0 = none).
        i_max: current limit (A).
        observer: 0 the Kalman observer feeds the controller, 1 the paper's recursive chain.
        sample_time: the communication step the observers are designed for (s).
        trajectory_time: duration of the smooth move to ``theta_ref`` (s); 0 = a step.
        excitation: experiment 2's input: 0 the paper's single sine at ``f_init``,
            1 a Fourier-synthesised multi-sine on multiples of ``f_init`` below the
            first resonance.
        encoder_cpr: the drive's encoder resolution (counts/rev; data sheet), which
            sets the observer's measurement noise and the controller's dead band;
            0 = an ideal encoder.
        trajectory: the controlled load's reference: 0 a smooth move to ``theta_ref``
            over ``trajectory_time``; 1 a multi-segment trajectory (Fig. 10a: up by
            ``theta_ref``, back by half of it, up by half again, ending at
            ``theta_ref``); 2 a sine of amplitude ``theta_ref`` at ``trajectory_freq``
            about the start angle (Fig. 10b), faded in over ``trajectory_time``.
        trajectory_freq: angular frequency of the sine trajectory (rad/s).
        forcing_amplitude: when > 0 (A), the control phase is replaced by the
            estimation test of Fig. 7: a multi-sine current with energy at the
            resonances under a weak collocated motor loop, both observers running.
    """

    J_m_nom: float = 2.09e-5
    k_t_nom: float = 0.0406
    J: tuple[float, ...] = NOMINAL_J
    g_dist: float = 100.0
    g_lpf: float = 100.0
    f_init: float = 1.0
    mode: int = MODE_FULL
    k_hat_start: float = 0.1627
    B_hat_start: float = 8.82e-6
    tau_coulomb_start: float = 0.0
    b_visc_start: float = 0.0
    controlled_mass: int = 3
    theta_ref: float = math.pi / 2
    kp: float = 1.0
    ki: float = 1.0
    kd: float = 1.0
    i_max: float = 2.0
    observer: int = OBSERVER_KALMAN
    sample_time: float = 1e-3
    trajectory_time: float = 2.0
    excitation: int = 1
    encoder_cpr: int = 8000
    trajectory: int = 0
    trajectory_freq: float = 2.0
    forcing_amplitude: float = 0.0

    @property
    def n(self) -> int:
        """Number of load inertias."""
        return len(self.J)

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first invalid parameter."""
        require_positive("J_m_nom", self.J_m_nom)
        require_positive("k_t_nom", self.k_t_nom)
        if self.n < 1:
            raise ParameterError("J", self.J, "at least one load inertia")
        for i, Ji in enumerate(self.J, start=1):
            require_positive(f"J[{i}]", Ji)
        for name in ("g_dist", "g_lpf", "f_init", "i_max", "sample_time"):
            require_positive(name, getattr(self, name))
        if self.mode not in (MODE_FULL, MODE_IDENTIFY, MODE_CONTROL):
            raise ParameterError("mode", self.mode, "must be 0, 1 or 2")
        if self.mode == MODE_CONTROL:
            require_positive("k_hat_start", self.k_hat_start)
        for name in ("B_hat_start", "tau_coulomb_start", "b_visc_start"):
            require_non_negative(name, getattr(self, name))
        if not 1 <= self.controlled_mass <= self.n:
            raise ParameterError("controlled_mass", self.controlled_mass, f"must be in 1..{self.n}")
        if self.trajectory not in (0, 1, 2):
            raise ParameterError("trajectory", self.trajectory, "must be 0 (move), 1 (segments) or 2 (sine)")
        if self.trajectory == 2:
            require_positive("trajectory_freq", self.trajectory_freq)
            require_positive("trajectory_time", self.trajectory_time)
            need = ((self.J_m_nom + sum(self.J)) * abs(self.theta_ref) * self.trajectory_freq ** 2
                    / self.k_t_nom)
            if need > FF_SHARE * self.i_max:
                raise ParameterError("trajectory_freq", self.trajectory_freq,
                                     f"a sine of {self.theta_ref:g} rad at this frequency needs "
                                     f"{need:.3g} A of feed-forward, more than {FF_SHARE:g} x "
                                     f"i_max = {FF_SHARE * self.i_max:g} A")
        if self.encoder_cpr < 0:
            raise ParameterError("encoder_cpr", self.encoder_cpr, "must be >= 0")
        for name in ("kp", "ki", "kd", "trajectory_time", "forcing_amplitude"):
            require_non_negative(name, getattr(self, name))
        if not math.isfinite(self.theta_ref):
            raise ParameterError("theta_ref", self.theta_ref, "must be finite")
        if self.observer not in (OBSERVER_KALMAN, OBSERVER_RECURSIVE):
            raise ParameterError("observer", self.observer, "must be 0 (Kalman) or 1 (recursive)")
        if self.excitation not in (0, 1):
            raise ParameterError("excitation", self.excitation, "must be 0 (sine) or 1 (multi-sine)")
        if self.mode != MODE_CONTROL:
            from flexdrive_common.chain import modal_frequencies

            top = self.f_init * (MULTISINE_LINES if self.excitation == 1 else 1)
            w1 = float(modal_frequencies(self.J_m_nom, self.J, self.k_hat_start)[0])
            if self.k_hat_start > 0 and top > MAX_LINE_OF_FIRST_MODE * w1:
                raise ParameterError("f_init", self.f_init,
                                     f"experiment 2's highest line {top:g} rad/s must stay below "
                                     f"{MAX_LINE_OF_FIRST_MODE:g} x the first mode ({w1:.3g} rad/s "
                                     "for J_m_nom, J and k_hat_start): no energy at the resonances")
        if self.g_dist * self.sample_time > 1.0:
            raise ParameterError("g_dist", self.g_dist,
                                 f"too high for the sample time {self.sample_time} s "
                                 "(g_dist * sample_time must be <= 1)")
