"""The SSP 1.0 file of the closed loop (``dist/ClosedLoop.ssp``): the two FMUs coupled as
INTERFACE.md says, with the OSP fixed-step annotation libcosim needs (an SSP without a
step size crashed it) and the units of the connectors."""
from __future__ import annotations

import io
import zipfile
from pathlib import Path
from xml.dom import minidom
from xml.etree import ElementTree as ET

from flexdrive_common.fmu_facade import UNIT_DEFINITIONS

_SSD = "http://ssp-standard.org/SSP1/SystemStructureDescription"
_SSC = "http://ssp-standard.org/SSP1/SystemStructureCommon"
_OSP = "http://opensimulationplatform.com/SSP/OSPAnnotations"

#: The contract's coupling (INTERFACE.md): (from FMU, variable, to FMU, variable).
COUPLING = (("FlexibleDrive", "i_a", "SensorlessPID", "i_a"),
            ("FlexibleDrive", "omega_m", "SensorlessPID", "omega_m"),
            ("SensorlessPID", "i_ref", "FlexibleDrive", "i_ref"))


#: Where ``ClosedLoop.ssp`` keeps a parameter set bound to a component (``<name>.ssv``).
PARAMETER_DIR = "resources"


def ssd_text(fmus: dict[str, bytes], step_size: float = 1e-3, stop_time: float = 60.0,
             bindings: dict[str, str] | None = None) -> bytes:
    """``SystemStructure.ssd`` of the closed loop for FMUs given as ``{name: bytes}``.

    Connectors are the FMUs' inputs, outputs and parameters with their units; the
    step size is stated twice, as an OSP ``FixedStepAlgorithm`` annotation (libcosim
    crashes without one, NOTES.md) and in the components' FMU DefaultExperiment.
    ``bindings`` (``{component: source}``): a ParameterBinding of that component to the
    ``.ssv`` file ``source`` in the SSP (names in it are the component's own).
    """
    ET.register_namespace("ssd", _SSD)
    ET.register_namespace("ssc", _SSC)
    ET.register_namespace("osp", _OSP)
    q = lambda ns, tag: f"{{{ns}}}{tag}"  # noqa: E731 - a qualified-name shorthand
    root = ET.Element(q(_SSD, "SystemStructureDescription"), {"version": "1.0", "name": "ClosedLoop"})
    system = ET.SubElement(root, q(_SSD, "System"), {
        "name": "ClosedLoop",
        "description": "Sensorless PID controller on the flexible drive (INTERFACE.md coupling)"})
    elements = ET.SubElement(system, q(_SSD, "Elements"))
    units: set[str] = set()
    for name in sorted(fmus):
        md = ET.fromstring(_member(fmus[name], "modelDescription.xml"))
        comp = ET.SubElement(elements, q(_SSD, "Component"), {
            "name": name, "source": f"resources/{name}.fmu",
            "type": "application/x-fmu-sharedlibrary"})
        conns = ET.SubElement(comp, q(_SSD, "Connectors"))
        for sv in md.iter("ScalarVariable"):
            kind = sv.get("causality")
            if kind not in ("input", "output", "parameter"):
                continue
            conn = ET.SubElement(conns, q(_SSD, "Connector"), {"name": sv.get("name"), "kind": kind})
            typ = next(iter(sv))
            attrib = {"unit": typ.get("unit")} if typ.get("unit") else {}
            units.update(attrib.values())
            ET.SubElement(conn, q(_SSC, typ.tag), attrib)
        if name in (bindings or {}):
            ET.SubElement(ET.SubElement(comp, q(_SSD, "ParameterBindings")),
                          q(_SSD, "ParameterBinding"),
                          {"type": "application/x-ssp-parameter-set", "source": bindings[name]})
    connections = ET.SubElement(system, q(_SSD, "Connections"))
    for a, va, b, vb in COUPLING:
        ET.SubElement(connections, q(_SSD, "Connection"), {
            "startElement": a, "startConnector": va, "endElement": b, "endConnector": vb})
    unit_defs = ET.SubElement(root, q(_SSD, "Units"))
    for name in sorted(units):
        unit = ET.SubElement(unit_defs, q(_SSC, "Unit"), {"name": name})
        ET.SubElement(unit, q(_SSC, "BaseUnit"), {k: str(v) for k, v in UNIT_DEFINITIONS[name].items()})
    exp = ET.SubElement(root, q(_SSD, "DefaultExperiment"), {"startTime": "0.0", "stopTime": repr(stop_time)})
    ann = ET.SubElement(ET.SubElement(exp, q(_SSD, "Annotations")), q(_SSC, "Annotation"),
                        {"type": "com.opensimulationplatform"})
    # One worker thread: PythonFMU FMUs run in the host's interpreter, and stepping two
    # of them at once from libcosim's thread pool corrupted the heap now and then.
    ET.SubElement(ET.SubElement(ann, q(_OSP, "Algorithm")), q(_OSP, "FixedStepAlgorithm"),
                  {"baseStepSize": repr(step_size), "numWorkerThreads": "1"})
    text = minidom.parseString(ET.tostring(root, encoding="utf-8")).toprettyxml(indent="  ", encoding="UTF-8")
    return b"\n".join(line for line in text.splitlines() if line.strip()) + b"\n"


def _member(fmu: bytes, name: str) -> bytes:
    with zipfile.ZipFile(io.BytesIO(fmu)) as zf:
        return zf.read(name)


def ssp_members(plant_fmu: Path, controller_fmu: Path,
                controller_params: bytes | None = None) -> dict[str, bytes]:
    """The members of ``ClosedLoop.ssp`` made from two built FMUs; with
    ``controller_params`` (an SSP 1.0 ``.ssv`` file's bytes) also
    ``resources/SensorlessPID.ssv``, bound to the controller by the SSD."""
    fmus = {"FlexibleDrive": Path(plant_fmu).read_bytes(),
            "SensorlessPID": Path(controller_fmu).read_bytes()}
    members = {f"resources/{name}.fmu": data for name, data in fmus.items()}
    bindings = {}
    if controller_params is not None:
        source = f"{PARAMETER_DIR}/SensorlessPID.ssv"
        members[source] = controller_params
        bindings["SensorlessPID"] = source
    members["SystemStructure.ssd"] = ssd_text(fmus, bindings=bindings)
    return members
