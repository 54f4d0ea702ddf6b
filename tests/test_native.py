"""The C per-step path (flexdrive_common/fastpath.c) computes exactly what its Python
fallback computes, and the FMUs carry it.

The whole closed loop with and without it is compared byte for byte in
tests/test_determinism.py (configuration ``python-fallback``); here each piece is
compared bit for bit on many inputs, the edge cases included.
"""
from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from flexdrive_common import fixed_linalg as fl
from flexdrive_common import fixed_math, native

ROOT = Path(__file__).resolve().parent.parent
fastpath = native.fastpath


def _bits(values: list[float]) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


def test_the_c_path_is_there() -> None:
    """This machine has gcc and the Python headers (CI's too): the C path must load,
    or every speed figure of the benchmark would be the fallback's."""
    assert fastpath is not None, native.reason
    assert fastpath.SOURCE_SHA == native.source_sha()


def _matrices(rng: np.random.Generator) -> list[np.ndarray]:
    """Dense, sparse, with 1.0 and -0.0 coefficients, an empty row, one column."""
    out = []
    for rows, cols, density in ((9, 11, 1.0), (35, 31, 0.6), (8, 3, 0.3), (1, 1, 1.0), (4, 7, 0.0)):
        M = rng.standard_normal((rows, cols)) * 10.0 ** rng.integers(-6, 6, (rows, cols))
        M[rng.random((rows, cols)) > density] = 0.0
        M[rng.random((rows, cols)) < 0.1] = 1.0
        M[rng.random((rows, cols)) < 0.05] = -0.0
        out.append(M)
    return out


def test_affine_equals_the_python_fallback_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    for M in _matrices(rng):
        c_map, py_map = fl.matvec(M), fl.compile_matvec(M)
        assert isinstance(c_map, fastpath.Affine) and c_map.shape == M.shape
        for _ in range(200):
            x = (rng.standard_normal(M.shape[1]) * 10.0 ** rng.integers(-8, 8, M.shape[1])).tolist()
            assert _bits(c_map(x)) == _bits(py_map(x))
        special = [math.inf, -math.inf, math.nan, -0.0, 5e-324, 1.7e308][:M.shape[1]]
        x = special + [1.0] * (M.shape[1] - len(special))
        got, want = c_map(x), py_map(x)
        assert [math.isnan(v) for v in got] == [math.isnan(v) for v in want]
        assert _bits([0.0 if math.isnan(v) else v for v in got]) == \
            _bits([0.0 if math.isnan(v) else v for v in want])


def test_affine_takes_parts_and_refuses_a_wrong_length() -> None:
    M = np.arange(1.0, 13.0).reshape(3, 4)
    f = fl.matvec(M)
    x = [0.5, -2.0, 3.25, 7.0]
    want = (M @ np.array(x)).tolist()
    assert f(x) == want
    assert f(x[:2], x[2], (x[3],)) == want
    assert f(np.float64(x[0]), x[1:3], 7) == want  # numpy scalars and ints as floats
    with pytest.raises(ValueError, match="3 input values, the matrix has 4 columns"):
        f(x[:3])
    with pytest.raises(ValueError, match="more than 4 input values"):
        f(x, 1.0)
    with pytest.raises(TypeError, match="a part must be a float"):
        f("abcd")


def test_add_matvec_is_p_plus_g_u_in_that_order() -> None:
    rng = np.random.default_rng(4)
    G = rng.standard_normal((6, 2))
    p, u = rng.standard_normal(6).tolist(), rng.standard_normal(2).tolist()
    want = [pr + g0 * u[0] + g1 * u[1] for pr, (g0, g1) in zip(p, G.tolist())]
    assert _bits(fl.add_matvec(G)(p, u)) == _bits(want)


@pytest.mark.parametrize("name", ["exp", "tanh"])
def test_exp_and_tanh_equal_the_python_ones_bit_for_bit(name: str) -> None:
    c_f, py_f = getattr(fastpath, name), getattr(fixed_math, f"_{name}_python")
    assert getattr(fixed_math, name) is c_f
    rng = np.random.default_rng(5)
    xs = np.concatenate([rng.uniform(-30, 30, 100_000), rng.uniform(-800, 800, 20_000),
                         rng.uniform(-2e-9, 2e-9, 5_000), np.ldexp(1.0, np.arange(-60, 10))]).tolist()
    xs += [0.0, -0.0, 709.78, 709.78 + 1e-12, -745.2, -745.2 - 1e-12, 22.0, -22.0, 1e-9, -1e-9,
           math.inf, -math.inf, 0.5 * math.log(2.0), 1.5 * math.log(2.0)]
    xs += [-x for x in xs]
    assert _bits([c_f(x) for x in xs]) == _bits([py_f(x) for x in xs])
    for f in (c_f, py_f):
        with pytest.raises(ValueError):
            f(math.nan)


def test_fallback_when_disabled() -> None:
    """FLEXDRIVE_NATIVE=0: no C path, the reason says why, and the maps still work."""
    code = ("from flexdrive_common import native, fixed_linalg as fl, fixed_math as fm\n"
            "print(native.fastpath, native.reason, fl.matvec([[2.0, 3.0]])([1.0], 1.0), "
            "fm.exp is fm._exp_python)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         env=dict(os.environ, FLEXDRIVE_NATIVE="0"), check=True).stdout
    assert out.split() == ["None", "FLEXDRIVE_NATIVE=0", "[5.0]", "True"]


def test_compiled_into_the_cache_when_not_beside(tmp_path: Path) -> None:
    """A copy of the package without the built module compiles one into the cache
    (XDG_CACHE_HOME) and loads it; the source's hash names it."""
    pkg = tmp_path / "flexdrive_common"
    pkg.mkdir()
    for name in ("__init__.py", "native.py", "fastpath.c"):
        (pkg / name).write_bytes((ROOT / "flexdrive_common" / name).read_bytes())
    code = "from flexdrive_common import native; print(native.reason)"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, check=True,
                         env=dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"),
                                  PYTHONPATH=str(tmp_path))).stdout.strip()
    assert out.startswith(str(tmp_path / "cache" / "flexdrive" / "native" / f"_fastpath-{native.source_sha()}"))


@pytest.mark.parametrize("fmu", ["FlexibleDrive.fmu", "SensorlessPID.fmu"])
def test_the_fmus_carry_the_c_path_of_this_source(fmu: str) -> None:
    with zipfile.ZipFile(ROOT / "dist" / fmu) as zf:
        names = zf.namelist()
        src = zf.read("resources/flexdrive_common/fastpath.c")
    assert f"resources/flexdrive_common/{native.built_name()}" in names
    assert src == native.SOURCE.read_bytes()


def test_horner_equals_the_trajectories_python_horner_bit_for_bit() -> None:
    """The move's derivative polynomials (sensorless.trajectories) in C and in Python."""
    from sensorless.trajectories import _horner, smoothstep

    p = smoothstep(8)
    polys = [p.coef.tolist()]
    for _ in range(9):
        p = p.deriv()
        polys.append(p.coef.tolist())
    rng = np.random.default_rng(6)
    polys += [rng.standard_normal(int(n)).tolist() for n in rng.integers(1, 20, 30)]
    f = fastpath.Horner(polys)
    for x in np.concatenate([rng.uniform(0.0, 1.0, 2000), rng.uniform(-3.0, 3.0, 200),
                             [0.0, -0.0, 1.0, 0.5]]).tolist():
        assert _bits(f(x)) == _bits([_horner(c, x) for c in polys])
    with pytest.raises(ValueError, match="non-empty"):
        fastpath.Horner([[1.0], []])
