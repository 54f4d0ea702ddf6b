"""The C per-step path (``fastpath.c``): found, or compiled once, and loaded.

:data:`fastpath` is the extension module, or None when it cannot be had; then the
pure-Python fallback of :mod:`flexdrive_common.fixed_linalg` runs, with the same
arithmetic in the same order (same bits; the plain closed loop about 2.2 times slower), and
:data:`reason` says why.  Where it comes from, first found:

1. ``FLEXDRIVE_NATIVE=0`` in the environment: nothing (the fallback, for checks);
2. the module built beside this file for the running Python (the FMUs carry one,
   compiled by ``flexdrive build`` with :data:`CFLAGS`), if it is of this source;
3. a copy compiled here with gcc and this Python's headers, cached under
   ``$XDG_CACHE_HOME/flexdrive/native`` (``~/.cache``) by source hash and Python ABI,
   written atomically (parallel workers may compile at once).

The flags keep the bits CPU-independent: ``-ffp-contract=off`` and no ``-ffast-math``
(no fused multiply-adds, no reassociated sums), no ``-march``.
"""
from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import shutil
import subprocess
import sysconfig
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Optional

SOURCE = Path(__file__).with_name("fastpath.c")
MODULE = "_fastpath"
#: gcc's options: IEEE arithmetic as written (see the module docstring), no debug
#: information, stripped, so that the bytes depend on the source, the compiler and the
#: Python headers only (their folder mapped away: :func:`compile_module`).
CFLAGS = ("-std=gnu11", "-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math",
          "-fvisibility=hidden", "-s", "-Wall", "-Wextra", "-Werror",
          "-Wno-missing-field-initializers", "-Wno-cast-function-type",
          "-Wl,--build-id=sha1")


def source_sha(source: Path = SOURCE) -> str:
    """First 16 hex digits of the source's SHA-256 (compiled into the module)."""
    return hashlib.sha256(source.read_bytes()).hexdigest()[:16]


def built_name() -> str:
    """The module's file name for the running Python (``_fastpath.cpython-311-...so``)."""
    return MODULE + (sysconfig.get_config_var("EXT_SUFFIX") or ".so")


def compile_module(out: Path, source: Path = SOURCE) -> None:
    """Compile ``source`` into ``out`` with :data:`CFLAGS` for the running Python;
    raises OSError (gcc or the headers missing, gcc failing) with gcc's message."""
    gcc = shutil.which("gcc")
    if gcc is None:
        raise OSError("gcc not found on PATH")
    include = sysconfig.get_paths()["include"]
    if not Path(include, "Python.h").exists():
        raise OSError(f"Python.h not found in {include} (install the Python headers)")
    # the headers' inline asserts name their file: as "python/...", not this machine's path
    cmd = [gcc, *CFLAGS, f"-I{include}", f"-fmacro-prefix-map={include}=python",
           f'-DFASTPATH_SOURCE_SHA="{source_sha(source)}"',
           "-o", str(out), source.name]
    env = {**os.environ, "LC_ALL": "C", "SOURCE_DATE_EPOCH": "0"}
    proc = subprocess.run(cmd, cwd=source.parent, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise OSError(f"gcc could not compile {source.name} (exit {proc.returncode}): "
                      f"{proc.stderr.strip()[-600:]}")


def _import(path: Path) -> ModuleType:
    loader = importlib.machinery.ExtensionFileLoader(f"flexdrive_common.{MODULE}", str(path))
    spec = importlib.util.spec_from_file_location(f"flexdrive_common.{MODULE}", path, loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "flexdrive" / "native"


def _load() -> tuple[Optional[ModuleType], str]:
    if os.environ.get("FLEXDRIVE_NATIVE", "1") == "0":
        return None, "FLEXDRIVE_NATIVE=0"
    if not SOURCE.exists():
        return None, f"{SOURCE.name} is not beside {__file__}"
    sha = source_sha()
    beside = Path(__file__).with_name(built_name())
    if beside.exists():
        try:
            module = _import(beside)
            if getattr(module, "SOURCE_SHA", None) == sha:
                return module, f"{beside}"
        except ImportError:
            pass  # another build of Python: compile below
    target = _cache_dir() / f"{MODULE}-{sha}{built_name()[len(MODULE):]}"
    try:
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                part = Path(tmp) / target.name
                compile_module(part)
                os.replace(part, target)
        return _import(target), str(target)
    except (OSError, ImportError) as err:
        return None, f"no compiled {SOURCE.name}: {err}"


fastpath, reason = _load()
