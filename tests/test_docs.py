"""The user documentation: README.md, CHANGELOG.md and docs/*.md.

- docs/reference.md is what ``python3.11 -m harness.fmu_docs`` makes of dist/'s FMUs now;
- every relative link resolves to a file inside the repository;
- README.md stays short and keeps the quick start CI runs;
- the README's own-drive commands (``flexdrive identify --write``, ``flexdrive run --params``) and its C host's
  value references are right;
- nothing in the repository points to the folder outside it that held the contract and
  the notes (docs/interface.md and docs/design.md hold them now), but for the files listed
  in ``OUTSIDE_REFERENCES_LEFT``, whose owners are to change them.
"""
from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from harness import fmu_docs

ROOT = Path(__file__).resolve().parent.parent
DIST = ROOT / "dist"
README = ROOT / "README.md"
README_MAX_LINES = 160
QUICK_START = (
    "python3.11 -m pip install -e . && flexdrive demo",
    'python3.11 -m pip install -e ".[test]" && python3.11 -m pytest -q',
)
#: what the pages link to must be inside the repository, and these are the pages
PAGES = sorted([README, ROOT / "CHANGELOG.md", *(ROOT / "docs").glob("*.md")])
#: the folder beside the repository that users who clone it do not have (spelt in two
#: parts, so that this file does not refer to it itself)
OUTSIDE = "../" + "shared/"
#: files that still refer to it, with why they are left: each owner is to point it at
#: docs/interface.md or docs/design.md; remove the entry then (the test says so)
OUTSIDE_REFERENCES_LEFT: dict[str, str] = {}

_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_FENCE = re.compile(r"^```.*?^```", re.S | re.M)
_CODE = re.compile(r"`[^`\n]*`")


def _links(text: str) -> list[str]:
    """The targets of the Markdown links and images in ``text``, outside code."""
    return _LINK.findall(_CODE.sub("", _FENCE.sub("", text)))


def _section(text: str, heading: str) -> str:
    return text.split(heading, 1)[1].split("\n## ", 1)[0]


def _repository_files() -> list[Path]:
    """The repository's files (tracked and new, not ignored), .git excluded."""
    proc = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                          cwd=ROOT, capture_output=True)
    if proc.returncode == 0:
        names = sorted({n for n in proc.stdout.decode().split("\0") if n})
        return [ROOT / n for n in names if (ROOT / n).is_file()]
    return sorted(p for p in ROOT.rglob("*") if p.is_file() and ".git" not in p.relative_to(ROOT).parts)


# ---------------------------------------------------------------- docs/reference.md
def test_reference_is_fresh(tmp_path: Path) -> None:
    fresh = fmu_docs.write_reference(DIST, tmp_path / "reference.md").read_text(encoding="utf-8")
    committed = (ROOT / "docs" / "reference.md").read_text(encoding="utf-8")
    assert committed == fresh, ("docs/reference.md is stale: run `python3.11 -m harness.fmu_docs` "
                                "and commit it")


def test_reference_lists_every_variable_of_both_fmus() -> None:
    text = (ROOT / "docs" / "reference.md").read_text(encoding="utf-8")
    for name in fmu_docs.REFERENCE_FMUS:
        section = _section(text, f"## {name.removesuffix('.fmu')} ")
        for v in fmu_docs.variables(fmu_docs.model_description(DIST / name)):
            assert f"| `{v.name}` | {v.value_reference} | " in section, (name, v.name)


def test_fmu_docs_check_mode(tmp_path: Path) -> None:
    out = tmp_path / "reference.md"
    assert fmu_docs.main(["--out", str(out), "--check"]) == 1  # missing: stale
    assert fmu_docs.main(["--out", str(out)]) == 0
    assert fmu_docs.main(["--out", str(out), "--check"]) == 0


# ---------------------------------------------------------------- links
@pytest.mark.parametrize("page", PAGES, ids=[p.relative_to(ROOT).as_posix() for p in PAGES])
def test_relative_links_resolve_inside_the_repository(page: Path) -> None:
    bad = []
    for target in _links(page.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
            continue  # a URL (https:, mailto:) or an anchor on the same page
        path = (page.parent / target.split("#", 1)[0]).resolve()
        if not path.is_relative_to(ROOT):
            bad.append(f"{target}: outside the repository")
        elif not path.exists():
            bad.append(f"{target}: no such file")
    assert not bad, f"{page.relative_to(ROOT)}: " + "; ".join(bad)


def test_the_link_parser_sees_links_and_skips_code() -> None:
    text = "a [x](docs/a.md) ![i](b.png \"t\") `[no](c.md)`\n```\n[no](d.md)\n```\n[y](<e.md>)"
    assert _links(text) == ["docs/a.md", "b.png", "e.md"]
    assert _links("[x](docs/a.md#sec) [u](https://x.org)") == ["docs/a.md#sec", "https://x.org"]


def test_nothing_refers_outside_the_repository() -> None:
    found = set()
    for path in _repository_files():
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("dist/"):
            continue  # built from the sources checked here
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue  # binary
        if OUTSIDE in data.decode("utf-8", errors="replace"):
            found.add(rel)
    new = sorted(found - set(OUTSIDE_REFERENCES_LEFT))
    assert not new, (f"these files refer to {OUTSIDE}, which users do not have; point them at "
                     f"docs/interface.md or docs/design.md: {new}")
    fixed = sorted(set(OUTSIDE_REFERENCES_LEFT) - found)
    assert not fixed, f"no longer refer to {OUTSIDE}: remove from OUTSIDE_REFERENCES_LEFT: {fixed}"


# ---------------------------------------------------------------- README.md
def test_readme_is_short_and_keeps_the_quick_start() -> None:
    text = README.read_text(encoding="utf-8")
    lines = text.count("\n") + (not text.endswith("\n"))
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines (at most {README_MAX_LINES})"
    quick = _section(text, "## Quick start")
    for cmd in QUICK_START:
        assert f"\n{cmd}\n" in quick, cmd
    for name in ("J_m_nom", "k_t_nom", "i_max", "encoder_cpr", "sample_time"):
        assert f"`{name}`" in _section(text, "## Your own drive"), name


def _own_drive_commands() -> dict[str, list[str]]:
    block = re.search(r"```sh\n(.*?)```", _section(README.read_text(encoding="utf-8"),
                                                   "## Your own drive"), re.S)
    assert block, "no command block in the README's own-drive section"
    cmds = {}
    for line in block.group(1).splitlines():
        words = shlex.split(line)
        if words[:1] == ["flexdrive"]:
            cmds[words[1]] = words[1:]
    return cmds


def _flexdrive(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "harness.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def _in_tmp(args: list[str], option: str, tmp_path: Path) -> list[str]:
    """``args`` with the file after ``option`` moved into ``tmp_path`` (same name)."""
    i = args.index(option) + 1
    return [*args[:i], str(tmp_path / Path(args[i]).name), *args[i + 1:]]


def test_readme_identify_then_run_commands_run(tmp_path: Path) -> None:
    """The README's one-step commissioning as written (its files into tmp_path):
    ``identify --write`` prints the identification and writes the start values, the
    mode-2 ``run --params`` reads them and load 3 reaches 90 deg."""
    cmds = _own_drive_commands()
    identify = _in_tmp(cmds["identify"], "--write", tmp_path)
    proc = _flexdrive([*identify, "--out", str(tmp_path), "--no-progress"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "k_hat  = " in proc.stdout and "current loop = " in proc.stdout
    assert "--set controller.mode=2" in proc.stdout
    run = _in_tmp(cmds["run"], "--params", tmp_path)
    assert Path(run[run.index("--params") + 1]).is_file()  # what identify wrote
    proc = _flexdrive([*run, "--out", str(tmp_path), "--no-progress"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    trace = tmp_path / f"{run[1]}.csv"
    lines = [ln for ln in trace.read_text().splitlines() if ln and not ln.startswith("#")]
    head = [h.strip('"') for h in lines[0].split(",")]
    last = dict(zip(head, (float(x) for x in lines[-1].split(","))))
    assert abs(last["plant.theta[3]"] - 1.5707963267948966) < 0.05 * 3.14159 / 180
    assert last["controller.phase"] == 4


def test_readme_c_host_value_references() -> None:
    """The C host's links are the contract's coupling and its outputs what the README says."""
    text = _section(README.read_text(encoding="utf-8"), "## Using the FMUs in other hosts")
    names = {}
    for letter, fmu in (("a", "FlexibleDrive.fmu"), ("b", "SensorlessPID.fmu")):
        vs = fmu_docs.variables(fmu_docs.model_description(DIST / fmu))
        names[letter] = {v.value_reference: v.name for v in vs}
    links = {(names[a][va], names[b][vb], a + b)
             for a, va, b, vb in re.findall(r"link:([ab]):(\d+):([ab]):(\d+)", text)}
    assert links == {("i_a", "i_a", "ab"), ("omega_m", "omega_m", "ab"), ("i_ref", "i_ref", "ba")}
    outs = [(names[f][vr], t) for f, t, vr in re.findall(r"out:([ab]):([ri]):(\d+)", text)]
    assert outs == [("theta[3]", "r"), ("i_ref", "r"), ("phase", "i")]
