"""The FMUs committed in dist/ are what the sources build now, and builds are
reproducible (same sources, same bytes)."""
from __future__ import annotations

import hashlib
import zipfile
from pathlib import Path

import pytest

from harness.build import DIST, FmuSpec, default_specs, fmu_members, plant_spec, write_fmu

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
