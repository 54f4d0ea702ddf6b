"""Small dense linear algebra whose results do not depend on the CPU's BLAS kernel.

``numpy``'s ``@`` and ``scipy.linalg.expm`` call OpenBLAS/LAPACK, whose kernels (chosen
per CPU, or forced by ``OPENBLAS_CORETYPE``) sum in different orders and may fuse
multiply-adds: their last bits differ from one CPU to the next, and a closed loop with
an encoder or Coulomb friction amplifies them (``../shared/NOTES.md``, "Determinism").
Here every product is an elementwise multiply followed by additions in a fixed order
(elementwise IEEE operations are correctly rounded on every CPU), and the per-step
affine map is compiled to plain Python float arithmetic.  Same inputs, same bits.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

#: Taylor degree and scaled norm bound of :func:`expm_fixed`: the series' tail beyond
#: degree 18 at norm 1 is below 1/19! ~ 8e-18, under a tenth of the unit round-off.
_TAYLOR_DEGREE = 18
_THETA = 1.0


def matmul_fixed(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` as a sum of outer products, added in the order k = 0, 1, ... ."""
    C = A[:, :1] * B[:1, :]
    for k in range(1, A.shape[1]):
        C = C + A[:, k:k + 1] * B[k:k + 1, :]
    return C


def norm1(A: np.ndarray) -> float:
    """Largest absolute column sum (correctly rounded sums, so order-free)."""
    return max(math.fsum(abs(float(v)) for v in col) for col in A.T)


def balance(A: np.ndarray) -> np.ndarray:
    """Powers of two ``d`` such that ``A[i, j] d[j] / d[i]`` has comparable row and
    column norms (the idea of LAPACK's ``gebal``, without permutations).  Scaling by
    powers of two is exact; the choice uses exact operations only (``frexp``)."""
    B = np.abs(np.asarray(A, dtype=float))
    n = B.shape[0]
    np.fill_diagonal(B, 0.0)
    d = np.ones(n)
    for _ in range(20):  # sweeps; converges in a few
        changed = False
        for i in range(n):
            c = math.fsum(B[:, i].tolist())
            r = math.fsum(B[i, :].tolist())
            if c == 0.0 or r == 0.0:
                continue
            e = math.frexp(r / c)[1] // 2  # f = 2^e brings c f and r / f together
            f = math.ldexp(1.0, e)
            if e != 0 and c * f + r / f < 0.95 * (c + r):
                B[:, i] *= f
                B[i, :] /= f
                d[i] *= f
                changed = True
        if not changed:
            break
    return d


def expm_fixed(A: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a degree-18 Taylor polynomial.

    ``A`` is balanced (:func:`balance`) and scaled by ``2^-s`` (exact) so that its
    1-norm is at most 1, the polynomial is evaluated by Horner's rule and squared ``s``
    times, all with :func:`matmul_fixed`.  No LAPACK solve (a Padé approximant would
    need one).  Rows of ``A`` that are exactly zero give rows of the identity exactly.
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    d = balance(A)
    A = A * d[None, :] / d[:, None]
    nrm = norm1(A)
    s = 0
    if nrm > _THETA:
        s = math.frexp(nrm / _THETA)[1]  # nrm / THETA < 2^s
    X = A * math.ldexp(1.0, -s)
    eye = np.eye(n)
    E = eye + X / float(_TAYLOR_DEGREE)
    for j in range(_TAYLOR_DEGREE - 1, 0, -1):
        E = eye + matmul_fixed(X, E) / float(j)
    for _ in range(s):
        E = matmul_fixed(E, E)
    return E * d[:, None] / d[None, :]


def zoh_fixed(A: np.ndarray, G: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation ``(Phi, Gamma)`` of ``x' = A x + G u`` over
    ``h`` seconds, from one :func:`expm_fixed` of ``[[A, G], [0, 0]] h`` (no inverse
    of ``A``, which is singular for a chain with a rigid-body mode)."""
    nx, nu = G.shape
    # Each input column is scaled by a power of two (exact) to a 1-norm below 1: the
    # exponential of [[A h, G h D], [0, 0]] holds Gamma D, and the norm that sets the
    # number of squarings is A's, not that of 1/J-sized input columns (measured against
    # a 40-digit mpmath.expm: 1e-16 of the largest entry at 1 ms, 3e-14 at 50 ms).
    Gh = G * h
    scale = [math.ldexp(1.0, -math.frexp(norm1(Gh[:, c:c + 1]))[1]) if Gh[:, c].any() else 1.0
             for c in range(nu)]
    aug = np.zeros((nx + nu, nx + nu))
    aug[:nx, :nx] = A * h
    aug[:nx, nx:] = Gh * np.array(scale)
    E = expm_fixed(aug)
    return E[:nx, :nx].copy(), E[:nx, nx:] / np.array(scale)


AffineMap = Callable[[Sequence[float], Sequence[float]], list]


def compile_affine(Phi: np.ndarray, Gamma: np.ndarray) -> AffineMap:
    """``f(x, u) -> Phi x + Gamma u`` as one generated Python function.

    Each output is a single expression, summed left to right with the coefficients
    as exact float literals (``repr`` round-trips); exact zeros are left out and
    ``1.0 * x`` is written ``x`` (both exact).  For the plant's 8-9 states this is
    about four times faster than building arrays and calling ``@``, and its bits
    are the same on every CPU (CPython neither reorders nor fuses float operations).
    """
    nx, nu = Gamma.shape
    xs = [f"x{c}" for c in range(Phi.shape[1])]
    us = [f"u{c}" for c in range(nu)]
    rows = []
    for r in range(nx):
        terms = []
        for coef, name in zip([*Phi[r], *Gamma[r]], xs + us):
            coef = float(coef)
            if coef == 0.0:
                continue
            terms.append(name if coef == 1.0 else f"{coef!r} * {name}")
        rows.append(" + ".join(terms) if terms else "0.0")
    src = ["def affine(x, u):"]
    if xs:
        src.append(f"    {', '.join(xs)}, = x")
    if us:
        src.append(f"    {', '.join(us)}, = u")
    src.append("    return [" + ",\n            ".join(rows) + "]")
    namespace: dict = {}
    exec(compile("\n".join(src), "<compile_affine>", "exec"), namespace)  # noqa: S102
    return namespace["affine"]
