"""The FMUs committed in dist/ are what the sources build now, and builds are
reproducible (same sources, same bytes)."""
from __future__ import annotations

import hashlib
import zipfile
from pathlib import Path

import pytest

from harness.build import (DIST, LOADER_SOURCE, PYTHONFMU_BINARY, FmuSpec, compile_loader,
                           default_specs, fmu_members, plant_spec, write_fmu)

SPECS = default_specs()


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:12]


@pytest.mark.parametrize("spec", SPECS, ids=[s.filename() for s in SPECS])
def test_committed_fmu_is_not_stale(spec: FmuSpec) -> None:
    path = DIST / spec.filename()
    assert path.exists(), f"{path} is missing: run `flexdrive build`"
    fresh = fmu_members(spec)
    with zipfile.ZipFile(path) as zf:
        committed = {i.filename: zf.read(i) for i in zf.infolist() if not i.is_dir()}
    problems = [f"only in dist/: {n}" for n in sorted(set(committed) - set(fresh))]
    problems += [f"missing from dist/: {n}" for n in sorted(set(fresh) - set(committed))]
    problems += [f"differs: {n} (dist {_digest(committed[n])}, fresh {_digest(fresh[n])})"
                 for n in sorted(set(fresh) & set(committed)) if committed[n] != fresh[n]]
    assert not problems, (f"{path.name} is stale, run `flexdrive build` and commit dist/:\n  "
                          + "\n  ".join(problems))


def test_plant_is_in_the_committed_set() -> None:
    assert any(s.name == "FlexibleDrive" and not s.newargs for s in SPECS)


def test_two_builds_give_identical_bytes(tmp_path: Path) -> None:
    spec = plant_spec()
    a, b = tmp_path / "a" / spec.filename(), tmp_path / "b" / spec.filename()
    write_fmu(fmu_members(spec), a)
    write_fmu(fmu_members(spec), b)
    assert a.read_bytes() == b.read_bytes()
    with zipfile.ZipFile(a) as zf:
        names = zf.namelist()
    assert names == sorted(names)
    assert any(n.startswith("binaries/linux64/") for n in names), "no Linux binary in the FMU"


@pytest.fixture(scope="module")
def loader() -> bytes:
    return compile_loader()


@pytest.mark.parametrize("spec", SPECS, ids=[s.filename() for s in SPECS])
def test_linux_binary_is_the_loader_from_the_tree(spec: FmuSpec, loader: bytes) -> None:
    """binaries/linux64/<id>.so is loader/fmu_loader.c as the build compiles it now, and
    PythonFMU's binary beside it is the installed pythonfmu's, unchanged."""
    import pythonfmu

    with zipfile.ZipFile(DIST / spec.filename()) as zf:
        binary = zf.read(f"binaries/linux64/{spec.name}.so")
        pythonfmu_binary = zf.read(f"binaries/linux64/{PYTHONFMU_BINARY}")
    assert binary == loader, (f"dist/{spec.filename()}'s Linux binary is not {LOADER_SOURCE} "
                              "compiled now: run `flexdrive build`")
    installed = Path(pythonfmu.__file__).parent / "resources" / "binaries" / "linux64" / PYTHONFMU_BINARY
    assert pythonfmu_binary == installed.read_bytes()


def test_a_changed_loader_source_gives_another_binary(tmp_path: Path, loader: bytes) -> None:
    """The comparison above can fail: one changed message in the source changes the bytes,
    and compiling the same source twice does not."""
    changed = tmp_path / LOADER_SOURCE.name
    text = LOADER_SOURCE.read_text()
    assert "no usable Python interpreter" in text
    changed.write_text(text.replace("no usable Python interpreter", "no usable Python"))
    assert compile_loader(changed) != loader
    assert compile_loader() == loader


def test_loader_checks_what_the_code_imports(tmp_path: Path) -> None:
    """resources/flexdrive_python.txt lists the third-party modules the staged sources
    import, wherever (in functions too), but not the standard library, the FMU's own
    packages, relative imports or imports for type checkers only."""
    from harness.build import imported_modules

    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text(
        "from typing import TYPE_CHECKING\nimport numpy as np\nif TYPE_CHECKING:\n"
        "    import matplotlib\nfrom . import b\nfrom pkg import c\n"
        "def f():\n    from scipy.linalg import expm\n")
    (tmp_path / "Model.py").write_text("import pkg.a, json\nimport Model\n")
    assert imported_modules(tmp_path) == ["numpy", "scipy.linalg"]
    for spec in SPECS:
        with zipfile.ZipFile(DIST / spec.filename()) as zf:
            text = zf.read("resources/flexdrive_python.txt").decode()
        modules = next(ln for ln in text.splitlines() if ln.startswith("modules ")).split()[1:]
        assert "numpy" in modules, (spec.name, modules)
        # the plant's per-step path and discretisation need no scipy; the controller's fits do
        assert any(m.startswith("scipy") for m in modules) == (spec.name == "SensorlessPID"), \
            (spec.name, modules)
