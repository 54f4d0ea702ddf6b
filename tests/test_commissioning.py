"""Commissioning in one step (issue 25, item 4): ``flexdrive identify --write FILE.ssv``
writes the mode-2 start values as an SSP 1.0 parameter set and a ``[controller]`` TOML
fragment; ``flexdrive run SCENARIO --params FILE`` controls with them, no value typed by
hand; ``flexdrive build --ssp-params FILE`` binds them in ``ClosedLoop.ssp``.

The truths the files are checked against are not the writer's: the identify trace's last
row (the controller's own outputs), the SSP 1.0 XML schema fmpy ships, the plant's true
angle of load 3, and the controller's outputs in mode 2 (which show the model it
controls with), read by fmpy's host and by libcosim.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest

from harness import cli
from harness.recording import read_trace
from harness.scenarios import SCENARIO_DIR

ROOT = Path(__file__).resolve().parent.parent
SSV_NS = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
#: a plant of its own, not the rig (stiffer joints, more motor friction)
PLANT = ("--set", "plant.k=0.2", "--set", "plant.tau_coulomb=3e-4")
#: start value -> the mode-1 output it must equal, and whether it is clipped at 0
EXPECTED = {"k_hat_start": ("k_hat", False), "B_hat_start": ("B_hat", True),
            "k_t_nom": ("k_t_hat", False), "tau_coulomb_start": ("tau_coulomb_hat", True),
            "b_visc_start": ("b_visc_hat", True),
            "current_bandwidth_start": ("current_bandwidth_hat", False),
            "tau_load_start": ("tau_load_hat", False)}
#: in mode 2 the controller shows the model it controls with on these outputs
SHOWN = {"k_hat_start": "k_hat", "B_hat_start": "B_design", "k_t_nom": "k_t_hat",
         "tau_coulomb_start": "tau_coulomb_hat", "b_visc_start": "b_visc_hat",
         "current_bandwidth_start": "current_bandwidth_hat", "tau_load_start": "tau_load_hat"}
DEG = math.pi / 180


def flexdrive(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str, str]:
    code = cli.main([*args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def identified(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """``flexdrive identify --write`` on the plant of its own (a child process: the
    module fixture cannot take capsys)."""
    tmp = tmp_path_factory.mktemp("identify")
    ssv = tmp / "drive.ssv"
    proc = subprocess.run([sys.executable, "-m", "harness.cli", "identify", *PLANT, "--out",
                           str(tmp), "--no-progress", "--write", str(ssv)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    last = {k.removeprefix("controller."): v[-1] for k, v in
            read_trace(tmp / "identify.csv").items() if k.startswith("controller.")}
    return {"ssv": ssv, "toml": tmp / "drive.toml", "stdout": proc.stdout, "last": last,
            "tmp": tmp}


def expected_values(last: dict) -> dict:
    out = {"mode": 2}
    for name, (source, clip) in EXPECTED.items():
        out[name] = max(float(last[source]), 0.0) if clip else float(last[source])
    return out


def ssv_values(path: Path) -> dict:
    root = ET.parse(path).getroot()
    out = {}
    for p in root.iter(f"{{{SSV_NS}}}Parameter"):
        (typed,) = list(p)
        kind = typed.tag.split("}")[1]
        out[p.get("name")] = (float if kind == "Real" else int)(typed.get("value"))
    return out


def assert_bitwise(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for name, value in want.items():
        assert type(got[name]) is type(value), name
        if isinstance(value, float):
            assert got[name].hex() == value.hex(), (name, got[name], value)
        else:
            assert got[name] == value, name


# ------------------------------------------------------------------ the files
def test_ssv_validates_and_equals_the_identification(identified: dict) -> None:
    ssv = identified["ssv"]
    root = ET.parse(ssv).getroot()  # well-formed
    assert root.tag == f"{{{SSV_NS}}}ParameterSet" and root.get("version") == "1.0"
    assert root.get("name") == "drive"
    lxml = pytest.importorskip("lxml.etree")
    import fmpy

    schema = lxml.XMLSchema(lxml.parse(
        str(Path(fmpy.__file__).parent / "ssp" / "schema" / "SystemStructureParameterValues.xsd")))
    assert schema.validate(lxml.parse(str(ssv))), schema.error_log
    # every unit used is defined in the file
    units = {u.get("name") for u in root.iter("{http://ssp-standard.org/SSP1/SystemStructureCommon}Unit")}
    used = {r.get("unit") for r in root.iter(f"{{{SSV_NS}}}Real")}
    assert used and used <= units
    # bit for bit the controller's final outputs of mode 1 (the identify trace)
    want = expected_values(identified["last"])
    assert_bitwise(ssv_values(ssv), want)
    assert want["k_hat_start"] > 0.15 and want["k_t_nom"] > 0.03  # a real identification


def test_toml_fragment_and_printed_flags_hold_the_same_values(identified: dict) -> None:
    want = expected_values(identified["last"])
    data = tomllib.loads(identified["toml"].read_text(encoding="utf-8"))
    assert list(data) == ["controller"]
    assert_bitwise(data["controller"], want)
    line = next(ln for ln in identified["stdout"].splitlines() if ln.startswith("mode 2 with"))
    flags = dict(item.split("=", 1) for item in line.split("--set controller.")[1:])
    assert {k: v.strip() for k, v in flags.items()} == {k: repr(v) for k, v in want.items()}


# ------------------------------------------------------ identify -> run --params
def _scenario_recording_the_model(tmp: Path) -> Path:
    """setpoint_load3 as packaged, also recording the outputs that show the model."""
    text = (SCENARIO_DIR / "setpoint_load3.toml").read_text(encoding="utf-8")
    extra = ", ".join(f'"controller.{o}"' for o in SHOWN.values() if o not in ("k_hat",))
    text = text.replace('"controller.tau_ext_hat"]', f'"controller.tau_ext_hat", {extra}]')
    assert extra in text
    path = tmp / "scn" / "setpoint_load3.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("kind", ["ssv", "toml"])
def test_run_params_controls_with_the_written_values(identified: dict, kind: str,
                                                     capsys: pytest.CaptureFixture,
                                                     tmp_path: Path) -> None:
    """mode 1 -> identify --write -> run --params on the same plant: control (phase 4)
    from the start with exactly the written model, load 3 within 0.05 deg of 90 deg and
    still to 0.05 deg p-p over the last second, on the plant's true angle."""
    scn = _scenario_recording_the_model(tmp_path)
    code, out, err = flexdrive(capsys, "run", str(scn), *PLANT, "--params",
                               str(identified[kind]), "--out", str(tmp_path), "--no-progress")
    assert code == 0, err
    tr = read_trace(tmp_path / "setpoint_load3.csv")
    assert np.all(tr["controller.phase"] == 4)
    want = expected_values(identified["last"])
    for start, output in SHOWN.items():
        assert np.all(tr[f"controller.{output}"] == want[start]), start
    t, th3 = tr["time"], tr["plant.theta[3]"]
    assert abs(th3[-1] - math.pi / 2) < 0.05 * DEG, th3[-1] / DEG
    last = th3[t >= t[-1] - 1.0]
    assert np.ptp(last) < 0.05 * DEG, np.ptp(last) / DEG
    assert np.max(np.abs(th3)) > 80 * DEG  # it moved: not a trivially still load


def test_an_explicit_set_wins_over_params(identified: dict, capsys: pytest.CaptureFixture,
                                          tmp_path: Path) -> None:
    code, _, err = flexdrive(capsys, "run", "setpoint_load3", *PLANT, "--params",
                             str(identified["ssv"]), "--set", "controller.k_hat_start=0.19",
                             "--set", "duration=0.2", "--out", str(tmp_path), "--no-progress")
    assert code == 0, err
    tr = read_trace(tmp_path / "setpoint_load3.csv")
    assert np.all(tr["controller.k_hat"] == 0.19) and np.all(tr["controller.phase"] == 4)


# --------------------------------------------------------------------- errors
def _bad_files(tmp: Path, good: Path) -> list[tuple[Path, tuple[str, ...]]]:
    text = good.read_text(encoding="utf-8")
    k = repr(ssv_values(good)["k_hat_start"])
    cases = [(tmp / "missing.ssv", ("missing.ssv", "no such file"))]
    for name, body, words in (
            ("nan.ssv", text.replace(f'value="{k}"', 'value="NaN"'), ("k_hat_start", "nan", "finite")),
            ("inf.toml", "[controller]\nk_hat_start = inf\n", ("k_hat_start", "inf", "finite")),
            ("typo.toml", "[controller]\nk_hat_strat = 0.2\n", ("k_hat_strat", "0.2", "not a parameter")),
            ("output.ssv", text.replace('name="k_t_nom"', 'name="k_t_hat"'), ("k_t_hat", "not a parameter")),
            ("broken.ssv", text[:200], ("broken.ssv", "XML"))):
        (tmp / name).write_text(body, encoding="utf-8")
        cases.append((tmp / name, (name, *words)))
    return cases


def test_bad_params_files_are_refused_naming_file_name_and_value(
        identified: dict, capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    for path, words in _bad_files(tmp_path, identified["ssv"]):
        code, out, err = flexdrive(capsys, "run", "setpoint_load3", "--params", str(path),
                                   "--out", str(tmp_path), "--no-progress")
        assert code == 2, (path, err)
        assert err.startswith("flexdrive run: --params ") and str(path) in err, err
        for w in words:
            assert w in err, (w, err)
    assert not (tmp_path / "setpoint_load3.csv").exists()  # nothing ran


def test_identify_write_needs_an_ssv_name(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    code, _, err = flexdrive(capsys, "identify", "--write", str(tmp_path / "drive.xml"),
                             "--out", str(tmp_path), "--no-progress")
    assert code == 2 and "drive.xml" in err and ".ssv" in err
    assert not (tmp_path / "identify.csv").exists()  # refused before the experiments


# ------------------------------------------------------ ClosedLoop.ssp's binding
_LIBCOSIM_CHILD = """
import json, sys
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver
log_output_level(CosimLogLevel.ERROR)
ex = CosimExecution.from_ssp_file(sys.argv[1])
c = {s.name.decode(): s.index for s in ex.slave_infos()}["SensorlessPID"]
refs = {v.name.decode(): v.reference for v in ex.slave_variables(c)}
obs = CosimObserver.create_last_value()
ex.add_observer(obs)
assert ex.step(5)
names = json.loads(sys.argv[2])
out = {n: obs.last_real_values(c, [refs[n]])[0] for n in names}
out["phase"] = obs.last_integer_values(c, [refs["phase"]])[0]
print(json.dumps(out))
"""


@pytest.mark.slow
def test_build_binds_the_params_in_the_ssp_and_libcosim_applies_them(
        identified: dict, capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    """``build --ssp-params`` (into tmp_path, dist/ untouched): the SSD validates against
    SSP 1.0 and binds resources/SensorlessPID.ssv to the controller; libcosim, which
    applies SSD parameter bindings, runs mode 2 with exactly those values."""
    code, out, err = flexdrive(capsys, "build", "--dest", str(tmp_path), "--ssp-params",
                               str(identified["toml"]))
    assert code == 0, err
    ssp = tmp_path / "ClosedLoop.ssp"
    with zipfile.ZipFile(ssp) as zf:
        ssd, ssv = zf.read("SystemStructure.ssd"), zf.read("resources/SensorlessPID.ssv")
    (tmp_path / "bound.ssv").write_bytes(ssv)
    want = expected_values(identified["last"])
    assert_bitwise(ssv_values(tmp_path / "bound.ssv"), want)
    root = ET.fromstring(ssd)
    (binding,) = root.iter(f"{{{SSD_NS}}}ParameterBinding")
    comp = next(c for c in root.iter(f"{{{SSD_NS}}}Component")
                if binding in list(c.iter(f"{{{SSD_NS}}}ParameterBinding")))
    assert comp.get("name") == "SensorlessPID"
    assert binding.get("source") == "resources/SensorlessPID.ssv"
    lxml = pytest.importorskip("lxml.etree")
    import fmpy

    schema = lxml.XMLSchema(lxml.parse(
        str(Path(fmpy.__file__).parent / "ssp" / "schema" / "SystemStructureDescription.xsd")))
    assert schema.validate(lxml.fromstring(ssd)), schema.error_log

    pytest.importorskip("libcosimpy", reason="pip install libcosimpy (test extra)")
    outputs = {s: o for s, o in SHOWN.items()}
    proc = subprocess.run([sys.executable, "-c", _LIBCOSIM_CHILD, str(ssp),
                           json.dumps(list(outputs.values()))],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["phase"] == 4  # mode 2 (the FMU's default, mode 0, starts in phase 1)
    for start, output in outputs.items():
        assert float(got[output]).hex() == want[start].hex(), start
