"""Commissioning in one step: the start values a mode-2 run needs, in a file.

``flexdrive identify --write FILE.ssv`` writes what mode 1 identified as the controller's
mode-2 start values twice: ``FILE.ssv``, an SSP 1.0 parameter-value file
(``ssv:ParameterSet``, the format SSP importers bind to a component), and beside it
``FILE.toml``, a ``[controller]`` table of the same values. ``flexdrive run SCENARIO
--params FILE`` (either file) applies them as if each were ``--set controller.NAME=VALUE``
(an explicit ``--set`` wins); ``flexdrive build --ssp-params FILE`` binds them to the
controller in ``ClosedLoop.ssp`` (:mod:`harness.ssp_file`).

Every Real is written with ``repr()``, so it reads back bit for bit. Reading checks the
file: a missing file, a name that is not a parameter of the controller FMU, a value that
is not a finite number or not of the parameter's type raise :class:`HarnessError` naming
the file, the name and the value.
"""
from __future__ import annotations

import json
import logging
import math
import re
import tomllib
from pathlib import Path
from typing import Any, Mapping
from xml.dom import minidom
from xml.etree import ElementTree as ET

from flexdrive_common.fmu_facade import UNIT_DEFINITIONS
from harness.errors import HarnessError

log = logging.getLogger(__name__)

SSV = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
SSC = "http://ssp-standard.org/SSP1/SystemStructureCommon"
#: The SSV format version written and read (SSP 1.0).
SSV_VERSION = "1.0"

#: mode-2 start value <- the controller output of mode 1 it is taken from, and whether
#: the value is clipped at 0 (as the controller itself clips B_hat and the friction)
FROM_IDENTIFIED: dict[str, tuple[str, bool]] = {
    "k_hat_start": ("k_hat", False),
    "B_hat_start": ("B_hat", True),
    "k_t_nom": ("k_t_hat", False),
    "tau_coulomb_start": ("tau_coulomb_hat", True),
    "b_visc_start": ("b_visc_hat", True),
    "current_bandwidth_start": ("current_bandwidth_hat", False),
    "tau_load_start": ("tau_load_hat", False),
}


def mode2_start_values(identified: Mapping[str, float]) -> dict[str, float | int]:
    """``mode`` = 2 and every start value of :data:`FROM_IDENTIFIED` from the
    controller's final outputs of a mode-1 run (``identified``: by output name)."""
    out: dict[str, float | int] = {"mode": 2}
    for name, (source, clip) in FROM_IDENTIFIED.items():
        value = float(identified[source])
        out[name] = max(value, 0.0) if clip else value
    return out


def _check_finite(values: Mapping[str, Any], where: str) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise HarnessError(f"{where}: {name} = {value!r}: not a number")
        if not math.isfinite(value):
            raise HarnessError(f"{where}: {name} = {value!r}: not a finite number")


def ssv_text(values: Mapping[str, float | int], name: str, units: Mapping[str, str] = {},
             description: str = "") -> bytes:
    """An SSP 1.0 ``ssv:ParameterSet`` of ``values`` (float: ``ssv:Real`` written with
    repr(); int: ``ssv:Integer``), each Real with its unit from ``units`` (by name) and
    the file's ``ssv:Units`` defining them (SI base-unit exponents)."""
    _check_finite(values, f"parameter set {name!r}")
    ET.register_namespace("ssv", SSV)
    ET.register_namespace("ssc", SSC)
    attrib = {"version": SSV_VERSION, "name": name}
    if description:
        attrib["description"] = description
    root = ET.Element(f"{{{SSV}}}ParameterSet", attrib)
    params = ET.SubElement(root, f"{{{SSV}}}Parameters")
    used: set[str] = set()
    for pname, value in values.items():
        p = ET.SubElement(params, f"{{{SSV}}}Parameter", {"name": pname})
        if isinstance(value, int):
            ET.SubElement(p, f"{{{SSV}}}Integer", {"value": str(value)})
            continue
        typ = {"value": repr(float(value))}
        if units.get(pname) in UNIT_DEFINITIONS:
            typ["unit"] = units[pname]
            used.add(units[pname])
        ET.SubElement(p, f"{{{SSV}}}Real", typ)
    if used:
        defs = ET.SubElement(root, f"{{{SSV}}}Units")
        for unit in sorted(used):
            u = ET.SubElement(defs, f"{{{SSC}}}Unit", {"name": unit})
            ET.SubElement(u, f"{{{SSC}}}BaseUnit",
                          {k: str(v) for k, v in UNIT_DEFINITIONS[unit].items()})
    text = minidom.parseString(ET.tostring(root, encoding="utf-8")).toprettyxml(
        indent="  ", encoding="UTF-8")
    return b"\n".join(line for line in text.splitlines() if line.strip()) + b"\n"


def _toml_key(name: str) -> str:
    """A TOML key: bare where TOML allows it, else quoted (``"J[3]"``)."""
    return name if re.fullmatch(r"[A-Za-z0-9_-]+", name) else json.dumps(name)


def toml_text(values: Mapping[str, float | int], comment: str = "") -> str:
    """A scenario fragment: ``[controller]`` with ``values`` (Reals by repr())."""
    _check_finite(values, "[controller]")
    head = "".join(f"# {line}\n" for line in comment.splitlines())
    body = "".join(f"{_toml_key(k)} = {v if isinstance(v, int) else repr(float(v))}\n"
                   for k, v in values.items())
    return f"{head}[controller]\n{body}"


def write_start_files(ssv_path: Path, values: Mapping[str, float | int],
                      units: Mapping[str, str] = {}, description: str = "") -> tuple[Path, Path]:
    """Write ``ssv_path`` (must end in ``.ssv``) and the ``.toml`` fragment beside it."""
    ssv_path = Path(ssv_path)
    if ssv_path.suffix != ".ssv":
        raise HarnessError(f"--write {ssv_path}: give a file name ending in .ssv "
                           "(the .toml fragment is written beside it)")
    toml_path = ssv_path.with_suffix(".toml")
    ssv = ssv_text(values, ssv_path.stem, units, description)
    toml = toml_text(values, description)
    ssv_path.parent.mkdir(parents=True, exist_ok=True)
    ssv_path.write_bytes(ssv)
    toml_path.write_text(toml, encoding="utf-8")
    log.info("wrote %s and %s", ssv_path, toml_path)
    return ssv_path, toml_path


# ------------------------------------------------------------------------ reading
def _ssv_values(root: ET.Element, where: str) -> dict[str, float | int | bool]:
    if root.tag != f"{{{SSV}}}ParameterSet":
        raise HarnessError(f"{where}: not an SSP parameter set (root element {root.tag!r}, "
                           f"expected ssv:ParameterSet in namespace {SSV})")
    if root.get("version") != SSV_VERSION:
        raise HarnessError(f"{where}: ssv:ParameterSet version {root.get('version')!r} "
                           f"(this reads SSP {SSV_VERSION})")
    params = root.find(f"{{{SSV}}}Parameters")
    if params is None:
        raise HarnessError(f"{where}: ssv:ParameterSet has no ssv:Parameters")
    out: dict[str, float | int | bool] = {}
    for p in params.findall(f"{{{SSV}}}Parameter"):
        name, typed = p.get("name"), [c for c in p if c.tag != f"{{{SSV}}}Annotations"]
        if not name or len(typed) != 1 or typed[0].get("value") is None:
            raise HarnessError(f"{where}: ssv:Parameter {name!r}: expected a name and one "
                               "typed value (ssv:Real, ssv:Integer or ssv:Boolean)")
        kind, text = typed[0].tag.removeprefix(f"{{{SSV}}}"), typed[0].get("value").strip()
        try:
            if kind == "Real":
                value: float | int | bool = float(text)
            elif kind == "Integer":
                value = int(text)
            elif kind == "Boolean" and text in ("true", "false", "1", "0"):
                value = text in ("true", "1")
            else:
                raise ValueError(kind)
        except ValueError:
            raise HarnessError(f"{where}: {name} = {text!r}: not a valid ssv:{kind} value "
                               "(Real, Integer and Boolean are read)") from None
        if name in out:
            raise HarnessError(f"{where}: {name}: given twice")
        out[name] = value
    return out


def _toml_values(data: Mapping[str, Any], where: str) -> dict[str, Any]:
    extra = sorted(set(data) - {"controller"})
    if extra or not isinstance(data.get("controller"), dict):
        raise HarnessError(f"{where}: a start-value file holds one [controller] table "
                           f"(found: {', '.join(sorted(data)) or 'nothing'})")
    return dict(data["controller"])


def read_start_file(path: str | Path) -> dict[str, Any]:
    """The values of an ``.ssv`` parameter set or a ``.toml`` ``[controller]`` fragment,
    by name; checked for form and finiteness only (see :func:`check_controller`)."""
    p = Path(path)
    where = f"--params {p}"
    if not p.is_file():
        raise HarnessError(f"{where}: no such file")
    if p.suffix not in (".ssv", ".toml"):
        raise HarnessError(f"{where}: give an .ssv or a .toml file (flexdrive identify --write)")
    try:
        if p.suffix == ".ssv":
            values = _ssv_values(ET.fromstring(p.read_bytes()), where)
        else:
            values = _toml_values(tomllib.loads(p.read_text(encoding="utf-8")), where)
    except ET.ParseError as err:
        raise HarnessError(f"{where}: not well-formed XML: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise HarnessError(f"{where}: not valid TOML: {err}") from err
    except OSError as err:
        raise HarnessError(f"{where}: cannot read: {err}") from err
    for name, value in values.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise HarnessError(f"{where}: {name} = {value!r}: not a finite number")
    return values


def check_controller(values: Mapping[str, Any], md: Any, where: str) -> None:
    """Every name a parameter of the controller's model description ``md``, every value
    of its type and range (:func:`harness.scenario_check.check_value`)."""
    from harness.fmu_files import near_names
    from harness.scenario_check import check_value

    params = {v.name: v for v in md.modelVariables if v.causality == "parameter"}
    for name, value in values.items():
        if name not in params:
            raise HarnessError(f"{where}: {name} = {value!r}: not a parameter of the "
                               f"controller FMU {md.modelName!r} "
                               f"({near_names(name, list(params), 'parameter')})")
        check_value("controller", md, name, value, f"{name} = {value!r}", where)


def load_controller_params(path: str | Path, controller_fmu: str | Path) -> dict[str, Any]:
    """:func:`read_start_file`, checked against ``controller_fmu``'s model description."""
    from harness.fmu_files import model_description

    values = read_start_file(path)
    check_controller(values, model_description(controller_fmu), f"--params {path}")
    return values


def units_of(md: Any) -> dict[str, str]:
    """Each variable's unit in a model description (Reals that declare one)."""
    return {v.name: v.unit for v in md.modelVariables if getattr(v, "unit", None)}


def controller_ssv(values: Mapping[str, Any], controller_fmu: str | Path, where: str) -> bytes:
    """``values`` checked against ``controller_fmu`` as the ``.ssv`` a closed loop's SSP
    binds to the controller (its units from the FMU)."""
    from harness.fmu_files import model_description

    md = model_description(controller_fmu)
    check_controller(values, md, where)
    return ssv_text(values, md.modelName, units_of(md),
                    f"start values of {md.modelName} ({where})")
