"""Every file name the harness makes, built here and nowhere else.

- a run's trace: ``DIR/<scenario>.csv``; a sweep point's: ``DIR/<scenario>_<label>.csv``
  with :func:`point_label` (``controller.seed=3`` -> ``seed3``);
- a reference: ``tests/reference/<reference>`` (the scenario's ``reference`` key,
  default ``<scenario>.csv``), a sweep point's ``<stem>_<label>.csv`` beside it;
- the file a trace is written to until it is complete: ``<stem>.partial.csv``;
- a scenario's figure ``DIR/<scenario>.png`` and the report ``DIR/report.md``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

PARTIAL_SUFFIX = ".partial"


def point_label(point: Mapping[str, Any]) -> str:
    """A file-name-safe label of a sweep point: ``{"controller.seed": 3}`` -> ``seed3``."""
    parts = [f"{k.split('.')[-1]}{v}" for k, v in point.items()]
    return "_".join(p.replace("[", "").replace("]", "") for p in parts) or "run"


def point_stem(name: str, point: Mapping[str, Any]) -> str:
    """``name`` without a sweep point, ``name_<label>`` with one."""
    return f"{name}_{point_label(point)}" if point else name


def trace_path(out_dir: str | Path, name: str, point: Mapping[str, Any] | None = None) -> Path:
    """The trace of scenario ``name`` (at a sweep ``point``) in ``out_dir``."""
    return Path(out_dir) / f"{point_stem(name, point or {})}.csv"


def reference_name(name: str) -> str:
    """The reference file's name when a scenario names none: ``<scenario>.csv``."""
    return f"{name}.csv"


def reference_path(reference: str | Path, point: Mapping[str, Any] | None = None) -> Path:
    """The reference file of a sweep ``point`` beside the scenario's ``reference``."""
    path = Path(reference)
    return path if not point else path.with_name(f"{point_stem(path.stem, point)}{path.suffix}")


def partial_path(path: str | Path) -> Path:
    """Where the trace ``x.csv`` is written until it is complete: ``x.partial.csv``."""
    p = Path(path)
    return p.with_name(f"{p.stem}{PARTIAL_SUFFIX}{p.suffix or '.csv'}")


def figure_path(out_dir: str | Path, name: str) -> Path:
    """The PNG of scenario ``name``."""
    return Path(out_dir) / f"{name}.png"


#: The files of a sweep in its --out folder.
SWEEP_TABLE, SWEEP_SUMMARY, SWEEP_FIGURE, SWEEP_MANIFEST, SWEEP_LOCK = (
    "results.csv", "summary.txt", "sweep.png", "sweep.json", ".sweep.lock")


def sweep_dir(scenario: str | Path) -> Path:
    """A sweep's default --out folder: ``runs/<scenario's stem>_sweep``."""
    return Path("runs") / f"{Path(scenario).stem}_sweep"


def report_path(out_dir: str | Path) -> Path:
    """The Markdown report."""
    return Path(out_dir) / "report.md"


# --------------------------------------------------------------------- locations
ROOT = Path(__file__).resolve().parent.parent
SCENARIO_DIR = ROOT / "harness" / "scenarios"
#: The tolerance profiles scenarios inherit (``[tolerances] profile = "NAME"``).
PROFILES = SCENARIO_DIR / "profiles" / "tolerances.toml"
REFERENCE_DIR = ROOT / "tests" / "reference"
DIST = ROOT / "dist"
PLANT_FMU = DIST / "FlexibleDrive.fmu"
CONTROLLER_FMU = DIST / "SensorlessPID.fmu"
