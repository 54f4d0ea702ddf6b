"""The paper's flexible-motion estimate: the recursive chain of observers (Sec. 3.1, Eq. 16-20).

Joint 1's law (Eq. 16), ``B th_1' + k th_1 = B th_m' + k th_m - tau_ref``, gives ``th_1``
(Eq. 17 is its solution).  Load ``i``'s equation of motion gives the torque of joint
``i+1``, ``tau_{i+1} = tau_i - J_i th_i''``, and that joint's law gives ``th_{i+1}``
(Eq. 18-20): ``k (th_i - th_{i+1}) + B (th_i' - th_{i+1}') = tau_{i+1}``.

Frequency-domain form (what is implemented).  With ``Z(s) = B s + k`` every step of the
recursion is linear and time invariant:

    th_i     = th_{i-1} - tau_i / Z(s)          (joint i, Eq. 16/18; th_0 = th_m)
    tau_{i+1} = tau_i - J_i s^2 th_i            (load i's equation of motion)

so ``th_i = P_i(s) th_m + Q_i(s) tau_ref`` with ``P_i = a_i(s)/Z^{i-1}`` and
``Q_i = b_i(s)/Z^i``, ``a_i, b_i`` polynomials of degree ``2(i-1)``.  Solving Eq. (16)
exactly, ``th_1 = e^{-k t/B} * (alpha/B)`` (Eq. 17), *is* applying ``1/Z(s)`` to ``alpha``;
Eq. (18)-(20) apply ``1/Z`` again to a signal containing ``th_{i-1}''``.  Realising
``P_i`` and ``Q_i`` as one linear system and discretising it exactly is therefore the
recursion integrated exactly, with the stiff pole ``-k/B`` (about -18,000 1/s)
handled by the matrix exponential instead of by an explicit integration.

``P_i`` and ``Q_i`` are improper for ``i > 1`` (derivatives of order ``2(i-1)``), so they
are realised filtered, in *deflection form* (docs/design.md, section 3.4):

    th_hat_i = th_m + F_i(s) [ (P_i(s) - 1) L(s) th_m + Q_i(s) tau_ref_hat ],
    L = g_dist/(s + g_dist),  F_i = (g_lpf/(s + g_lpf))^{m_i}.

``tau_ref_hat`` from the disturbance observer carries the lag ``L`` (it is
``L tau_ref``); every term combined with it (the motor-angle part of the deflection)
is given the same lag, so for exact parameters

    th_hat_i = th_m + F_i L (th_i - th_m):

the estimate is the exact count angle plus the true joint deflection through a known
low-pass, nothing else.  Only the deflection is lagged, not the whole angle (the rigid
motion passes unfiltered).  For load 1 with ``m_1 = 0`` this is literally Eq. (16)-(17):
``th_hat_1 = th_m - tau_ref_hat/(B s + k)``.  ``lag_motor_angle=True`` lags ``th_m`` too
(``th_hat_i = F_i L th_i``), the literal reading of "filter everything the same way".

Default order ``m_i = 3(i-1)``.  Because ``k/B`` lies far above the Nyquist frequency,
``P_i`` grows like ``(J s^2/k)^{i-1}`` over the whole sampled band; ``m_i = 2(i-1)``
would only make that gain flat, ``3(i-1)`` makes it fall (the orders compared:
docs/design.md, section 3.4).

Discretisation: both inputs are taken as linear between their samples (first-order
hold), which for the motor angle is what the count-difference velocity says (it is
the angle's slope over each step) and for ``tau_ref_hat`` the natural reconstruction of
a sampled signal.  The continuous system is realised in scaled time
(``s = g_lpf sigma``), balanced, and discretised with
``scipy.signal.cont2discrete(method='foh')``'s construction on the kernel-independent
:mod:`flexdrive_common.fixed_linalg` (matrix exponentials; exact for that input).

Limits.  The chain's inverse amplifies any error by the ratio of motor to load motion,
which grows with frequency (above 1e3 beyond ~45 rad/s for load 3).  With ideal sensors
the remaining error is the DOB's own sampling error (``tau_ref_hat - L tau_ref = J_m g
[(w - L w)(t_k) - (w~ - Lag w~)_k]``, ``w~`` the held mean velocity); the figures are in
docs/design.md, section 3.4, and tests/test_recursive_observer.py.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from numpy.polynomial import polynomial as npoly
from numpy.polynomial.polyutils import trimseq
from scipy.linalg import block_diag
from scipy.signal import tf2ss

from flexdrive_common import fixed_linalg
from flexdrive_common.errors import ParameterError, require_finite_input, require_positive

from sensorless.model import IdentifiedModel

def _pmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``npoly.polymul`` (ascending, trailing zeros trimmed) in a fixed order: numpy's is
    ``np.convolve``, a BLAS ``ddot``."""
    return np.array(trimseq(list(fixed_linalg.polymul(a, b))))


def _ppow(p: np.ndarray, k: int) -> np.ndarray:
    """``p^k`` by repeated :func:`_pmul` (ascending coefficients)."""
    out = np.array([1.0])
    for _ in range(k):
        out = _pmul(out, p)
    return out


def chain_polynomials(J: Sequence[float], k: float, B: float,
                      scale: float = 1.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Numerators ``(a_i, b_i)`` of ``P_i = a_i/Z^{i-1}``, ``Q_i = b_i/Z^i`` for each load.

    Polynomials in ``sigma = s/scale`` with ascending coefficients; ``Z = k + B scale
    sigma``.  Built by the recursion of Eq. (16)-(20) (module docstring).
    """
    Z = np.array([k, B * scale])
    s2 = np.array([0.0, 0.0, scale * scale])
    out = []
    # theta path: th_{i} over Z^{i-1}, tau_{i+1} over Z^{i-1}; tau path: over Z^i.
    a_prev, c_cur = None, None  # a_{i-1}, gamma_i
    b_prev, d_cur = np.array([0.0]), np.array([1.0])  # beta_0 = 0, delta_1 = 1
    for i, Ji in enumerate(J, start=1):
        if i == 1:
            a = np.array([1.0])  # th_1's theta_m part is th_m itself (Eq. 16)
        else:
            a = npoly.polysub(_pmul(Z, a_prev), c_cur)
        b = npoly.polysub(_pmul(Z, b_prev), d_cur)
        # load i's equation of motion: tau_{i+1} = tau_i - J_i s^2 th_i
        c_next = (-Ji * _pmul(s2, a) if i == 1
                  else npoly.polysub(_pmul(Z, c_cur), Ji * _pmul(s2, a)))
        d_next = npoly.polysub(_pmul(Z, d_cur), Ji * _pmul(s2, b))
        out.append((a, b))
        a_prev, c_cur, b_prev, d_cur = a, c_next, b, d_next
    return out


def default_filter_orders(n: int) -> list[int]:
    """Extra low-pass order ``m_i = 3(i-1)`` per load (module docstring)."""
    return [3 * (i - 1) for i in range(1, n + 1)]


def _realise(num_asc: np.ndarray, den_asc: np.ndarray,
             scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Balanced continuous state space (real time) of ``num/den`` given in ``sigma``."""
    num = np.trim_zeros(np.asarray(num_asc, float)[::-1], "f")
    den = np.asarray(den_asc, float)[::-1]
    if len(num) == 0 or not np.any(num):  # a path that is identically zero
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.zeros((1, 1))
    if len(num) > len(den):
        raise ParameterError("filter_order", len(den) - 1, "filter too short: improper path")
    A, Bm, C, D = tf2ss(num / den[0], den / den[0])
    if A.size == 0:
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.atleast_2d(D).reshape(1, 1)
    sc = fixed_linalg.balance(A)  # powers of two (exact), as LAPACK's gebal without permuting
    A = (A * sc) / sc[:, None]
    Bm = Bm / sc[:, None]
    C = C * sc
    return A * scale, Bm * scale, C, np.atleast_2d(D)


class RecursiveChainObserver:
    """Angles (rad) and velocities (rad/s) of every load from ``tau_ref_hat`` and ``th_m``.

    Args:
        model: identified drive (``k``, ``B``, ``J``; ``J_m``, ``k_t`` are the DOB's).
        g_dist: cut-off of the disturbance observer that made ``tau_ref_hat`` (rad/s).
        g_lpf: cut-off of the extra low-pass that makes the derivatives realisable (rad/s).
        h: sample time (s).
        filter_orders: extra low-pass order per load (default ``3(i-1)``).
        lag_motor_angle: False (default): deflection form, ``th_m + F_i L (th_i - th_m)``;
            True: ``F_i L th_i`` (module docstring).

    For exact parameters the estimate is the truth through the known lag of
    :meth:`lag_response` / :meth:`lag_filter` (on the deflection, or on the whole angle
    with ``lag_motor_angle``); :attr:`omega_hat` is the derivative of the same signal.
    Cost: one compiled fixed-order matrix-vector product per step (20 states for n = 3).
    """

    def __init__(self, model: IdentifiedModel, g_dist: float, g_lpf: float, h: float,
                 filter_orders: Sequence[int] | None = None,
                 lag_motor_angle: bool = False) -> None:
        require_positive("g_dist", g_dist)
        require_positive("g_lpf", g_lpf)
        require_positive("h", h)
        require_positive("k", model.k)
        if not model.B >= 0.0:
            raise ParameterError("B", model.B, "must be >= 0")
        n = model.n
        if n < 1:
            raise ParameterError("J", model.J, "at least one load inertia")
        orders = default_filter_orders(n) if filter_orders is None else [int(m) for m in filter_orders]
        if len(orders) != n or any(m < 0 for m in orders):
            raise ParameterError("filter_orders", filter_orders, f"needs {n} integers >= 0")
        self.model, self.n, self.h = model, n, float(h)
        self.lag_motor_angle = bool(lag_motor_angle)
        self.g_dist, self.g_lpf, self.filter_orders = float(g_dist), float(g_lpf), orders
        sc = self.g_lpf
        Zs = np.array([model.k, model.B * sc])
        Ls = np.array([g_dist / sc, 1.0])  # (sigma + g_d/g_l); numerator g_d/g_l
        polys = chain_polynomials(model.J, model.k, model.B, sc)
        blocks = []
        for (a, b), m in zip(polys, orders):
            i = len(blocks) + 1
            Fden = _ppow(np.array([1.0, 1.0]), m)  # (sigma + 1)^m, numerator 1
            den_t = _pmul(_pmul(_ppow(Zs, i - 1), Ls), Fden)
            # deflection form: th_hat_i = th_m + F_i [(P_i - 1) L th_m + Q_i tau_ref_hat]
            a_t = npoly.polysub(a, _ppow(Zs, i - 1)) if not self.lag_motor_angle else a
            num_t = a_t * (g_dist / sc)
            den_q = _pmul(_ppow(Zs, i), Fden)
            blocks.append((_realise(num_t, den_t, sc), _realise(b, den_q, sc)))
        self._build(blocks)
        self.reset()

    def _build(self, blocks: list) -> None:
        """Stack the loads' two paths into one system, add velocity rows, discretise."""
        As, Bs, Cs, Ds = [], [], [], []
        n = self.n
        ns = sum(p[0].shape[0] + q[0].shape[0] for p, q in blocks)
        Cv = np.zeros((n, ns))
        Dv = np.zeros((n, 2))
        self.velocities_available = True
        off = 0
        C = np.zeros((n, ns))
        D = np.zeros((n, 2))
        for i, (p, q) in enumerate(blocks):
            for j, (A, Bm, Cm, Dm) in enumerate((p, q)):
                nx = A.shape[0]
                As.append(A)
                Bj = np.zeros((nx, 2))
                Bj[:, j] = Bm[:, 0]
                Bs.append(Bj)
                C[i, off:off + nx] = Cm[0]
                D[i, j] = Dm[0, 0]
                # velocity of a strictly proper path: s H = C A (sI-A)^-1 B + C B
                if Dm[0, 0] != 0.0:
                    self.velocities_available = False
                Cv[i, off:off + nx] = fixed_linalg.matmul(Cm, A)[0] if nx else 0.0
                Dv[i, j] = fixed_linalg.dot(Cm[0], Bm[:, 0]) if nx else 0.0
                off += nx
        Ac = block_diag(*As) if ns else np.zeros((0, 0))
        Bc = np.vstack(Bs)
        Cc = np.vstack([C, Cv])
        Dc = np.vstack([D, Dv])
        self._cont = (Ac, Bc, Cc, Dc)
        Ad, Bd, Cd, Dd = fixed_linalg.foh(Ac, Bc, Cc, Dc, self.h)
        self._Ad, self._Bd, self._Cd, self._Dd = Ad, Bd, Cd, Dd
        self.n_states = ns
        # per step: [y; x+] = [[Cd, Dd], [Ad, Bd]] [x; u], one fixed-order sum per row,
        # with two more inputs (theta_m, omega_m) added last, coefficient 1, to the
        # angle and velocity rows in the deflection form (th_m passes unfiltered): the
        # same operations as adding them to the outputs afterwards
        pass_m = np.zeros((2 * n + ns, 2))
        if not self.lag_motor_angle:
            pass_m[:n, 0] = 1.0
            pass_m[n:2 * n, 1] = 1.0
        self._advance = fixed_linalg.matvec(
            np.hstack([np.vstack([np.hstack([Cd, Dd]), np.hstack([Ad, Bd])]), pass_m]),
            "recursive_advance")

    def reset(self) -> None:
        """Everything at rest, all angles 0 (the start of the simulation).

        :attr:`velocities_available` is False when a path is not strictly proper (low
        ``filter_orders``, or ``B = 0`` on load 1): :attr:`omega_hat` is then NaN.
        """
        self.x: list[float] = [0.0] * self.n_states
        self.theta_list: list[float] = [0.0] * self.n
        self.omega_list: list[float] = [0.0] * self.n

    @property
    def theta_hat(self) -> np.ndarray:
        """The loads' angles (rad) after the last step."""
        return np.array(self.theta_list)

    @property
    def omega_hat(self) -> np.ndarray:
        """The loads' velocities (rad/s) after the last step (NaN: not available)."""
        return np.array(self.omega_list)

    def step(self, tau_ref_hat: float, theta_m: float, omega_m: float | None = None) -> np.ndarray:
        """One sample: DOB output (N m) and exact count angle (rad) at ``t_k``.

        ``omega_m`` (rad/s) is not needed for the angles (the first-order hold of
        ``theta_m`` has the count-difference velocity as its slope); in the deflection
        form it is the motor part of :attr:`omega_hat` (None: taken as 0).  Returns
        ``theta_hat`` (rad, n loads); :attr:`omega_hat` holds the velocities (rad/s).
        """
        return np.array(self.step_list(tau_ref_hat, theta_m, omega_m))

    def step_list(self, tau_ref_hat: float, theta_m: float, omega_m: float | None = None) -> list[float]:
        """:meth:`step` on Python floats (the per-step path); :attr:`omega_list` holds
        the velocities."""
        if not math.isfinite(tau_ref_hat + theta_m):  # either NaN or infinite
            require_finite_input("tau_ref_hat", tau_ref_hat)
            require_finite_input("theta_m", theta_m)
        n = self.n
        out = self._advance(self.x, theta_m, tau_ref_hat, theta_m, 0.0 if omega_m is None else omega_m)
        self.x = out[2 * n:]
        th, om = out[:n], out[n:2 * n]
        self.theta_list = th
        self.omega_list = om if self.velocities_available else [math.nan] * n
        return th

    # ---------------------------------------------------------------- analysis
    def chain_response(self, w: float) -> tuple[np.ndarray, np.ndarray]:
        """Unfiltered ``P_i(jw)``, ``Q_i(jw)`` (rad/rad, rad/(N m)) for every load."""
        s = 1j * float(w)
        Z = self.model.B * s + self.model.k
        polys = chain_polynomials(self.model.J, self.model.k, self.model.B, 1.0)
        P = np.array([npoly.polyval(s, a) / Z ** i for i, (a, _) in enumerate(polys)])
        Q = np.array([npoly.polyval(s, b) / Z ** (i + 1) for i, (_, b) in enumerate(polys)])
        return P, Q

    def filtered_response(self, w: float) -> tuple[np.ndarray, np.ndarray]:
        """The realised continuous system at ``jw``: ``theta_hat_i = H_m theta_m + H_t
        tau_ref_hat`` (the unfiltered ``theta_m`` of the deflection form included)."""
        Ac, Bc, Cc, Dc = self._cont
        s = 1j * float(w)
        H = Cc[:self.n] @ np.linalg.solve(s * np.eye(Ac.shape[0]) - Ac, Bc) + Dc[:self.n]
        Hm = H[:, 0] + (0.0 if self.lag_motor_angle else 1.0)
        return Hm, H[:, 1]

    def lag_response(self, w: float) -> np.ndarray:
        """``F_i(jw) L(jw)``: the known low-pass between each true angle and its estimate."""
        s = 1j * float(w)
        L = self.g_dist / (s + self.g_dist)
        return np.array([L * (self.g_lpf / (s + self.g_lpf)) ** m for m in self.filter_orders])

    def lag_filter(self, i: int) -> tuple[list[float], list[float]]:
        """``F_i L`` as an all-pole transfer function ``(num, den)``, descending powers of s."""
        if not 1 <= i <= self.n:
            raise ParameterError("i", i, f"must be in 1..{self.n}")
        den = np.polynomial.polynomial.polymul(
            [self.g_dist, 1.0], npoly.polypow([self.g_lpf, 1.0], self.filter_orders[i - 1]))
        num = self.g_dist * self.g_lpf ** self.filter_orders[i - 1]
        return [float(num)], [float(c) for c in den[::-1]]

    # ---------------------------------------------------------------- state
    def get_state(self) -> dict[str, Any]:
        """JSON-able state (python floats) for a bit-exact restore."""
        return {"x": [float(v) for v in self.x],
                "theta_hat": list(self.theta_list),
                "omega_hat": list(self.omega_list) if self.velocities_available else []}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`get_state`'s dict."""
        x = [float(v) for v in state["x"]]
        if len(x) != self.n_states:
            raise ParameterError("state.x", len(x), f"needs {self.n_states} values")
        self.x = x
        self.theta_list = [float(v) for v in state["theta_hat"]]
        self.omega_list = ([float(v) for v in state["omega_hat"]] if self.velocities_available
                           else [math.nan] * self.n)
