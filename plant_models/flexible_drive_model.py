"""Plain model of the flexible multi-inertia drive (no FMI here).

A DC motor (rotor inertia ``J_m``, torque constant ``k_t``) drives ``n`` load inertias
through identical spring/damper joints, with the actuator's imperfections: a first-order
current loop, current-sensor noise, Coulomb and viscous friction on the motor and on each
load, a static torque on each load, an incremental encoder and an external torque on the
last load.  See ``README.md`` beside this file for the equations and the numerical
choices.

The linear part is advanced exactly over each step (zero-order hold of the inputs, one
matrix exponential per step length and friction regime, cached).  Coulomb friction is
the only nonlinearity: a constant torque while a body slips in one direction, a
constraint while it sticks.  A step is taken whole when no body stops or breaks away
within it, and is otherwise bisected on a grid of ``friction_substeps`` sub-steps down
to the sub-step where it happens.

Determinism: every number on the per-step path is a Python float, and the one-off
discretisations use :mod:`plant_models.fixed_order_linalg` (no BLAS or LAPACK), so a
trace has the same bits whatever kernel OpenBLAS picks for the CPU.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexdrive_common.chain import chain_matrices
from flexdrive_common.errors import (ParameterError, require_finite_input,
                                     require_non_negative, require_positive)
from plant_models.fixed_order_linalg import (AffineMap, compile_affine, lazy_affine, zoh_double,
                                             zoh_fixed)

#: Table 1 of the paper in SI units (k and B at a 10 mm lever arm: docs/design.md,
#: section 2.1).
DEFAULT_J = (5.15299e-4, 5.15299e-4, 6.192707e-4)
#: Per-load parameters (one value per load, FMI names ``name[i]``, 1-based).
LOAD_PARAMETERS = ("tau_coulomb_load", "b_visc_load", "tau_load")
#: Normal draws taken from the generator at a time (the same sequence as one at a time).
_NOISE_BLOCK = 256
#: Step lengths whose propagators are kept (variable steps: the cache stays bounded).
_CACHE_STEPS = 8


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
        tau_coulomb_load: Coulomb friction on each load (N m); () means none.
        b_visc_load: viscous friction on each load (N m s/rad); () means none.
        tau_load: static torque on each load (N m), acting from t = 0, positive in the
            +theta direction like ``tau_ext`` (gravity on an arm, belt preload); () none.
        friction_substeps: grid of sub-steps per step on which a stop or a break-away
            is located.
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
    tau_coulomb_load: tuple[float, ...] = ()
    b_visc_load: tuple[float, ...] = ()
    tau_load: tuple[float, ...] = ()
    friction_substeps: int = 50

    @property
    def n(self) -> int:
        """Number of load inertias."""
        return len(self.J)

    def per_load(self, name: str) -> tuple[float, ...]:
        """One of :data:`LOAD_PARAMETERS` with one float per load (zeros if empty)."""
        values = getattr(self, name)
        return tuple(float(v) for v in values) if len(values) else (0.0,) * self.n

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
        for name in LOAD_PARAMETERS:
            values = getattr(self, name)
            if len(values) not in (0, self.n):
                raise ParameterError(name, values, f"needs one value per load ({self.n}) or none")
            for i, v in enumerate(values, start=1):
                if name == "tau_load":
                    if not (isinstance(v, (int, float)) and math.isfinite(v)):
                        raise ParameterError(f"{name}[{i}]", v, "must be finite")
                else:
                    require_non_negative(f"{name}[{i}]", v)
        if int(self.encoder_cpr) != self.encoder_cpr or self.encoder_cpr < 0:
            raise ParameterError("encoder_cpr", self.encoder_cpr, "must be an integer >= 0")
        if int(self.friction_substeps) != self.friction_substeps or self.friction_substeps < 1:
            raise ParameterError("friction_substeps", self.friction_substeps,
                                 "must be an integer >= 1")


@dataclass(slots=True)
class PlantOutputs:
    """Everything the plant reports at the end of a step (SI units).

    ``thetas``/``omegas`` are the loads' angles and velocities as a tuple (what the
    FMU reads); ``theta``/``omega`` give them as a new numpy array.
    """

    i_a: float
    omega_m: float
    theta_m: float
    omega_m_true: float
    thetas: tuple[float, ...]
    omegas: tuple[float, ...]
    tau_ref: float
    i_motor: float
    encoder_count: int

    @property
    def theta(self) -> np.ndarray:
        """True load angles (rad), loads 1..n."""
        return np.array(self.thetas)

    @property
    def omega(self) -> np.ndarray:
        """True load velocities (rad/s), loads 1..n."""
        return np.array(self.omegas)


class FlexibleDriveModel:
    """The drive, stepped by :meth:`step` with the inputs held over each step.

    State ``x = [theta_m, theta_1..n, omega_m, omega_1..n, i_motor]`` (the current is a
    state only with a finite current-loop bandwidth), a list of floats.  Bodies are
    numbered 0 (motor) to n; all angles are 0 at the start.  The propagators' input is
    ``u = [i_ref, tau_ext, T_j ...]`` with ``T_j`` the constant torque (Coulomb
    friction plus static load torque) on each body ``j`` that can have one.
    """

    def __init__(self, params: DriveParameters) -> None:
        params.validate()
        self.p = params
        n = params.n
        self._nb = nb = n + 1
        self._has_current_state = params.current_bandwidth > 0.0
        #: per body: Coulomb friction (N m) and static torque (N m)
        self._tc = (float(params.tau_coulomb), *params.per_load("tau_coulomb_load"))
        self._static = (0.0, *params.per_load("tau_load"))
        #: bodies with Coulomb friction, and bodies with a constant-torque input
        self._fb = tuple(j for j in range(nb) if self._tc[j] > 0.0)
        self._tb = tuple(j for j in range(nb) if self._tc[j] > 0.0 or self._static[j] != 0.0)
        self._static_u = tuple(self._static[j] for j in self._tb)
        #: (input column among the torques, body) of every friction body
        self._fric_cols = tuple((c, j) for c, j in enumerate(self._tb) if self._tc[j] > 0.0)
        self._A, self._G = self._continuous()
        #: per step length: the maps by (blocks, mask), and per mask the sub-step
        #: matrices over 1, 2, 4, ... sub-steps
        self._cache: dict[float, dict[tuple[int, int], AffineMap]] = {}
        self._powers: dict[float, dict[int, list[tuple[np.ndarray, np.ndarray]]]] = {}
        self.reset()

    # ------------------------------------------------------------------ set-up
    def _continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous model ``x' = A x + G u`` (elementwise numpy only, no BLAS)."""
        p = self.p
        nb = self._nb
        M, D, K = chain_matrices(p.J_m, p.J, p.k, p.B, p.b_visc)
        for i, b in enumerate(p.per_load("b_visc_load"), start=1):
            D[i, i] += b
        minv = 1.0 / np.diag(M)
        nx0 = 2 * nb
        nx = nx0 + (1 if self._has_current_state else 0)
        A = np.zeros((nx, nx))
        A[:nb, nb:nx0] = np.eye(nb)
        A[nb:nx0, :nb] = -(minv[:, None] * K)
        A[nb:nx0, nb:nx0] = -(minv[:, None] * D)
        G = np.zeros((nx, 2 + len(self._tb)))
        if self._has_current_state:
            A[nb, nx0] = minv[0] * p.k_t  # motor torque k_t i_motor
            A[nx0, nx0] = -p.current_bandwidth  # first-order current loop
            G[nx0, 0] = p.current_bandwidth
        else:
            G[nb, 0] = minv[0] * p.k_t  # ideal current loop: i_motor = i_ref
        G[nx0 - 1, 1] = minv[-1]  # tau_ext on the last load
        for c, j in enumerate(self._tb, start=2):
            G[nb + j, c] = minv[j]
        return A, G

    def discretisation(self, length: float, mask: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Exact ZOH ``(Phi, Gamma)`` over ``length`` s with the bodies whose bit is set
        in ``mask`` stuck: their angle and velocity rows are frozen (friction supplies
        their holding torque).  Inputs as in the class docstring."""
        A, G = self._A.copy(), self._G.copy()
        for j in range(self._nb):
            if mask >> j & 1:
                for r in (j, self._nb + j):
                    A[r, :] = 0.0
                    G[r, :] = 0.0
        return zoh_fixed(A, G, length)

    def _propagator(self, h: float, blocks: int, mask: int) -> AffineMap:
        """Map over ``blocks`` sub-steps of ``h / friction_substeps`` (all of ``h`` if
        ``blocks`` is ``friction_substeps``, else a power of two), cached per step
        length.  The sub-step maps are doublings of one sub-step's (one exponential per
        regime).  With friction every map is compiled once it is used often
        (:func:`lazy_affine`: rare regimes never pay for it); without, at once."""
        maps = self._cache.get(h)
        if maps is None:
            if len(self._cache) >= _CACHE_STEPS:  # variable steps: keep the cache bounded
                del self._powers[next(iter(self._cache))]
                self._cache.pop(next(iter(self._cache)))
            maps = self._cache[h] = {}
            self._powers[h] = {}
        key = (blocks, mask)
        f = maps.get(key)
        if f is None:
            N = self.p.friction_substeps
            if blocks == N:
                matrices = self.discretisation(h, mask)
            else:
                powers = self._powers[h].get(mask)
                if powers is None:
                    powers = self._powers[h][mask] = [self.discretisation(h / N, mask)]
                while len(powers) < blocks.bit_length():
                    powers.append(zoh_double(*powers[-1]))
                matrices = powers[blocks.bit_length() - 1]
            if self._fb:
                f = maps[key] = lazy_affine(*matrices, lambda g: maps.__setitem__(key, g))
            else:  # no friction: the one map of every step
                f = maps[key] = compile_affine(*matrices)
        return f

    def reset(self) -> None:
        """Return to rest at zero angles and reseed the noise."""
        self.x = [0.0] * self._A.shape[0]
        self._h = math.nan  # step length of the cached propagator below
        self._free: AffineMap | None = None
        self.i_ref_held = 0.0  # with an ideal current loop the current is the input
        self.count = 0
        self.steps = 0
        self.rng = np.random.Generator(np.random.PCG64(int(self.p.seed)))
        self._fill_noise()
        self.outputs = self._measure(omega_meas=0.0, i_meas=0.0)

    def _fill_noise(self) -> None:
        """Draw the next block of normal numbers (none without noise); the generator's
        state before the block is what :meth:`get_state` saves."""
        self._noise_state = self.rng.bit_generator.state
        self._noise: list[float] = (self.rng.standard_normal(_NOISE_BLOCK).tolist()
                                    if self.p.current_noise > 0.0 else [])
        self._noise_k = 0

    # ------------------------------------------------------------------ physics
    def _i_motor(self) -> float:
        return self.x[-1] if self._has_current_state else self.i_ref_held

    def _holding_torque(self, x: list[float], j: int, tau_ext: float) -> float:
        """Torque on body ``j`` other than its Coulomb friction, with ``j`` at rest (N m)."""
        p = self.p
        nb = self._nb
        tau = self._static[j]
        th, w = x[j], x[nb + j]
        if j == 0:
            tau += p.k_t * (x[-1] if self._has_current_state else self.i_ref_held)
        else:
            tau -= p.k * (th - x[j - 1]) + p.B * (w - x[nb + j - 1])
        if j < nb - 1:
            tau -= p.k * (th - x[j + 1]) + p.B * (w - x[nb + j + 1])
        else:
            tau += tau_ext
        return tau

    def _decide(self, x: list[float], i_ref: float, tau_ext: float
                ) -> tuple[int, tuple[float, ...], list[tuple[int, float]]]:
        """Friction regime at the start of a piece: the stuck bodies (bit mask), the
        propagators' input and the slipping bodies with their direction."""
        nb = self._nb
        tc = self._tc
        mask = 0
        torques = list(self._static_u)
        slipping = []
        for c, j in self._fric_cols:
            w = x[nb + j]
            if w == 0.0:
                held = self._holding_torque(x, j, tau_ext)
                if abs(held) <= tc[j]:
                    mask |= 1 << j
                    continue
                s = 1.0 if held > 0.0 else -1.0  # breaks away the way it is pushed
            else:
                s = 1.0 if w > 0.0 else -1.0
            torques[c] -= tc[j] * s
            slipping.append((j, s))
        return mask, (i_ref, tau_ext, *torques), slipping

    def _event(self, x: list[float], mask: int, slipping: list[tuple[int, float]],
               tau_ext: float) -> bool:
        """Whether a slipping body stopped (or reversed) or a stuck body's holding
        torque left its friction cone by the end of a piece ending in ``x``."""
        nb = self._nb
        for j, s in slipping:
            if x[nb + j] * s <= 0.0:
                return True
        if mask:
            for j in self._fb:
                if mask >> j & 1 and abs(self._holding_torque(x, j, tau_ext)) > self._tc[j]:
                    return True
        return False

    def _reversal_factor(self, x: list[float], j: int, s: float, tau_ext: float) -> float:
        """Body ``j`` slipped in direction ``s`` and passed zero speed inside the last
        sub-step, which applied its friction as ``-tau_c s`` throughout; ``x`` is the
        state there with ``omega_j = 0``.  Returns the factor that turns its end speed
        into the physical one, to first order in the sub-step: 0 if the holding torque
        ``tau_h`` is within the cone (it stops and sticks), else the ratio of the net
        accelerations after and before the reversal, ``(tau_h + tau_c s)/(tau_h -
        tau_c s)``, in (0, 1): friction opposes the new motion.  Energy: after the
        reversal the sub-step's friction did the work ``tau_c |dtheta|`` with
        ``dtheta = a d^2 / 2`` (``J |a| = |tau_h| + tau_c``, ``d`` the time since the
        reversal); the factor removes the share ``4 |tau_h| tau_c / (|tau_h| +
        tau_c)^2`` of the kinetic energy ``J a^2 d^2 / 2``, which is at least that work
        because ``|tau_h| > tau_c``: no energy is created (to first order in ``d``)."""
        tc = self._tc[j]
        held = self._holding_torque(x, j, tau_ext)
        if abs(held) <= tc or held * s >= 0.0:
            return 0.0
        return (held + tc * s) / (held - tc * s)

    def _step_friction(self, i_ref: float, tau_ext: float, h: float) -> list[float]:
        """Advance one step with Coulomb friction (stick/slip, see README).

        At the start of each piece every friction body is decided (:meth:`_decide`):
        slipping (constant friction against its speed), stuck (its holding torque
        within the friction cone) or breaking away (in the direction it is pushed).
        A piece is kept if no event happens by its end (:meth:`_event`); otherwise it
        is halved, down to one sub-step, where a body that would reverse is stopped
        (its speed set to 0: that only removes energy).  Far from zero speed, or held
        throughout, a step is one propagation.
        """
        N = self.p.friction_substeps
        x = self.x
        mask, u, slipping = self._decide(x, i_ref, tau_ext)
        x_new = self._propagator(h, N, mask)(x, u)
        if not self._event(x_new, mask, slipping, tau_ext):
            return x_new
        nb = self._nb
        done, blocks = 0, N
        while True:
            if blocks == 1:
                for j, s in slipping:  # it stopped inside the sub-step
                    w1 = x_new[nb + j]
                    if w1 * s <= 0.0:
                        x_new[nb + j] = 0.0
                        x_new[nb + j] = w1 * self._reversal_factor(x_new, j, s, tau_ext)
            elif self._event(x_new, mask, slipping, tau_ext):
                blocks = 1 << ((blocks - 1).bit_length() - 1)  # largest power of 2 below
                x_new = self._propagator(h, blocks, mask)(x, u)
                continue
            x = x_new
            done += blocks
            if done == N:
                return x
            mask, u, slipping = self._decide(x, i_ref, tau_ext)
            left = N - done
            blocks = 1 << (left.bit_length() - 1)
            x_new = self._propagator(h, blocks, mask)(x, u)

    def step(self, i_ref: float, tau_ext: float, h: float) -> PlantOutputs:
        """Advance ``h`` seconds with ``i_ref`` (A) and ``tau_ext`` (N m) held.

        Returns the measurements and ground truth at the end of the step.
        """
        # Python floats from here on (numpy scalars would be slower, same bits)
        i_ref, tau_ext = float(i_ref), float(tau_ext)
        if not (math.isfinite(i_ref) and math.isfinite(tau_ext)):
            require_finite_input("i_ref", i_ref)
            require_finite_input("tau_ext", tau_ext)
        if h != self._h:
            if not (h > 0.0 and math.isfinite(h)):
                raise ParameterError("step_size", h, "must be finite and > 0")
            self._h = h = float(h)
            self._free = None if self._fb else self._propagator(h, self.p.friction_substeps, 0)
        x = self.x
        theta_m0 = x[0]
        if not self._has_current_state:
            self.i_ref_held = i_ref
        if self._free is None:
            self.x = x = self._step_friction(i_ref, tau_ext, h)
        else:
            self.x = x = self._free(x, (i_ref, tau_ext, *self._static_u))
        self.steps += 1
        p = self.p
        if p.encoder_cpr == 0:
            # Ideal encoder: the exact mean velocity over the step, so that summing
            # omega_m * h reproduces the motor angle (docs/design.md, section 2.4).
            omega_meas = (x[0] - theta_m0) / h
        else:
            omega_meas = self._encoder_velocity(h)
        i_meas = x[-1] if self._has_current_state else i_ref
        if p.current_noise > 0.0:
            if self._noise_k == _NOISE_BLOCK:
                self._fill_noise()
            i_meas += p.current_noise * self._noise[self._noise_k]
            self._noise_k += 1
        self.outputs = self._measure(omega_meas, i_meas)
        return self.outputs

    def _encoder_velocity(self, h: float) -> float:
        """Velocity as a drive computes it: count difference over the step (rad/s)."""
        q = 2.0 * math.pi / self.p.encoder_cpr
        new_count = math.floor(self.x[0] / q)
        delta = new_count - self.count
        self.count = new_count
        return delta * q / h

    def _measure(self, omega_meas: float, i_meas: float) -> PlantOutputs:
        p = self.p
        x = self.x
        nb = self._nb
        tau_ref = p.k * (x[0] - x[1]) + p.B * (x[nb] - x[nb + 1])
        return PlantOutputs(float(i_meas), float(omega_meas), x[0], x[nb], tuple(x[1:nb]),
                            tuple(x[nb + 1:2 * nb]), tau_ref, self._i_motor(), self.count)

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue bit for bit, as JSON-able values."""
        return {
            "x": list(self.x), "i_ref_held": self.i_ref_held, "count": self.count,
            "steps": self.steps, "rng": self._noise_state, "noise_k": self._noise_k,
            "outputs": [self.outputs.i_a, self.outputs.omega_m],
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a state taken by :meth:`get_state`."""
        self.x = [float(v) for v in state["x"]]
        self.i_ref_held = float(state["i_ref_held"])
        self.count = int(state["count"])
        self.steps = int(state["steps"])
        # redraw the block of normals the saved instance was using, from its start
        self.rng.bit_generator.state = state["rng"]
        self._fill_noise()
        self._noise_k = int(state["noise_k"])
        i_a, omega_m = state["outputs"]
        self.outputs = self._measure(omega_m, i_a)

    def energy(self) -> float:
        """Kinetic plus spring energy (J), for checks of conservation."""
        p = self.p
        nb = self._nb
        q, w = self.x[:nb], self.x[nb:2 * nb]
        J = (p.J_m, *p.J)
        kin = 0.5 * math.fsum(Ji * wi * wi for Ji, wi in zip(J, w))
        pot = 0.5 * p.k * math.fsum((a - b) ** 2 for a, b in zip(q, q[1:]))
        return kin + pot
