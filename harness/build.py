"""Build the project's FMUs reproducibly into ``dist/``.

PythonFMU does the packaging (``FmuBuilder.build_FMU``); this module stages exactly the
sources each FMU needs, then rewrites what PythonFMU leaves out or makes
non-reproducible (NOTES.md, "Anchors for the FMI side"):

- ``<UnitDefinitions>`` and a ``unit`` on every Real (PythonFMU's XML has none);
- ``dependencies=""`` on every output: the measurements are taken at the end of the
  step, nothing feeds through, so a master sees there is no algebraic loop;
- a GUID derived from the FMU's contents instead of a fresh random one, and no
  generation date;
- a zip with sorted entries and fixed timestamps, so the same sources give the same
  bytes;
- the Linux binary: PythonFMU's ``libpythonfmu-export.so`` leaves the Python C API to
  the host process, so only Python hosts can load it.  The FMU's
  ``binaries/linux64/<modelIdentifier>.so`` is instead the project's loader
  (``loader/fmu_loader.c``, compiled here with gcc), which finds and starts a Python
  interpreter in hosts that are not Python and forwards every FMI function to
  PythonFMU's binary, shipped unchanged beside it (NOTES.md, "Hosts that are not
  Python");
- ``resources/flexdrive_python.txt``: for the loader, the modules the FMU's Python code
  imports from outside the FMU and the oldest Python it runs on; it names no interpreter
  (the loader takes ``$FLEXDRIVE_PYTHON``, else ``python3`` on ``PATH``), so the bytes do
  not depend on the machine, unless a build is asked to record its own python
  (``record_python``: a user's build for this machine, never the committed ``dist/``);
- ``documentation/index.html``, generated from the final model description
  (:mod:`harness.fmu_docs`).
"""
from __future__ import annotations

import ast
import hashlib
import importlib.util
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable
from xml.dom import minidom
from xml.etree import ElementTree as ET

import fmpy

# Imported at load: an FMU built with PythonFMU puts its own resources/ first on
# sys.path, and its bundled pythonfmu copy has no binaries; the installed one must win.
import pythonfmu
from pythonfmu.builder import FmuBuilder

from flexdrive_common import native
from flexdrive_common.errors import FlexDriveError
from flexdrive_common.fmu_facade import UNIT_DEFINITIONS
from harness import fmu_docs
from harness.ssp_file import ssd_text, ssp_members  # noqa: F401 (the build writes the SSP)

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
DIST = ROOT / "dist"
_GUID_NAMESPACE = uuid.UUID("6f1c2a52-8d0e-4b6a-9d55-5b7f5d1c9e01")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)

LOADER_SOURCE = ROOT / "loader" / "fmu_loader.c"
#: PythonFMU's own Linux binary, shipped under this name beside the loader.
PYTHONFMU_BINARY = "libpythonfmu-export.so"
#: The loader's resources file (``python``, ``min_python`` and ``modules`` lines).
PYTHON_FILE = "flexdrive_python.txt"
#: The oldest Python the FMUs' code runs on (``requires-python`` in pyproject.toml).
MIN_PYTHON = (3, 11)
#: gcc's options for the loader: no debug information and a stripped symbol table, so
#: the bytes depend on the source and the compiler only (not on paths or times).
LOADER_CFLAGS = ("-std=gnu11", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-s",
                 "-Wall", "-Wextra", "-Werror", "-Wno-format-truncation",
                 "-Wl,--build-id=sha1", "-Wl,-z,relro,-z,now")


class BuildError(FlexDriveError):
    """An FMU could not be built."""


@dataclass(frozen=True)
class FmuSpec:
    """What goes into one FMU.

    Attributes:
        name: model identifier (the facade's class name) and default file stem.
        script: the facade script, relative to the repository root.
        packages: importable packages bundled as resources (``*.py`` and ``README.md``).
        newargs: build options passed to the facade's ``__init__`` (e.g. ``n_loads``).
        readme: documentation shipped in ``documentation/``.
        variable_step: ``canHandleVariableCommunicationStepSize`` (the controller's
            observers are designed for one sample time: False).
    """

    name: str
    script: str
    packages: tuple[str, ...]
    newargs: dict[str, int] = field(default_factory=dict)
    readme: str | None = None
    variable_step: bool = True

    def filename(self) -> str:
        """The file name in ``dist/``: the model identifier, plus the build options."""
        suffix = "".join(f"_{k}{v}" for k, v in sorted(self.newargs.items()))
        return f"{self.name}{suffix}.fmu"


def plant_spec(n_loads: int = 3) -> FmuSpec:
    """The plant FMU for ``n_loads`` load inertias (3 by default, the paper's rig)."""
    if n_loads < 1:
        raise BuildError(f"the plant needs n_loads >= 1, got {n_loads}")
    return FmuSpec("FlexibleDrive", "plant_models/FlexibleDrive.py",
                   ("flexdrive_common", "plant_models"),
                   {} if n_loads == 3 else {"n_loads": n_loads}, "plant_models/README.md")


def controller_spec(n_loads: int = 3) -> FmuSpec:
    """The controller FMU for a chain of ``n_loads`` load inertias."""
    if n_loads < 1:
        raise BuildError(f"the controller needs n_loads >= 1, got {n_loads}")
    return FmuSpec("SensorlessPID", "fmu_src/SensorlessPID.py",
                   ("flexdrive_common", "sensorless"),
                   {} if n_loads == 3 else {"n_loads": n_loads}, "fmu_src/README.md",
                   variable_step=False)


def default_specs() -> list[FmuSpec]:
    """The FMUs committed in ``dist/``: those whose facade exists."""
    return [s for s in (plant_spec(), controller_spec()) if (ROOT / s.script).exists()]


def _stage(spec: FmuSpec, stage: Path) -> Path:
    """Copy the facade and its packages' sources (nothing else) into ``stage``, and
    compile the C per-step path (:mod:`flexdrive_common.native`) beside its source.

    The facade is staged as ``<file stem>.py`` (``FlexibleDrive_n_loads5.py`` for a
    build option): FMUs share the host's ``sys.modules``, and PythonFMU imports the
    script by its file name, so two builds of one model with the same script name
    would run whichever was imported first.  The class (the model identifier) keeps
    its name.
    """
    script = stage / (Path(spec.filename()).stem + ".py")
    shutil.copy2(ROOT / spec.script, script)
    for pkg in spec.packages:
        dst = stage / pkg
        dst.mkdir()
        for src in sorted((ROOT / pkg).iterdir()):
            if (src.suffix == ".py" and src.name != Path(spec.script).name
                    or src.name in ("README.md", native.SOURCE.name)):
                shutil.copy2(src, dst / src.name)
        if (dst / native.SOURCE.name).exists():
            # the C per-step path, compiled for the building Python: hosts without gcc
            # get it ready-made (others compile it or fall back to Python, same bits)
            try:
                native.compile_module(dst / native.built_name(), dst / native.SOURCE.name)
            except OSError as err:
                raise BuildError(f"{native.SOURCE.name}: {err}") from err
    return script


def _facade_units(script: Path, class_name: str, newargs: dict[str, int]) -> dict[str, str]:
    """Instantiate the facade (as PythonFMU does) and read its variables' units."""
    spec = importlib.util.spec_from_file_location(f"_flexdrive_build_{class_name}", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    instance = getattr(module, class_name)(instance_name="build", **newargs)
    return dict(instance.units)


def _rewrite_description(xml: bytes, units: dict[str, str], guid: str) -> bytes:
    """Add units and output dependencies, fix the GUID, drop the date."""
    root = ET.fromstring(xml)
    root.set("guid", "{" + guid + "}")
    root.attrib.pop("generationDateAndTime", None)
    used = sorted(set(units.values()))
    if used:
        defs = ET.Element("UnitDefinitions")
        for name in used:
            unit = ET.SubElement(defs, "Unit", {"name": name})
            ET.SubElement(unit, "BaseUnit", {k: str(v) for k, v in UNIT_DEFINITIONS[name].items()})
        children = list(root)
        pos = next(i for i, c in enumerate(children) if c.tag == "CoSimulation") + 1
        root.insert(pos, defs)
    for sv in root.iter("ScalarVariable"):
        unit = units.get(sv.get("name"))
        real = sv.find("Real")
        if unit is not None and real is not None:
            real.set("unit", unit)
    outputs = root.find("ModelStructure/Outputs")
    if outputs is not None:
        for unknown in outputs:
            unknown.set("dependencies", "")
    text = minidom.parseString(ET.tostring(root, encoding="utf-8")).toprettyxml(
        indent="  ", encoding="UTF-8")
    return b"\n".join(line for line in text.splitlines() if line.strip()) + b"\n"


def _content_guid(members: dict[str, bytes], spec: FmuSpec) -> str:
    digest = hashlib.sha256(repr(sorted(spec.newargs.items())).encode())
    for name in sorted(members):
        if name != "modelDescription.xml":
            digest.update(name.encode() + b"\0" + members[name])
    return str(uuid.uuid5(_GUID_NAMESPACE, digest.hexdigest()))


def fmi_headers() -> Path:
    """The folder of the FMI 2.0 headers every C source here compiles with (the loader,
    the C host in tests/): fmpy's copy of the standard's, ``<fmpy>/c-code``."""
    include = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (include / "fmi2Functions.h").exists():
        raise BuildError(f"fmpy's FMI 2.0 headers are missing from {include}")
    return include


def compile_loader(source: Path = LOADER_SOURCE) -> bytes:
    """The loader's shared library compiled from ``source`` with :data:`LOADER_CFLAGS`.
    The FMI 2.0 headers are fmpy's copy of the standard's."""
    gcc = shutil.which("gcc")
    if gcc is None:
        raise BuildError("gcc not found on PATH: the FMUs' Linux loader is compiled at build "
                         "time (Debian/Ubuntu: apt-get install gcc)")
    include = fmi_headers()
    with tempfile.TemporaryDirectory(prefix="flexdrive_loader_") as tmp:
        out = Path(tmp) / "loader.so"
        cmd = [gcc, *LOADER_CFLAGS, f"-I{include}",
               "-o", str(out), source.name, "-ldl", "-lpthread"]
        env = {**os.environ, "LC_ALL": "C", "SOURCE_DATE_EPOCH": "0"}
        proc = subprocess.run(cmd, cwd=source.parent, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            raise BuildError(f"gcc could not compile {source} (exit {proc.returncode}):\n"
                             f"{proc.stderr.strip()}")
        return out.read_bytes()


def imported_modules(stage: Path) -> list[str]:
    """The modules that the staged sources import from outside the FMU and outside
    Python's standard library (``numpy``, ``scipy.linalg`` ...), sorted: the loader
    checks that an interpreter imports them before it uses it."""
    bundled = {p.stem if p.is_file() else p.name for p in stage.iterdir()} | {"pythonfmu"}
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return  # imports for type checkers only: not run
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
        for child in ast.iter_child_nodes(node):
            visit(child)

    for path in sorted(stage.rglob("*.py")):
        visit(ast.parse(path.read_text(encoding="utf-8"), str(path)))
    return sorted(m for m in found if m.split(".")[0] not in bundled
                  and m.split(".")[0] not in sys.stdlib_module_names)


def python_file(modules: Iterable[str], python: str | None = None) -> bytes:
    """``resources/flexdrive_python.txt``: the oldest Python the code runs on, the
    modules to check and, only if ``python`` is given, that interpreter (the loader's
    choice after ``$FLEXDRIVE_PYTHON`` and before ``python3`` on ``PATH``)."""
    if python is None:
        tried = "# Interpreters tried: $FLEXDRIVE_PYTHON if set (only it), else python3 on PATH."
    else:
        tried = "# Interpreters tried: $FLEXDRIVE_PYTHON if set (only it), else this python, then python3 on PATH."
    lines = ["# Read by the FMU's Linux binary (loader/fmu_loader.c) when the host is not Python.",
             tried, *([f"python {python}"] if python is not None else []),
             "min_python {}.{}".format(*MIN_PYTHON),
             "modules " + " ".join(modules)]
    return ("\n".join(lines) + "\n").encode()


def _install_loader(members: dict[str, bytes], spec: FmuSpec, modules: list[str],
                    python: str | None) -> None:
    """Put the loader in as the FMU's Linux binary, PythonFMU's beside it, and the
    loader's resources file (naming ``python`` if given)."""
    binary = f"binaries/linux64/{spec.name}.so"
    if binary not in members:
        raise BuildError(f"PythonFMU's build of {spec.name} has no {binary}")
    members[f"binaries/linux64/{PYTHONFMU_BINARY}"] = members[binary]
    members[binary] = compile_loader()
    members[f"resources/{PYTHON_FILE}"] = python_file(modules, python)


def fmu_members(spec: FmuSpec, record_python: bool = False) -> dict[str, bytes]:
    """Build ``spec`` in a temporary folder and return the FMU's members by name.

    ``record_python``: name this interpreter (``sys.executable``) in the loader's
    resources file, for hosts on this machine that are not Python; the FMU's bytes then
    depend on the machine (never for the committed ``dist/``)."""
    with tempfile.TemporaryDirectory(prefix="flexdrive_build_") as tmp:
        tmp_path = Path(tmp)
        stage = tmp_path / "stage"
        stage.mkdir()
        script = _stage(spec, stage)
        doc = None
        if spec.readme:
            doc = tmp_path / "doc"
            doc.mkdir()
            shutil.copy2(ROOT / spec.readme, doc / "README.md")
        out = tmp_path / "out" / f"{spec.name}.fmu"
        saved_path = list(sys.path)
        try:
            FmuBuilder.build_FMU(script, dest=out,
                                 project_files=[stage / p for p in spec.packages],
                                 documentation_folder=doc,
                                 newargs=spec.newargs or None,
                                 canGetAndSetFMUstate=True, canSerializeFMUstate=True,
                                 canHandleVariableCommunicationStepSize=spec.variable_step)
        except Exception as err:  # PythonFMU raises plain exceptions: give them context
            raise BuildError(f"PythonFMU could not build {spec.name}: {err}") from err
        finally:
            sys.path[:] = saved_path
        with zipfile.ZipFile(out) as zf:
            members = {i.filename: zf.read(i) for i in zf.infolist() if not i.is_dir()}
        if not any(name.startswith("binaries/") for name in members):
            raise BuildError(f"{spec.name} has no binaries: pythonfmu was imported from "
                             f"{pythonfmu.__file__}, not from its installed package")
        units = _facade_units(script, spec.name, spec.newargs)
        modules = imported_modules(stage)
        _install_loader(members, spec, modules, sys.executable if record_python else None)
    # The documentation is generated from the rewritten description; the GUID (which
    # it does not show) is then derived from every member, the documentation included.
    xml = members.pop("modelDescription.xml")
    draft = _rewrite_description(xml, units, str(uuid.UUID(int=0)))
    readme = (ROOT / spec.readme).read_text(encoding="utf-8") if spec.readme else ""
    members["documentation/index.html"] = fmu_docs.index_html(
        draft, readme, modules, "{}.{}".format(*MIN_PYTHON))
    members["modelDescription.xml"] = _rewrite_description(xml, units, _content_guid(members, spec))
    return members


def write_fmu(members: dict[str, bytes], path: Path) -> None:
    """Write an FMU (or SSP) zip with sorted entries and fixed timestamps (reproducible
    bytes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".fmu.part")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(members):
            info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, members[name])
    tmp.replace(path)


def closed_loop_name(plant: FmuSpec, controller: FmuSpec) -> str | None:
    """The closed-loop FMU's file name for a plant and a controller built for the same
    loads (``ClosedLoop.fmu``, ``ClosedLoop_n_loads5.fmu``), else None."""
    if plant.name != "FlexibleDrive" or controller.name != "SensorlessPID":
        return None
    if plant.newargs != controller.newargs:
        return None
    return "ClosedLoop" + Path(plant.filename()).name.removeprefix("FlexibleDrive")


def build(specs: Iterable[FmuSpec] | None = None, dest: Path = DIST,
          record_python: bool = False, ssp_params: Path | None = None) -> list[Path]:
    """Build every FMU in ``specs`` (default: the committed ones) into ``dest``.

    When a plant and a controller for the same loads are built, also writes the
    closed loop as one FMU (``ClosedLoop.fmu``, :mod:`harness.closed_loop_fmu`) and, for
    the default ones, ``ClosedLoop.ssp``. ``record_python``: see :func:`fmu_members`.
    ``ssp_params``: a start-value file (:mod:`harness.start_file`, ``.ssv`` or
    ``.toml``) the SSP binds to the controller (``resources/SensorlessPID.ssv``).
    """
    from harness.closed_loop_fmu import closed_loop_members
    from harness.start_file import controller_ssv, read_start_file

    paths = []
    chosen = default_specs() if specs is None else list(specs)
    params = read_start_file(ssp_params) if ssp_params is not None else None
    defaults = {(s.name, tuple(s.newargs.items())) for s in chosen}
    if params is not None and not {("FlexibleDrive", ()), ("SensorlessPID", ())} <= defaults:
        raise BuildError(f"--ssp-params {ssp_params}: ClosedLoop.ssp is built only with "
                         "the default plant and controller (no --plant-n/--controller-n)")
    built: dict[str, tuple[FmuSpec, Path]] = {}
    for spec in chosen:
        path = Path(dest) / spec.filename()
        log.info("building %s", path)
        write_fmu(fmu_members(spec, record_python), path)
        paths.append(path)
        built[spec.name] = (spec, path)
    if "FlexibleDrive" in built and "SensorlessPID" in built:
        (p_spec, plant), (c_spec, ctrl) = built["FlexibleDrive"], built["SensorlessPID"]
        name = closed_loop_name(p_spec, c_spec)
        if name is not None:
            if not p_spec.newargs:
                ssp = Path(dest) / "ClosedLoop.ssp"
                ssv = (controller_ssv(params, ctrl, f"--ssp-params {ssp_params}")
                       if params is not None else None)
                write_fmu(ssp_members(plant, ctrl, ssv), ssp)
                paths.append(ssp)
            path = Path(dest) / name
            log.info("building %s", path)
            write_fmu(closed_loop_members(plant, ctrl), path)
            paths.append(path)
    return paths
