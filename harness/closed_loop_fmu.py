"""The closed loop as one FMU (``dist/ClosedLoop.fmu``), for tools that import FMUs but
not SSP files: an FMU container of fmu-manipulation-toolbox (its C++ runtime embeds the
plant and the controller and steps them on 1 ms, coupled as docs/interface.md says).

The container exposes, under fixed names:

- every parameter of both FMUs, prefixed by the FMU it belongs to
  (``FlexibleDrive.k``, ``SensorlessPID.mode``, ``SensorlessPID.J[3]`` ...);
- the plant's input ``tau_ext``;
- the outputs a user plots (:data:`PLANT_OUTPUTS`, :data:`CONTROLLER_OUTPUTS`), under
  their own names (``theta[3]``, ``theta_hat[3]``, ``i_ref``, ``phase`` ...).

fmu-manipulation-toolbox writes a fresh GUID, the date, the user's name and file times
into what it builds; :func:`closed_loop_members` replaces them (a GUID derived from the
contents, no date, a fixed author, the zip written by :func:`harness.build.write_fmu`),
adds the units of the embedded FMUs' variables and ``documentation/index.html``, so the
same two FMUs give the same bytes.
"""
from __future__ import annotations

import hashlib
import logging
import shutil
import tempfile
import uuid
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import fmpy

from flexdrive_common.errors import FlexDriveError
from harness import fmu_docs
from harness.ssp_file import COUPLING

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
#: The container's model identifier and file stem.
NAME = "ClosedLoop"
#: Its readme, shipped as the documentation's last part.
README = ROOT / "docs" / "closed_loop_fmu.md"
#: The one communication step both FMUs are run on inside the container.
STEP = 1e-3
#: The plant's outputs the container exposes (array names: every element).
PLANT_OUTPUTS = ("theta",)
#: The controller's outputs the container exposes.
CONTROLLER_OUTPUTS = ("theta_hat", "i_ref", "phase", "fault", "k_hat", "B_hat", "tau_ext_hat")
#: The plant's inputs the container exposes (the others are fed by the coupling).
PLANT_INPUTS = ("tau_ext",)
AUTHOR = "flexdrive-sensorless"
_GUID_NAMESPACE = uuid.UUID("0b0f6f0e-2a43-4d59-9f0c-6a3c1d2e8b71")


class ContainerError(FlexDriveError):
    """fmu-manipulation-toolbox could not build the closed-loop FMU."""


def _base(name: str) -> str:
    """``theta[3]`` -> ``theta``."""
    return name.split("[", 1)[0]


def _plan(fmus: dict[str, Path]) -> tuple[list[tuple[str, str, str]], list[tuple[str, str, str]],
                                          list[tuple[str, str]], dict[str, str]]:
    """What the container exposes: inputs ``(exposed, fmu, variable)`` (parameters and
    ``tau_ext``), outputs ``(fmu, variable, exposed)``, the outputs it drops and the
    unit of every exposed name."""
    wanted_out = {"FlexibleDrive": PLANT_OUTPUTS, "SensorlessPID": CONTROLLER_OUTPUTS}
    linked_out = {(a, va) for a, va, _, _ in COUPLING}
    inputs, outputs, dropped, units = [], [], [], {}
    for fmu in ("FlexibleDrive", "SensorlessPID"):
        md = fmpy.read_model_description(str(fmus[fmu]))
        for v in md.modelVariables:
            exposed = None
            if v.causality == "parameter":
                exposed = f"{fmu}.{v.name}"
                inputs.append((exposed, fmu, v.name))
            elif v.causality == "input" and fmu == "FlexibleDrive" and v.name in PLANT_INPUTS:
                exposed = v.name
                inputs.append((exposed, fmu, v.name))
            elif v.causality == "output" and _base(v.name) in wanted_out[fmu]:
                exposed = v.name
                outputs.append((fmu, v.name, exposed))
            elif v.causality == "output" and (fmu, v.name) not in linked_out:
                dropped.append((fmu, v.name))
            if exposed is not None and v.unit:
                units[exposed] = v.unit
    missing = [f"{fmu}.{n}" for fmu, names in wanted_out.items() for n in names
               if not any(o[0] == fmu and _base(o[1]) == n for o in outputs)]
    if missing:
        raise ContainerError(f"the FMUs have no output {', '.join(missing)} (docs/interface.md)")
    return inputs, outputs, dropped, units


def _container_fmu(fmus: dict[str, Path], work: Path) -> Path:
    """fmu-manipulation-toolbox's container of ``fmus`` built in ``work``, as it writes it."""
    try:
        from fmu_manipulation_toolbox.container import FMUContainer, FMUContainerError
    except ImportError as err:
        raise ContainerError("fmu-manipulation-toolbox is not installed (python3.11 -m pip "
                             "install -e . installs it)") from err
    for fmu, path in fmus.items():  # embedded under the model identifiers, whatever the file
        shutil.copyfile(path, work / f"{fmu}.fmu")
    inputs, outputs, dropped, _ = _plan(fmus)
    # Its one warning here says the loop initialises the plant before the controller's
    # first command: as the harness does (the outputs do not feed inputs through).
    toolbox_log = logging.getLogger("fmu_manipulation_toolbox")
    saved = toolbox_log.level
    toolbox_log.setLevel(max(saved, logging.ERROR))
    try:
        c = FMUContainer(NAME, work, fmi_version=2)
        for fmu in fmus:
            c.get_fmu(f"{fmu}.fmu")
        for a, va, b, vb in COUPLING:
            c.add_link(f"{a}.fmu", va, f"{b}.fmu", vb)
        for exposed, fmu, name in inputs:
            c.add_input(exposed, f"{fmu}.fmu", name)
        for fmu, name, exposed in outputs:
            c.add_output(f"{fmu}.fmu", name, exposed)
        for fmu, name in dropped:
            c.drop_port(f"{fmu}.fmu", name)
        c.make_fmu(f"{NAME}.fmu", STEP)
    except FMUContainerError as err:
        raise ContainerError(f"fmu-manipulation-toolbox: {err.reason}") from err
    finally:
        toolbox_log.setLevel(saved)
    return work / f"{NAME}.fmu"


def _rewrite_description(xml: bytes, units: dict[str, str], guid: str) -> bytes:
    """The container's description with a fixed GUID and author, no date, the embedded
    FMUs' units and output dependencies (none: neither FMU feeds an input through)."""
    from harness.build import _rewrite_description as with_units

    root = ET.fromstring(xml)
    root.set("author", AUTHOR)
    root.attrib.pop("license", None)  # the toolbox's default, not this project's word
    # the outputs are "exact" at the start (0, as the FMUs' own): no initial unknowns
    structure = root.find("ModelStructure")
    for unknowns in structure.findall("InitialUnknowns") if structure is not None else []:
        structure.remove(unknowns)
    root.set("description", "The sensorless PID controller (SensorlessPID) on the flexible "
                            "drive (FlexibleDrive), coupled at 1 ms (docs/interface.md)")
    return with_units(ET.tostring(root, encoding="utf-8"), units, guid)


def closed_loop_members(plant_fmu: Path, controller_fmu: Path) -> dict[str, bytes]:
    """The members of ``ClosedLoop.fmu`` made from two built FMUs (any ``n``)."""
    fmus = {"FlexibleDrive": Path(plant_fmu), "SensorlessPID": Path(controller_fmu)}
    with tempfile.TemporaryDirectory(prefix="flexdrive_container_") as tmp:
        built = _container_fmu(fmus, Path(tmp))
        with zipfile.ZipFile(built) as zf:
            members = {i.filename: zf.read(i) for i in zf.infolist() if not i.is_dir()}
    units = _plan(fmus)[3]
    xml = members.pop("modelDescription.xml")
    draft = _rewrite_description(xml, units, str(uuid.UUID(int=0)))
    members["documentation/index.html"] = fmu_docs.index_html(
        draft, README.read_text(encoding="utf-8"), _modules(members), _min_python(members),
        closed_loop=True)
    digest = hashlib.sha256()
    for name in sorted(members):
        digest.update(name.encode() + b"\0" + members[name])
    members["modelDescription.xml"] = _rewrite_description(
        xml, units, str(uuid.uuid5(_GUID_NAMESPACE, digest.hexdigest())))
    return members


def _python_files(members: dict[str, bytes]) -> list[str]:
    from harness.build import PYTHON_FILE

    return [members[n].decode() for n in sorted(members) if n.endswith(f"/resources/{PYTHON_FILE}")]


def _modules(members: dict[str, bytes]) -> list[str]:
    """The modules the embedded FMUs' loaders check, together."""
    found: set[str] = set()
    for text in _python_files(members):
        found.update(*(ln.split()[1:] for ln in text.splitlines() if ln.startswith("modules ")))
    return sorted(found)


def _min_python(members: dict[str, bytes]) -> str:
    versions = [ln.split()[1] for text in _python_files(members) for ln in text.splitlines()
                if ln.startswith("min_python ")]
    return max(versions, key=lambda v: tuple(int(x) for x in v.split(".")), default="3.11")
