"""A clean checkout stays clean (issue 24, item 5).

- the committed dist/ names no path of the machine that built it (the FMUs' loaders take
  $FLEXDRIVE_PYTHON or python3 on PATH), so its bytes are the same wherever it is built;
- ``flexdrive demo`` in a fresh copy of the repository builds into its output folder,
  leaves ``git status`` empty, and what it built is dist/, bit for bit.
"""
from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DIST = ROOT / "dist"
COMMITTED = sorted(p for p in DIST.iterdir() if p.suffix in (".fmu", ".ssp"))


def _members(data: bytes, where: str) -> dict[str, bytes]:
    """Every file in a zip, the zips inside it (an SSP's or a container's FMUs) opened too."""
    out = {}
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        for name in zf.namelist():
            body = zf.read(name)
            out[f"{where}!{name}"] = body
            if name.endswith(".fmu"):
                out.update(_members(body, f"{where}!{name}"))
    return out


def machine_paths() -> list[bytes]:
    """Paths that name this machine's setup: the interpreter, its prefixes, the checkout,
    the home folder."""
    paths = {sys.executable, os.path.realpath(sys.executable), sys.prefix, sys.base_prefix,
             str(ROOT), os.path.expanduser("~")}
    return sorted(p.encode() for p in paths if len(p) > 1)


@pytest.mark.parametrize("path", COMMITTED, ids=[p.name for p in COMMITTED])
def test_committed_dist_names_no_machine_path(path: Path) -> None:
    members = _members(path.read_bytes(), path.name)
    pythons = [n for n in members if n.endswith("resources/flexdrive_python.txt")]
    assert pythons or path.suffix == ".ssp" or "ClosedLoop" in path.name, "no loader resources file"
    for name in pythons:
        text = members[name].decode()
        assert "modules numpy" in text, name
        assert not any(ln.startswith("python ") for ln in text.splitlines()), (name, text)
    found = [(n, p.decode()) for n, body in members.items() for p in machine_paths() if p in body]
    assert not found, found


def test_a_build_asked_to_records_its_python(tmp_path: Path) -> None:
    """``record_python`` (``flexdrive build --record-python``): the one difference is the
    python line, this interpreter."""
    from harness.build import PYTHON_FILE, fmu_members, plant_spec

    plain, recorded = fmu_members(plant_spec()), fmu_members(plant_spec(), record_python=True)
    lines = recorded[f"resources/{PYTHON_FILE}"].decode().splitlines()
    assert f"python {sys.executable}" in lines
    assert not any(ln.startswith("python ") for ln in plain[f"resources/{PYTHON_FILE}"].decode().splitlines())
    differ = sorted(n for n in plain if plain[n] != recorded[n])
    assert differ == ["modelDescription.xml", f"resources/{PYTHON_FILE}"]  # and the GUID with it


def _fresh_copy(dest: Path) -> Path:
    """The repository's files as they are (tracked, and new ones not ignored) committed in
    a new git repository at ``dest``: what a clone of this tree gives."""
    names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                           cwd=ROOT, capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, names):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    for cmd in (["init", "-q"], ["add", "-A"], ["commit", "-q", "-m", "fresh"]):
        subprocess.run(git + cmd, cwd=dest, check=True, capture_output=True)
    return dest


def test_demo_leaves_a_fresh_checkout_clean(tmp_path: Path) -> None:
    """``flexdrive demo`` (0.5 s of its scenario) in a fresh copy run from its root, as
    ``python -m harness.cli`` (the copy's packages first): git status stays empty, the
    FMUs it built went to runs/fmus/ and equal dist/'s bytes."""
    clone = _fresh_copy(tmp_path / "clone")
    status = ["git", "status", "--porcelain", "--untracked-files=all"]
    assert subprocess.run(status, cwd=clone, capture_output=True, text=True).stdout == ""
    before = {p.name: p.stat().st_mtime_ns for p in (clone / "dist").iterdir()}
    proc = subprocess.run([sys.executable, "-m", "harness.cli", "demo", "--no-plots",
                           "--set", "duration=0.5"], cwd=clone, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "PYTHONPATH": str(clone)})
    # 0.5 s ends before control: exit 3 (never reached phase 4) or 1; 2 would be an error
    assert proc.returncode in (0, 1, 3), proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "built runs/fmus/FlexibleDrive.fmu" in proc.stdout.splitlines(), proc.stdout[-2000:]
    left = subprocess.run(status, cwd=clone, capture_output=True, text=True).stdout
    assert left == "", f"demo changed the checkout:\n{left}"
    assert {p.name: p.stat().st_mtime_ns for p in (clone / "dist").iterdir()} == before
    for committed in COMMITTED:
        built = clone / "runs" / "fmus" / committed.name
        assert built.read_bytes() == committed.read_bytes(), f"{committed.name} built otherwise"
