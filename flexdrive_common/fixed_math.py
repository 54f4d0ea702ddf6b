"""``sin``, ``cos``, ``exp``, ``tanh`` with the same bits on every x86-64 CPU.

glibc's libm (behind ``math.sin``, ``numpy.sin`` of float64 arrays, ``math.exp``...)
picks an implementation per CPU at load time: on a CPU with FMA another variant than on
one without, and they round differently (measured: ``GLIBC_TUNABLES=glibc.cpu.hwcaps=
-AVX2,-FMA`` changes most of 200 000 ``math.sin`` results in the last bit, and so the
identification's excitation).  These are fdlibm's algorithms (Cody-Waite reduction,
its minimax polynomials) in plain float arithmetic, which CPython and numpy never fuse
or reorder: within about one unit in the last place of the correctly rounded value, and
the same bits everywhere.  Arguments up to about 1e5 rad (the reduction's exact range).
"""
from __future__ import annotations

import math

import numpy as np

from flexdrive_common import native

# pi/2 in three pieces, the first two with 33 significant bits (n * piece exact for |n| < 2^20)
_INVPIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_2T = 2.02226624879595063154e-21
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)
_LN2_HI, _LN2_LO, _INVLN2 = 6.93147180369123816490e-01, 1.90821492927058770002e-10, 1.44269504088896338700e+00
_P = (1.66666666666666019037e-01, -2.77777777770155933842e-03, 6.61375632143793436117e-05,
      -1.65339022054652515390e-06, 4.13813679705723846039e-08)


def _reduce(x: float) -> tuple[int, float]:
    n = round(x * _INVPIO2)
    return n, ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_2T


def _ksin(r: float) -> float:
    z = r * r
    s1, s2, s3, s4, s5, s6 = _S
    return r + (z * r) * (s1 + z * (s2 + z * (s3 + z * (s4 + z * (s5 + z * s6)))))


def _kcos(r: float) -> float:
    z = r * r
    c1, c2, c3, c4, c5, c6 = _C
    p = z * (c1 + z * (c2 + z * (c3 + z * (c4 + z * (c5 + z * c6)))))
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + z * p)


def sincos(x: float) -> tuple[float, float]:
    """``(sin x, cos x)`` with one range reduction (the steps of :func:`_reduce`,
    :func:`_ksin`, :func:`_kcos` inlined: this is on the per-step path)."""
    x = float(x)
    n = round(x * _INVPIO2)
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_2T
    z = r * r
    s = r + (z * r) * (-1.66666666666666324348e-01 + z * (8.33333333332248946124e-03 + z * (
        -1.98412698298579493134e-04 + z * (2.75573137070700676789e-06 + z * (
            -2.50507602534068634195e-08 + z * 1.58969099521155010221e-10)))))
    p = z * (4.16666666666666019037e-02 + z * (-1.38888888888741095749e-03 + z * (
        2.48015872894767294178e-05 + z * (-2.75573143513906633035e-07 + z * (
            2.08757232129817482790e-09 + z * -1.13596475577881948265e-11)))))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz) + z * p)
    q = n & 3
    if q == 0:
        return s, c
    if q == 1:
        return c, -s
    if q == 2:
        return -s, -c
    return -c, s


def sin(x: float) -> float:
    return sincos(x)[0]


def cos(x: float) -> float:
    return sincos(x)[1]


def sincos_array(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sincos` elementwise on a float array (the same operations in numpy)."""
    x = np.asarray(x, dtype=float)
    n = np.rint(x * _INVPIO2)
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_2T
    z = r * r
    s1, s2, s3, s4, s5, s6 = _S
    s = r + (z * r) * (s1 + z * (s2 + z * (s3 + z * (s4 + z * (s5 + z * s6)))))
    c1, c2, c3, c4, c5, c6 = _C
    p = z * (c1 + z * (c2 + z * (c3 + z * (c4 + z * (c5 + z * c6)))))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz) + z * p)
    q = np.mod(n, 4.0)
    sn = np.where(q == 0, s, np.where(q == 1, c, np.where(q == 2, -s, -c)))
    cs = np.where(q == 0, c, np.where(q == 1, -s, np.where(q == 2, -c, s)))
    return sn, cs


def exp(x: float) -> float:
    """``e^x``: ``x = k ln2 + r``, fdlibm's rational approximation on ``|r| <= ln2/2``."""
    x = float(x)
    if x > 709.78:
        return math.inf
    if x < -745.2:
        return 0.0
    k = round(x * _INVLN2)
    hi = x - k * _LN2_HI
    lo = k * _LN2_LO
    r = hi - lo
    t = r * r
    p1, p2, p3, p4, p5 = _P
    c = r - t * (p1 + t * (p2 + t * (p3 + t * (p4 + t * p5))))
    y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
    return math.ldexp(y, k)  # exact scaling


def tanh(x: float) -> float:
    """``tanh x = (e^{2x} - 1)/(e^{2x} + 1)`` on :func:`exp` (odd; 1 beyond |x| = 22)."""
    x = float(x)
    a = abs(x)
    if a > 22.0:
        return math.copysign(1.0, x)
    if a < 1e-9:
        return x
    e = exp(2.0 * a)
    return math.copysign((e - 1.0) / (e + 1.0), x)


_SQRT_HALF = 0.7071067811865476
#: the odd series of atanh to s^23: |s| <= 3 - 2 sqrt(2) = 0.172, its tail below 1e-19
_ATANH_TERMS = 12


def log(x: float) -> float:
    """``ln x`` for finite ``x > 0``: ``x = m 2^e`` with ``m`` in ``[sqrt(1/2), sqrt(2))``
    (exact), ``ln m = 2 atanh((m - 1)/(m + 1))`` by its series in fixed order (libm's log
    may take an FMA path on one CPU and not on another)."""
    x = float(x)
    if not (x > 0.0 and math.isfinite(x)):
        raise ValueError(f"log of {x!r}: must be finite and > 0")
    m, e = math.frexp(x)  # 0.5 <= m < 1
    if m < _SQRT_HALF:
        m, e = 2.0 * m, e - 1
    s = (m - 1.0) / (m + 1.0)
    s2 = s * s
    p = 1.0 / (2 * _ATANH_TERMS + 1)
    for k in range(_ATANH_TERMS - 1, -1, -1):
        p = p * s2 + 1.0 / (2 * k + 1)
    return 2.0 * s * p + e * _LN2_HI + e * _LN2_LO


_exp_python, _tanh_python = exp, tanh
if native.fastpath is not None:
    # the same operations in C (flexdrive_common/fastpath.c): the same bits, a third of the time
    exp, tanh = native.fastpath.exp, native.fastpath.tanh  # noqa: F811
