"""Plain model of the flexible multi-inertia drive (no FMI here).

A DC motor (rotor inertia ``J_m``, torque constant ``k_t``) drives ``n`` load inertias
through identical spring/damper joints, with the actuator's imperfections: a first-order
current loop, current-sensor noise, Coulomb and viscous motor friction, an incremental
encoder and an external torque on the last load.  See ``README.md`` beside this file for
the equations and the numerical choices.

The linear part is advanced exactly over each step (zero-order hold of the inputs, one
matrix exponential per step size, cached).  Coulomb friction is the only nonlinearity;
it is a constant torque while the motor slips in one direction, and a constraint while
it sticks, so the step is split into sub-steps only when the motor is at or reaches zero
speed within the step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexdrive_common.chain import chain_state_space, zoh
from flexdrive_common.errors import (ParameterError, require_finite_input,
                                     require_non_negative, require_positive)

#: Table 1 of the paper in SI units (NOTES.md: 10 mm lever arm for k and B).
DEFAULT_J = (5.15299e-4, 5.15299e-4, 6.192707e-4)


@dataclass(frozen=True)
class DriveParameters:
    """Physical parameters of the plant, SI units; defaults are the paper's rig.

    Attributes:
        J_m: rotor inertia (kg m^2), Table 1: 209 g cm^2.
        J: load inertias (kg m^2), Table 1: 5152.99, 5152.99, 6192.707 g cm^2.
        k: joint stiffness (N m/rad), Table 1's 1.627 kN/m at a 10 mm lever arm.
        B: joint damping (N m s/rad), Table 2's 0.0882 N s/m at the same arm.
        k_t: torque constant (N m/A), Table 1: 40.6 mN m/A.
        tau_coulomb: Coulomb friction on the motor (N m).
        b_visc: viscous friction on the motor (N m s/rad).
        current_bandwidth: current-loop bandwidth (rad/s); 0 means ideal (i = i_ref).
        current_noise: standard deviation of the current sensor's noise (A).
        encoder_cpr: encoder counts per revolution; 0 means an ideal encoder.
        seed: seed of the current-sensor noise.
        friction_substeps: sub-steps per communication step used near zero speed.
    """

    J_m: float = 2.09e-5
    J: tuple[float, ...] = DEFAULT_J
    k: float = 0.1627
    B: float = 8.82e-6
    k_t: float = 0.0406
    tau_coulomb: float = 0.0
    b_visc: float = 0.0
    current_bandwidth: float = 0.0
    current_noise: float = 0.0
    encoder_cpr: int = 0
    seed: int = 0
    friction_substeps: int = 50

    @property
    def n(self) -> int:
        """Number of load inertias."""
        return len(self.J)

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first invalid parameter."""
        if len(self.J) < 1:
            raise ParameterError("J", self.J, "the chain needs at least one load inertia")
        require_positive("J_m", self.J_m)
        for i, Ji in enumerate(self.J, start=1):
            require_positive(f"J[{i}]", Ji)
        require_positive("k", self.k)
        require_positive("k_t", self.k_t)
        for name in ("B", "tau_coulomb", "b_visc", "current_bandwidth", "current_noise"):
            require_non_negative(name, getattr(self, name))
        if int(self.encoder_cpr) != self.encoder_cpr or self.encoder_cpr < 0:
            raise ParameterError("encoder_cpr", self.encoder_cpr, "must be an integer >= 0")
        if int(self.friction_substeps) != self.friction_substeps or self.friction_substeps < 1:
            raise ParameterError("friction_substeps", self.friction_substeps,
                                 "must be an integer >= 1")


@dataclass
class _Propagator:
    """Cached exact discretisation for one (sub-)step length."""

    slip_phi: np.ndarray
    slip_gamma: np.ndarray
    stick_phi: np.ndarray
    stick_gamma: np.ndarray


@dataclass
class PlantOutputs:
    """Everything the plant reports at the end of a step (SI units)."""

    i_a: float
    omega_m: float
    theta_m: float
    omega_m_true: float
    theta: np.ndarray
    omega: np.ndarray
    tau_ref: float
    i_motor: float
    encoder_count: int


class FlexibleDriveModel:
    """The drive, stepped by :meth:`step` with the inputs held over each step.

    State ``x = [theta_m, theta_1..n, omega_m, omega_1..n, i_motor]`` (the current is a
    state only with a finite current-loop bandwidth).  All angles are 0 at the start.
    """

    def __init__(self, params: DriveParameters) -> None:
        params.validate()
        self.p = params
        n = params.n
        self._m = n + 1
        self._iw = self._m  # index of omega_m in x
        self._has_current_state = params.current_bandwidth > 0.0
        A, G = self._continuous()
        self._A, self._G = A, G
        self._cache: dict[float, _Propagator] = {}
        self.reset()

    # ------------------------------------------------------------------ set-up
    def _continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous model with inputs ``u = [i_ref, tau_ext, tau_friction]``."""
        p = self.p
        A0, G0 = chain_state_space(p.J_m, p.J, p.k, p.B, p.b_visc)
        nx0 = A0.shape[0]
        if self._has_current_state:
            nx = nx0 + 1
            A = np.zeros((nx, nx))
            A[:nx0, :nx0] = A0
            A[:nx0, nx0] = G0[:, 0] * p.k_t  # motor torque k_t i_motor
            A[nx0, nx0] = -p.current_bandwidth  # first-order current loop
            G = np.zeros((nx, 3))
            G[nx0, 0] = p.current_bandwidth
        else:
            nx = nx0
            A = A0
            G = np.zeros((nx, 3))
            G[:, 0] = G0[:, 0] * p.k_t  # ideal current loop: i_motor = i_ref
        G[:nx0, 1] = G0[:, 1]
        G[:nx0, 2] = G0[:, 0]  # friction torque acts on the motor like the motor torque
        return A, G

    def _propagator(self, h: float) -> _Propagator:
        """Exact ZOH propagators for slip (free motor) and stick (motor held)."""
        prop = self._cache.get(h)
        if prop is None:
            slip_phi, slip_gamma = zoh(self._A, self._G, h)
            # While the motor sticks, friction holds theta_m and omega_m = 0: freeze
            # their rows; the loads then swing against a fixed base.
            A_s, G_s = self._A.copy(), self._G.copy()
            for r in (0, self._iw):
                A_s[r, :] = 0.0
                G_s[r, :] = 0.0
            stick_phi, stick_gamma = zoh(A_s, G_s, h)
            prop = _Propagator(slip_phi, slip_gamma, stick_phi, stick_gamma)
            if len(self._cache) >= 8:  # variable steps: keep the cache bounded
                self._cache.pop(next(iter(self._cache)))
            self._cache[h] = prop
        return prop

    def reset(self) -> None:
        """Return to rest at zero angles and reseed the noise."""
        self.x = np.zeros(self._A.shape[0])
        self.i_ref_held = 0.0  # with an ideal current loop the current is the input
        self.count = 0
        self.steps = 0
        self.rng = np.random.Generator(np.random.PCG64(int(self.p.seed)))
        self.outputs = self._measure(omega_meas=0.0, i_meas=0.0)

    # ------------------------------------------------------------------ physics
    def _i_motor(self) -> float:
        return float(self.x[-1]) if self._has_current_state else self.i_ref_held

    def _holding_torque(self) -> float:
        """Torque on the motor other than Coulomb friction, with the motor at rest (N m)."""
        p = self.p
        x = self.x
        spring = p.k * (x[0] - x[1]) + p.B * (x[self._iw] - x[self._iw + 1])
        return p.k_t * self._i_motor() - spring - p.b_visc * x[self._iw]

    def _advance(self, prop_phi: np.ndarray, prop_gamma: np.ndarray,
                 u: np.ndarray) -> None:
        self.x = prop_phi @ self.x + prop_gamma @ u

    def _step_friction(self, i_ref: float, tau_ext: float, h: float) -> None:
        """Advance one step with Coulomb friction (stick/slip, see README)."""
        tc = self.p.tau_coulomb
        iw = self._iw
        w0 = self.x[iw]
        if w0 != 0.0:
            # Slipping: try the whole step with a constant friction torque.
            s = math.copysign(1.0, w0)
            full = self._propagator(h)
            x_new = full.slip_phi @ self.x + full.slip_gamma @ np.array([i_ref, tau_ext, -tc * s])
            if x_new[iw] * s > 0.0:
                self.x = x_new
                return
        sub = self._propagator(h / self.p.friction_substeps)
        for _ in range(self.p.friction_substeps):
            w = self.x[iw]
            if w == 0.0:
                held = self._holding_torque()
                if abs(held) <= tc:
                    # Stick: friction supplies exactly the holding torque.
                    self._advance(sub.stick_phi, sub.stick_gamma,
                                  np.array([i_ref, tau_ext, 0.0]))
                    self.x[iw] = 0.0
                    continue
                s = math.copysign(1.0, held)  # breaks away in the direction it is pushed
            else:
                s = math.copysign(1.0, w)
            self._advance(sub.slip_phi, sub.slip_gamma, np.array([i_ref, tau_ext, -tc * s]))
            if self.x[iw] * s <= 0.0:
                # Friction would have reversed the motor: it stopped inside the
                # sub-step.  Setting the speed to zero only removes kinetic energy.
                self.x[iw] = 0.0

    def step(self, i_ref: float, tau_ext: float, h: float) -> PlantOutputs:
        """Advance ``h`` seconds with ``i_ref`` (A) and ``tau_ext`` (N m) held.

        Returns the measurements and ground truth at the end of the step.
        """
        require_finite_input("i_ref", i_ref)
        require_finite_input("tau_ext", tau_ext)
        if not (h > 0.0 and math.isfinite(h)):
            raise ParameterError("step_size", h, "must be finite and > 0")
        theta_m0 = self.x[0]
        if not self._has_current_state:
            self.i_ref_held = float(i_ref)
        if self.p.tau_coulomb > 0.0:
            self._step_friction(i_ref, tau_ext, h)
        else:
            prop = self._propagator(h)
            self._advance(prop.slip_phi, prop.slip_gamma, np.array([i_ref, tau_ext, 0.0]))
        self.steps += 1
        omega_meas = self._encoder_velocity(theta_m0, h)
        i_meas = self._i_motor()
        if self.p.current_noise > 0.0:
            i_meas += self.p.current_noise * self.rng.standard_normal()
        self.outputs = self._measure(omega_meas, i_meas)
        return self.outputs

    def _encoder_velocity(self, theta_m0: float, h: float) -> float:
        """Velocity as a drive computes it: count difference over the step (rad/s)."""
        cpr = self.p.encoder_cpr
        if cpr == 0:
            # Ideal encoder: the exact mean velocity over the step, so that summing
            # omega_m * h reproduces the motor angle (NOTES.md).
            return float((self.x[0] - theta_m0) / h)
        q = 2.0 * math.pi / cpr
        new_count = math.floor(self.x[0] / q)
        delta = new_count - self.count
        self.count = new_count
        return delta * q / h

    def _measure(self, omega_meas: float, i_meas: float) -> PlantOutputs:
        p = self.p
        x = self.x
        m = self._m
        tau_ref = p.k * (x[0] - x[1]) + p.B * (x[m] - x[m + 1])
        return PlantOutputs(
            i_a=float(i_meas), omega_m=float(omega_meas), theta_m=float(x[0]),
            omega_m_true=float(x[m]), theta=x[1:m].copy(), omega=x[m + 1:2 * m].copy(),
            tau_ref=float(tau_ref), i_motor=self._i_motor(), encoder_count=int(self.count))

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue bit for bit, as JSON-able values."""
        return {
            "x": self.x.tolist(), "i_ref_held": self.i_ref_held, "count": self.count,
            "steps": self.steps, "rng": self.rng.bit_generator.state,
            "outputs": [self.outputs.i_a, self.outputs.omega_m],
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a state taken by :meth:`get_state`."""
        self.x = np.array(state["x"], dtype=float)
        self.i_ref_held = float(state["i_ref_held"])
        self.count = int(state["count"])
        self.steps = int(state["steps"])
        self.rng.bit_generator.state = state["rng"]
        i_a, omega_m = state["outputs"]
        self.outputs = self._measure(omega_m, i_a)

    def energy(self) -> float:
        """Kinetic plus spring energy (J), for checks of conservation."""
        p = self.p
        m = self._m
        q, w = self.x[:m], self.x[m:2 * m]
        kin = 0.5 * (p.J_m * w[0] ** 2 + sum(Ji * wi ** 2 for Ji, wi in zip(p.J, w[1:])))
        pot = 0.5 * p.k * float(np.sum(np.diff(q) ** 2))
        return float(kin + pot)

