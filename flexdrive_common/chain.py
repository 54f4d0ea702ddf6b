"""Linear model of a motor driving ``n`` inertias through identical spring/damper joints.

Coordinates ``q = [theta_m, theta_1 .. theta_n]`` (rad); state ``x = [q, dq/dt]``.
Equation (1) of the paper, ``M q'' + D q' + K q = T``, with the joints motor-1, 1-2,
..., (n-1)-n, each of stiffness ``k`` (N m/rad) and damping ``B`` (N m s/rad), a
viscous friction ``b_visc`` on the motor, the motor torque on the motor and an
external torque on the last load.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from flexdrive_common import fixed_linalg


def chain_matrices(J_m: float, J: Sequence[float], k: float, B: float,
                   b_visc: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inertia, damping and stiffness matrices ``(M, D, K)`` of the chain, size n+1."""
    n = len(J)
    m = n + 1
    lap = np.zeros((m, m))
    for j in range(n):  # joint between body j and body j+1
        lap[j, j] += 1.0
        lap[j + 1, j + 1] += 1.0
        lap[j, j + 1] -= 1.0
        lap[j + 1, j] -= 1.0
    M = np.diag([J_m, *J])
    D = B * lap
    D[0, 0] += b_visc
    K = k * lap
    return M, D, K


def chain_state_space(J_m: float, J: Sequence[float], k: float, B: float,
                      b_visc: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Continuous state space ``x' = A x + G [tau_m, tau_ext]`` of the chain.

    ``tau_m`` acts on the motor, ``tau_ext`` on the last load (N m).
    """
    M, D, K = chain_matrices(J_m, J, k, B, b_visc)
    m = M.shape[0]
    Jd = np.diag(M)[:, None]
    A = np.zeros((2 * m, 2 * m))
    A[:m, m:] = np.eye(m)
    A[m:, :m] = -K / Jd  # M is diagonal: elementwise, no BLAS product
    A[m:, m:] = -D / Jd
    G = np.zeros((2 * m, 2))
    G[m, 0] = 1.0 / M[0, 0]
    G[2 * m - 1, 1] = 1.0 / M[-1, -1]
    return A, G


def zoh(A: np.ndarray, G: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation over ``h`` seconds.

    One matrix exponential of the augmented matrix ``[[A, G], [0, 0]] h`` gives
    ``Phi = e^{A h}`` and ``Gamma = int_0^h e^{A s} ds G`` together, without
    inverting ``A`` (which is singular: the chain has a rigid-body mode).  The
    exponential is :func:`flexdrive_common.fixed_linalg.expm`: the same bits on every
    CPU (scipy's goes through BLAS).
    """
    return fixed_linalg.zoh(A, G, h)


def modal_frequencies(J_m: float, J: Sequence[float], k: float) -> np.ndarray:
    """Undamped natural frequencies (rad/s) of the flexible modes, ascending."""
    M, _, K = chain_matrices(J_m, J, k, 0.0)
    r = 1.0 / np.sqrt(np.diag(M))  # M^-1/2 K M^-1/2: symmetric, same eigenvalues
    w2 = fixed_linalg.symmetric_eig(r[:, None] * K * r[None, :])[0][1:]  # rigid mode dropped
    return np.sqrt(np.maximum(w2, 0.0))
