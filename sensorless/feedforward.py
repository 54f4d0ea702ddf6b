"""Inverse dynamics of the identified chain from the last load's trajectory (Fig. 10).

The last load is the chain's flat output (for B = 0; a series in B/k otherwise): every
body's reference angle and velocity and the motor torque follow from its derivatives,
so a move ends with every load at rest at the set-point.
"""
from __future__ import annotations

import math

from typing import Sequence

import numpy as np
from numpy.polynomial import Polynomial
from numpy.polynomial.polyutils import trimseq

from flexdrive_common import fixed_linalg
from sensorless.model import IdentifiedModel


class _Poly(Polynomial):
    """numpy's Polynomial with products in a fixed order (numpy multiplies by
    ``np.convolve``, a BLAS ``ddot`` whose last bits depend on the CPU's kernel)."""

    def __mul__(self, other):  # type: ignore[override]
        if isinstance(other, Polynomial):
            return _Poly(trimseq(list(fixed_linalg.polymul(self.coef, other.coef))))
        return _Poly(self.coef * other)

    def __rmul__(self, other):  # type: ignore[override]
        return self.__mul__(other)

    def __add__(self, other):  # type: ignore[override]
        return _Poly(super().__add__(other).coef)

    def __radd__(self, other):  # type: ignore[override]
        return _Poly(super().__radd__(other).coef)

    def __sub__(self, other):  # type: ignore[override]
        return _Poly(super().__sub__(other).coef)

    def __pow__(self, k: int):  # type: ignore[override]
        out = _Poly([1.0])
        for _ in range(int(k)):
            out = out * self
        return out

class ChainFeedForward:
    """Inverse dynamics of the identified chain from the last load's trajectory (Fig. 10).

    With ``c(s) = k + B s`` the flat output ``z = theta_n / c^n``; ``theta_{i-1} =
    theta_i + (J_i s^2 theta_i + c (theta_i - theta_{i+1})) / c`` (load i's equation,
    Eq. 1) keeps every angle a polynomial differential operator ``P_i(s) z = c^i T_i z``
    and the motor
    torque ``Q(s) z = (J_m s^2 + b_visc s) P_0 z + c (P_0 - P_1) z``.  ``1/c^n`` is
    expanded in ``B/k`` (``n_series`` terms; ``B/k ~ 5e-5 s``).
    """

    def __init__(self, model: IdentifiedModel, n_series: int = 3) -> None:
        n = model.n
        c = _Poly([model.k, model.B])
        s = _Poly([0.0, 1.0])
        # P_i = c^i T_i with T_n = 1, T_{n-1} = c + J_n s^2 and
        # T_{i-1} = (2 c + J_i s^2) T_i - c^2 T_{i+1}: no polynomial division.
        T: list[Polynomial] = [_Poly([0.0])] * (n + 1)
        T[n] = _Poly([1.0])
        if n >= 1:
            T[n - 1] = c + model.J[n - 1] * s * s
        for i in range(n - 1, 0, -1):
            T[i - 1] = (2.0 * c + model.J[i - 1] * s * s) * T[i] - c * c * T[i + 1]
        P = [c ** i * T[i] for i in range(n + 1)]
        Q = (model.J_m * s * s + model.b_visc * s) * P[0] + c * (P[0] - P[1])
        self.n, self.m = n, n + 1
        self.order_z = int(Q.degree())
        # z^(j) = sum_l a_l theta_n^(j+l), a_l = k^-n binom(-n, l) (B/k)^l.
        L = n_series if model.B > 0.0 else 1
        # powers by repeated products (libm's pow, behind **, differs between CPUs)
        k_n = 1.0 / math.prod([model.k] * n)
        a = [k_n * math.comb(n + l - 1, l) * math.prod([-model.B / model.k] * l) for l in range(L)]
        self.order = self.order_z + L - 1  # theta_n derivatives needed
        Sz = np.zeros((self.order_z + 2, self.order + 2))
        for j in range(self.order_z + 2):
            for l in range(L):
                if j + l <= self.order + 1:
                    Sz[j, j + l] = a[l]
        rows = []
        for i in range(self.m):  # angles
            rows.append(np.pad(P[i].coef, (0, self.order_z + 2 - len(P[i].coef))))
        for i in range(self.m):  # velocities: s P_i
            rows.append(np.pad((s * P[i]).coef, (0, self.order_z + 2 - len((s * P[i]).coef))))
        rows.append(np.pad(Q.coef, (0, self.order_z + 2 - len(Q.coef))))
        # maps theta_n derivatives 0..order+1 to [x, tau]
        self.Mx = fixed_linalg.matmul(np.array(rows), Sz)
        self.n_derivs = self.order + 2
        self._map = fixed_linalg.matvec(self.Mx, "feedforward")

    def __call__(self, thd: np.ndarray) -> tuple[np.ndarray, float]:
        """``thd``: last load's derivatives 0..order+1 -> (x_ref [theta, omega], tau_m)."""
        x, tau = self.evaluate(np.asarray(thd, dtype=float).tolist())
        return np.array(x), tau

    def evaluate(self, thd: Sequence[float]) -> tuple[list[float], float]:
        """:meth:`__call__` on and to Python floats (fixed-order sums, the per-step path)."""
        v = self._map(thd)
        return v[:-1], v[-1]


