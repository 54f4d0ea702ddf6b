"""Dense linear algebra whose results do not depend on the CPU's BLAS/LAPACK kernel.

OpenBLAS picks its kernels per CPU (or as ``OPENBLAS_CORETYPE`` forces); they sum in
different orders and some fuse multiply-adds, so ``@``, ``np.dot``, ``np.convolve`` (a
BLAS ``ddot``), ``expm``, ``solve``, ``solve_discrete_are``, ``eigh`` and least squares
differ in their last bits from one CPU to the next, and a closed loop with an encoder
amplifies those bits (``docs/design.md``, "Determinism").  Everything here is built
from elementwise IEEE operations (correctly rounded on every CPU) and sums in an order
fixed by the code, never by a kernel: same inputs, same bits.  Sizes are the controller's
(up to ~25 states), where these are fast enough for one-off computations (milliseconds).

The per-step products are :func:`matvec`: each row summed left to right over its
nonzeros, in C (:mod:`flexdrive_common.native`) or, where that cannot be compiled, in
generated Python with the same operations (CPython neither reorders nor fuses float
operations): the same bits either way.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from flexdrive_common import native

#: Taylor degree of :func:`expm` at scaled 1-norm <= 1/2: tail < 2^-19/19! ~ 2e-23.
_TAYLOR = 16


class FixedLinAlgError(np.linalg.LinAlgError):
    """A matrix is singular or an iteration did not converge (a ``LinAlgError``, as
    the LAPACK routines these replace raise)."""


def matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` as the outer products of A's columns and B's rows, added k = 0, 1, ..."""
    A = np.asarray(A)
    B = np.asarray(B)
    vec = B.ndim == 1
    if vec:
        B = B[:, None]
    C = A[:, :1] * B[:1, :]
    for k in range(1, A.shape[1]):
        C = C + A[:, k:k + 1] * B[k:k + 1, :]
    return C[:, 0] if vec else C


def dot(a: Sequence[float], b: Sequence[float]) -> float:
    """Correctly rounded ``sum a_i b_i`` of the rounded products (order-free)."""
    return math.fsum(x * y for x, y in zip(np.asarray(a, float).tolist(), np.asarray(b, float).tolist()))


def norm1(A: np.ndarray) -> float:
    """Largest absolute column sum (``math.fsum``: order-free)."""
    return max((math.fsum(np.abs(col).tolist()) for col in np.asarray(A, float).T), default=0.0)


def solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A^-1 B`` by Gauss-Jordan elimination with partial pivoting, rows in fixed order."""
    A = np.array(A, dtype=float)
    vec = np.ndim(B) == 1
    X = np.array(B, dtype=float).reshape(A.shape[0], -1)
    n = A.shape[0]
    for j in range(n):
        p = j + int(np.argmax(np.abs(A[j:, j])))  # first maximum: deterministic
        if not abs(A[p, j]) > 0.0 or not math.isfinite(A[p, j]):
            raise FixedLinAlgError(f"singular matrix (pivot {j})")
        if p != j:
            A[[j, p]] = A[[p, j]]
            X[[j, p]] = X[[p, j]]
        piv = A[j, j]
        A[j] = A[j] / piv
        X[j] = X[j] / piv
        for i in range(n):
            if i != j and A[i, j] != 0.0:
                f = A[i, j]
                A[i] = A[i] - f * A[j]
                X[i] = X[i] - f * X[j]
    return X[:, 0] if vec else X


def balance(A: np.ndarray) -> np.ndarray:
    """Powers of two ``d`` (exact scalings) that bring the row and column norms of
    ``diag(d)^-1 A diag(d)`` together off the diagonal (LAPACK ``gebal``'s idea without
    permutations; its norms are ``fsum``s, so the choice is the same on every CPU)."""
    M = np.abs(np.array(A, dtype=float))
    np.fill_diagonal(M, 0.0)
    n = M.shape[0]
    d = np.ones(n)
    for _ in range(30):
        done = True
        for i in range(n):
            c, r = math.fsum(M[:, i].tolist()), math.fsum(M[i, :].tolist())
            if c == 0.0 or r == 0.0:
                continue
            e = math.frexp(r / c)[1] // 2
            if e != 0 and c * math.ldexp(1.0, e) + r * math.ldexp(1.0, -e) < 0.95 * (c + r):
                M[:, i] *= math.ldexp(1.0, e)
                M[i, :] *= math.ldexp(1.0, -e)
                d[i] *= math.ldexp(1.0, e)
                done = False
        if done:
            break
    return d


def expm(A: np.ndarray, degree: int = _TAYLOR, theta: float = 0.5) -> np.ndarray:
    """Matrix exponential: balanced (:func:`balance`), scaled by ``2^-s`` to a 1-norm of
    at most ``theta``, a Taylor polynomial of ``degree`` by Horner's rule, squared ``s``
    times; every product :func:`matmul`, no solve.  (The controller uses degree 16 at
    1/2, the plant degree 18 at 1: each its own accuracy checks.)"""
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    if n == 0:
        return np.zeros((0, 0))
    d = balance(A)
    X = A * d[None, :] / d[:, None]
    nrm = norm1(X)
    s = math.frexp(nrm / theta)[1] if nrm > theta else 0  # nrm 2^-s <= theta
    X = X * math.ldexp(1.0, -s)
    eye = np.eye(n)
    E = eye + X / float(degree)
    for j in range(degree - 1, 0, -1):
        E = eye + matmul(X, E) / float(j)
    for _ in range(s):
        E = matmul(E, E)
    return E * d[:, None] / d[None, :]


def zoh(A: np.ndarray, G: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation ``(Phi, Gamma)`` of ``x' = A x + G u`` over ``h``
    s from one exponential of ``[[A, G], [0, 0]] h`` (no inverse of a singular ``A``)."""
    nx, nu = G.shape
    aug = np.zeros((nx + nu, nx + nu))
    aug[:nx, :nx] = A * h
    aug[:nx, nx:] = G * h
    E = expm(aug)
    return E[:nx, :nx].copy(), E[:nx, nx:].copy()


def foh(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray,
        h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First-order-hold (triangle) discretisation over ``h`` s, the construction of
    ``scipy.signal.cont2discrete(method='foh')`` on :func:`expm` and :func:`matmul`."""
    n, m = B.shape
    em = np.zeros((n + 2 * m, n + 2 * m))
    em[:n, :n] = A * h
    em[:n, n:n + m] = B * h
    em[n:n + m, n + m:] = np.eye(m)
    ms = expm(em)
    ms11, ms12, ms13 = ms[:n, :n], ms[:n, n:n + m], ms[:n, n + m:]
    Bd = ms12 - ms13 + matmul(ms11, ms13)
    Dd = D + matmul(C, ms13)
    return ms11.copy(), Bd, np.array(C, dtype=float), Dd


def dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
         S: np.ndarray | None = None, max_iter: int = 100) -> np.ndarray:
    """Stabilising solution ``X`` of the discrete algebraic Riccati equation of
    ``scipy.linalg.solve_discrete_are(A, B, Q, R, s=S)``, by the structure-preserving
    doubling algorithm (quadratic convergence; each step one :func:`solve`).
    A cross term ``S`` is removed first (``A - B R^-1 S'``, ``Q - S R^-1 S'``).
    Raises :class:`FixedLinAlgError` if it does not converge (no stabilising solution,
    e.g. modes on the unit circle that the input or the measurement cannot reach)."""
    A = np.array(A, dtype=float)
    B = np.array(B, dtype=float)
    Q = np.array(Q, dtype=float)
    R = np.atleast_2d(np.array(R, dtype=float))
    n = A.shape[0]
    RiBt = solve(R, B.T)  # R^-1 B'
    if S is not None:
        S = np.array(S, dtype=float)
        RiSt = solve(R, S.T)
        A = A - matmul(B, RiSt)
        Q = Q - matmul(S, RiSt)
    Ak, Gk, Hk = A, matmul(B, RiBt), 0.5 * (Q + Q.T)
    Gk = 0.5 * (Gk + Gk.T)
    eye = np.eye(n)
    for _ in range(max_iter):
        W = eye + matmul(Gk, Hk)
        WiA = solve(W, Ak)  # (I + G H)^-1 A
        WiG = solve(W, Gk)  # (I + G H)^-1 G
        AkT = Ak.T.copy()
        H_new = Hk + matmul(AkT, matmul(Hk, WiA))
        Gk = Gk + matmul(Ak, matmul(WiG, AkT))
        Ak = matmul(Ak, WiA)
        H_new = 0.5 * (H_new + H_new.T)
        Gk = 0.5 * (Gk + Gk.T)
        if not np.all(np.isfinite(H_new)):
            break
        change = norm1(H_new - Hk)
        Hk = H_new
        if change <= 1e-14 * norm1(Hk) and norm1(Ak) <= 1e-8:
            return Hk
    raise FixedLinAlgError("the Riccati equation's doubling iteration did not converge "
                           "(no stabilising solution)")


def symmetric_eig(S: np.ndarray, sweeps: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending) and orthonormal eigenvectors (columns) of a symmetric
    matrix by cyclic Jacobi rotations in fixed order (``numpy.linalg.eigh``'s result, to
    rounding, with the sign of each vector fixed: its largest entry positive)."""
    A = np.array(S, dtype=float)
    A = 0.5 * (A + A.T)
    n = A.shape[0]
    V = np.eye(n)
    for _ in range(sweeps):
        off = math.fsum((A[i, j] * A[i, j] for i in range(n) for j in range(n) if i != j))
        if off <= 1e-32 * math.fsum((A * A).ravel().tolist()) or off == 0.0:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                t = math.copysign(1.0, theta) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                rp, rq = A[p].copy(), A[q].copy()
                A[p], A[q] = c * rp - s * rq, s * rp + c * rq
                cp, cq = A[:, p].copy(), A[:, q].copy()
                A[:, p], A[:, q] = c * cp - s * cq, s * cp + c * cq
                vp, vq = V[:, p].copy(), V[:, q].copy()
                V[:, p], V[:, q] = c * vp - s * vq, s * vp + c * vq
    w = np.diag(A).copy()
    order = sorted(range(n), key=lambda i: (w[i], i))
    w, V = w[order], V[:, order]
    for i in range(n):
        k = int(np.argmax(np.abs(V[:, i])))
        if V[k, i] < 0.0:
            V[:, i] = -V[:, i]
    return w, V


def lstsq(A: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares ``min |A x - y|`` by Householder QR in fixed order; returns ``x``
    and ``(A'A)^-1`` (= ``R^-1 R^-T``, for a covariance).  ``A`` must have full column
    rank (:class:`FixedLinAlgError` otherwise)."""
    R = np.array(A, dtype=float)
    b = np.array(y, dtype=float)
    m, p = R.shape
    for j in range(p):
        v = R[j:, j].copy()
        nv = math.sqrt(math.fsum((v * v).tolist()))
        if nv == 0.0:
            raise FixedLinAlgError(f"rank-deficient least squares (column {j})")
        alpha = -math.copysign(nv, v[0])
        v[0] -= alpha
        vv = math.fsum((v * v).tolist())
        for k in range(j, p):
            R[j:, k] -= v * (2.0 * math.fsum((v * R[j:, k]).tolist()) / vv)
        b[j:] -= v * (2.0 * math.fsum((v * b[j:]).tolist()) / vv)
    Rt = np.triu(R[:p, :p])
    x = solve(Rt, b[:p])
    Ri = solve(Rt, np.eye(p))
    return x, matmul(Ri, Ri.T)


def polymul(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Product of two polynomials (coefficient lists, either order), every coefficient
    summed in a fixed order (``np.convolve`` is a BLAS ``ddot``)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    out = np.zeros(len(a) + len(b) - 1)
    for i, ai in enumerate(a.tolist()):
        out[i:i + len(b)] += ai * b
    return out


MatVec = Callable[..., list]


def _compile(src: str, name: str) -> Callable:
    namespace: dict = {"nan": math.nan, "inf": math.inf}  # repr of non-finite coefficients
    exec(compile(src, f"<{name}>", "exec"), namespace)  # noqa: S102
    return namespace[name]


def _terms(row: list[float], var: str) -> list[str]:
    """A row's nonzero terms ``coef * var_c`` (``var_c`` for 1.0), in column order."""
    return [f"{var}_{c}" if v == 1.0 else f"{v!r} * {var}_{c}" for c, v in enumerate(row) if v != 0.0]


def _unpack(var: str, n: int) -> str:
    """``    var_0, var_1, ... = var``: locals are cheaper to read than list items."""
    return f"    {', '.join(f'{var}_{c}' for c in range(n))}, = {var}\n" if n else ""


def compile_matvec(M: np.ndarray, name: str = "matvec") -> Callable[[Sequence[float]], list]:
    """``f(x) -> M x`` (a list of floats) as one generated Python function: each row
    the sum of its nonzero terms, left to right, with the coefficients as exact float
    literals (``repr`` round-trips).  Exact zeros are left out and 1.0 not multiplied
    (both exact), so the result is the fixed-order sum on every CPU.  The fallback of
    :func:`matvec` (about 50 ns a term)."""
    M = np.atleast_2d(np.asarray(M, dtype=float))
    rows = [" + ".join(_terms(r, "x")) or "0.0" for r in M.tolist()]
    return _compile(f"def {name}(x):\n" + _unpack("x", M.shape[1])
                    + "    return [" + ",\n            ".join(rows) + "]\n", name)


def matvec(M: np.ndarray, name: str = "matvec") -> MatVec:
    """``f(*parts) -> M x`` (a list of floats) for ``x`` the concatenation of the parts
    (floats, or lists or tuples of floats): so ``[x; u]`` needs no list built.

    Each row is its first nonzero term plus the others left to right, exact zeros left
    out: the C :class:`~flexdrive_common.native` ``Affine`` when it is available (about
    0.1 us a call plus 1 ns a term), else :func:`compile_matvec` on the joined parts.
    Both do exactly these operations in this order, so the bits are the same whichever
    runs, on every CPU (a 1.0 coefficient multiplies in C and not in Python: exact)."""
    M = np.atleast_2d(np.asarray(M, dtype=float))
    if native.fastpath is not None:
        rowptr, col, val = [0], [], []
        for row in M.tolist():
            for c, v in enumerate(row):
                if v != 0.0:
                    col.append(c)
                    val.append(v)
            rowptr.append(len(val))
        return native.fastpath.Affine(M.shape[1], rowptr, col, val)
    f = compile_matvec(M, name)

    def joined(*parts: float | Sequence[float]) -> list:
        x: list[float] = []
        for p in parts:
            if isinstance(p, (list, tuple)):
                x.extend(p)
            else:
                x.append(p)
        return f(x)
    return joined


def add_matvec(G: np.ndarray, name: str = "add_matvec") -> MatVec:
    """``f(p, u) -> p + G u`` (``p`` a list, ``u`` parts as :func:`matvec`), each row
    ``p[r]`` followed by G's terms left to right (a fixed order): ``p = M x`` computed
    once can serve two inputs ``u``.  It is :func:`matvec` of ``[I, G]``."""
    G = np.atleast_2d(np.asarray(G, dtype=float))
    return matvec(np.hstack([np.eye(G.shape[0]), G]), name)
