"""FMU files without loading them: the extraction cache and the model description.

Reading a model description reads the XML inside the ``.fmu`` zip (or an extracted
folder): nothing is extracted, no binary is loaded. The scenario checks
(:mod:`harness.scenario_check`) use it before any FMU runs.
"""
from __future__ import annotations

import difflib
import functools
import hashlib
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Sequence

from harness.errors import FmuLoadError

log = logging.getLogger(__name__)


def default_cache_dir() -> Path:
    """Where FMUs are extracted: ``$FLEXDRIVE_CACHE`` or ``~/.cache/flexdrive/fmus``."""
    env = os.environ.get("FLEXDRIVE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "flexdrive" / "fmus"


def extract_cached(fmu: str | Path, cache_dir: str | Path | None = None) -> Path:
    """Extract ``fmu`` once into ``cache_dir/<stem>-<sha256[:16]>`` and return the folder.

    The key is the file's content, so a rebuilt FMU is extracted again and an unchanged
    one never is. Extraction goes to a temporary folder renamed into place (a crash
    leaves no half-extracted cache entry)."""
    import fmpy

    path = Path(fmu)
    if not path.is_file():
        raise FmuLoadError(f"FMU {path} does not exist")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    target = root / f"{path.stem}-{digest}"
    if (target / "modelDescription.xml").is_file():
        return target
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.stem}-", dir=root))
    try:
        fmpy.extract(str(path), unzipdir=str(tmp))
        try:
            tmp.rename(target)
        except OSError:  # another process won the race: use its copy
            shutil.rmtree(tmp, ignore_errors=True)
    except Exception as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise FmuLoadError(f"cannot extract {path}: {err}") from err
    log.info("extracted %s into %s", path, target)
    return target


def model_description(fmu: str | Path) -> Any:
    """The model description of an ``.fmu`` file or an extracted folder, read from its
    XML (nothing is extracted or loaded); cached per file version."""
    path = Path(fmu)
    try:
        st = path.stat()
    except OSError as err:
        raise FmuLoadError(f"FMU {path} does not exist") from err
    return _read_description(str(path.resolve()), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=16)
def _read_description(path: str, _mtime: int, _size: int) -> Any:
    from fmpy import read_model_description

    try:
        md = read_model_description(path, validate=False)
    except Exception as err:
        raise FmuLoadError(f"cannot read the model description of {path}: {err}") from err
    if md.fmiVersion != "2.0" or md.coSimulation is None:
        raise FmuLoadError(f"{path} is not an FMI 2.0 co-simulation FMU")
    return md


def settable_names(md: Any) -> list[str]:
    """Names of a model description a start value may be given to: parameters and
    inputs (not constants) of a type the harness sets."""
    return [v.name for v in md.modelVariables
            if v.causality in ("parameter", "input") and v.variability != "constant"
            and v.type in ("Real", "Integer", "Boolean", "Enumeration")]


def near_names(name: str, pool: Sequence[str], what: str = "name") -> str:
    """``near names: a, b`` (close matches of ``name`` in ``pool``), else a list of ``pool``."""
    near = difflib.get_close_matches(name, list(pool), n=6, cutoff=0.4)
    return f"near names: {', '.join(near)}" if near else f"{what}s: {', '.join(list(pool)[:20])}"


def n_loads(md: Any) -> int:
    """The number of load inertias of an FMU: its ``J[i]`` parameters (0: none)."""
    return sum(1 for v in md.modelVariables if v.name.startswith("J[") and v.causality == "parameter")


def parameter_starts(md: Any) -> dict[str, str]:
    """Every parameter's start value by name (as the model description spells it)."""
    return {v.name: str(v.start) for v in md.modelVariables if v.causality == "parameter"}


def is_paper_plant(plant: str | Path | None) -> bool:
    """Whether the plant FMU ``plant`` (None: dist/'s) has the paper's rig: the same
    parameters and start values as dist/FlexibleDrive.fmu (n = 3, Table 1)."""
    from harness.naming import PLANT_FMU

    if plant is None or Path(plant).resolve() == PLANT_FMU.resolve():
        return True
    if not PLANT_FMU.is_file():
        return False
    return parameter_starts(model_description(plant)) == parameter_starts(model_description(PLANT_FMU))
