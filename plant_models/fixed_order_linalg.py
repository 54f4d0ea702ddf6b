"""Small dense linear algebra whose results do not depend on the CPU's BLAS kernel.

``numpy``'s ``@`` and ``scipy.linalg.expm`` call OpenBLAS/LAPACK, whose kernels (chosen
per CPU, or forced by ``OPENBLAS_CORETYPE``) sum in different orders and may fuse
multiply-adds: their last bits differ from one CPU to the next, and a closed loop with
an encoder or Coulomb friction amplifies them (``docs/design.md``, "Determinism").
Here every product is an elementwise multiply followed by additions in a fixed order
(elementwise IEEE operations are correctly rounded on every CPU), and the per-step
affine map is a fixed-order sum (:func:`flexdrive_common.fixed_linalg.matvec`).  Same inputs, same bits.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

# The fixed-order products, norms and balancing are the project's one implementation
# (shared with the controller); the names are this module's since the plant's code and
# tests use them.
from flexdrive_common import native
from flexdrive_common.fixed_linalg import balance, expm, matmul as matmul_fixed, matvec, norm1

#: Taylor degree and scaled norm bound of :func:`expm_fixed`: the series' tail beyond
#: degree 18 at norm 1 is below 1/19! ~ 8e-18, under a tenth of the unit round-off.
_TAYLOR_DEGREE = 18
_THETA = 1.0


def expm_fixed(A: np.ndarray) -> np.ndarray:
    """Matrix exponential (:func:`flexdrive_common.fixed_linalg.expm`) by scaling and
    squaring of a degree-18 Taylor polynomial at a 1-norm of at most 1: balanced, no
    LAPACK solve (a Padé approximant would need one), every product in a fixed order.
    Rows of ``A`` that are exactly zero give rows of the identity exactly."""
    return expm(A, _TAYLOR_DEGREE, _THETA)


def _expm_top(X: np.ndarray, r: int) -> np.ndarray:
    """Top ``r`` rows of ``expm_fixed`` for an ``X`` whose rows from ``r`` on are zero.

    Then ``e^X = [[T], [0, I]]``: the polynomial and the squarings need only ``T``, and
    each product is an ``r x r`` by ``r x n`` one (the plant's augmented matrices are
    9 x 15: about half the work of the full products).
    """
    n = X.shape[0]
    top = X[:r]
    nrm = max(norm1(top[:, :r]), norm1(top))
    s = math.frexp(nrm / _THETA)[1] if nrm > _THETA else 0
    top = top * math.ldexp(1.0, -s)
    eye = np.eye(r, n)

    def times_e(Y: np.ndarray, T: np.ndarray) -> np.ndarray:
        """Y[:, :r] T + [0 | Y[:, r:]]: (rows of Y) times [[T], [0, I]]."""
        P = matmul_fixed(Y[:, :r], T)
        P[:, r:] += Y[:, r:]
        return P

    T = eye + top / float(_TAYLOR_DEGREE)
    for j in range(_TAYLOR_DEGREE - 1, 0, -1):
        T = eye + times_e(top, T) / float(j)
    for _ in range(s):
        T = times_e(T, T)
    return T


def zoh_fixed(A: np.ndarray, G: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation ``(Phi, Gamma)`` of ``x' = A x + G u`` over
    ``h`` seconds, from the exponential of ``[[A, G], [0, 0]] h`` as in
    :func:`expm_fixed` (no inverse of ``A``, which is singular for a chain with a
    rigid-body mode)."""
    nx, nu = G.shape
    # Each input column is scaled by a power of two (exact) to a 1-norm below 1: the
    # exponential of [[A h, G h D], [0, 0]] holds Gamma D; then the whole is balanced.
    # The norm that sets the number of squarings is then the balanced A's, not that of
    # 1/J-sized input columns or of k/J-sized velocity rows.
    Gh = G * h
    scale = np.array([math.ldexp(1.0, -math.frexp(norm1(Gh[:, c:c + 1]))[1])
                      if Gh[:, c].any() else 1.0 for c in range(nu)])
    aug = np.zeros((nx + nu, nx + nu))
    aug[:nx, :nx] = A * h
    aug[:nx, nx:] = Gh * scale
    d = balance(aug)
    T = _expm_top(aug * d[None, :] / d[:, None], nx) * d[:nx, None] / d[None, :]
    return T[:, :nx].copy(), T[:, nx:] / scale


def zoh_double(Phi: np.ndarray, Gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ZOH map over twice the length: ``(Phi^2, Phi Gamma + Gamma)``."""
    return matmul_fixed(Phi, Phi), matmul_fixed(Phi, Gamma) + Gamma


AffineMap = Callable[[Sequence[float], Sequence[float]], list]
#: one output of an affine map: (index into [x..., u...], coefficient; None for 1.0)
Terms = list[list[tuple[int, "float | None"]]]


def affine_terms(Phi: np.ndarray, Gamma: np.ndarray) -> Terms:
    """The nonzero terms of ``Phi x + Gamma u`` row by row, in the order they are
    summed; exact zeros are left out and a coefficient 1.0 is ``None`` (both exact)."""
    terms = []
    for r in range(Gamma.shape[0]):
        row = []
        for c, coef in enumerate([*Phi[r].tolist(), *Gamma[r].tolist()]):
            if coef != 0.0:
                row.append((c, None if coef == 1.0 else coef))
        terms.append(row)
    return terms


def compile_affine(Phi: np.ndarray, Gamma: np.ndarray) -> AffineMap:
    """``f(x, u) -> Phi x + Gamma u``: :func:`flexdrive_common.fixed_linalg.matvec` of
    ``[Phi, Gamma]``, each output summed left to right over :func:`affine_terms` (in C,
    or in generated Python where C cannot be compiled: the same bits, on every CPU)."""
    return matvec(np.hstack([Phi, Gamma]), "plant_affine")


def lazy_affine(Phi: np.ndarray, Gamma: np.ndarray, install: Callable[[AffineMap], None],
                compile_after: int = 16) -> AffineMap:
    """:func:`compile_affine` at once where the C path runs (building it is cheap);
    otherwise ``Phi x + Gamma u`` evaluated term by term (about 8 us a call) for its
    first ``compile_after`` calls, then compiled and handed to ``install`` (which puts
    it where the caller looks it up).  Same terms in the same order either way, so
    the same bits: for maps that are rarely used (the plant's sub-step maps of rare
    friction regimes) generating Python would cost more than it saves."""
    if native.fastpath is not None:
        return compile_affine(Phi, Gamma)
    terms = affine_terms(Phi, Gamma)
    uses = 0
    compiled: AffineMap | None = None

    def affine(x: Sequence[float], u: Sequence[float]) -> list:
        nonlocal uses, compiled
        if compiled is not None:  # a caller that kept this function
            return compiled(x, u)
        uses += 1
        if uses > compile_after:
            compiled = compile_affine(Phi, Gamma)
            install(compiled)
            return compiled(x, u)
        v = (*x, *u)
        out = []
        for row in terms:
            acc = None
            for c, coef in row:
                t = v[c] if coef is None else coef * v[c]
                acc = t if acc is None else acc + t
            out.append(0.0 if acc is None else acc)
        return out

    return affine
