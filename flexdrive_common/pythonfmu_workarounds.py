"""Every work-around for PythonFMU 0.7 in one place, each with the reason it exists.

PythonFMU FMUs run Python inside the host's own interpreter. That brings four defects,
two on each side of the FMI boundary:

Inside the FMU (imported by the facades, :mod:`flexdrive_common.fmu_facade`):

- :func:`survive_fatal`: on an exception PythonFMU's C++ wrapper releases references
  that ``fmi2FreeInstance`` releases again; the second refused instance then crashes
  the host.

In the host (used by the harness's FMU unit, :mod:`harness.fmu`):

- :class:`LogRouter`: every PythonFMU FMU loaded in one process sends its log messages
  to the logger callback of the instance created *last* (whatever FMU that belongs
  to), with the right ``instanceName``; messages are routed back by that name, so the
  names must be unique in the process.
- :func:`keep_alive`: a PythonFMU binary may call the logger callback it saw last
  after its own instance is gone, and an instance that returned fmi2Fatal must be
  neither called nor freed (freeing it can crash the host); both are kept referenced
  for the life of the process.
- :func:`own_script_first`: FMUs share ``sys.modules``, and PythonFMU imports the
  script by module name; a same-named script of another FMU (the same model built for
  another ``n``, an older build) already imported would be instantiated instead.

Plain Python (``ctypes`` only): this module travels inside both FMUs and is imported
by the harness without loading any FMU.
"""
from __future__ import annotations

import contextlib
import ctypes
import logging
import sys
import weakref
from pathlib import Path
from typing import Any, Iterator

log = logging.getLogger(__name__)


# ------------------------------------------------------------------- inside the FMU
def survive_fatal(instance: Any) -> None:
    """Balance PythonFMU 0.7's reference counts before an exception leaves a callback.

    On an exception its C++ wrapper (``handle_py_exception``) releases the wrapper's
    references to the slave class, the instance and its log queue, and
    ``fmi2FreeInstance`` releases them a second time: after one refused instance is
    freed, the next one crashes the host process (segmentation fault; seen with two
    invalid-parameter instances in a row through FMPy). One extra reference to each
    makes the two releases balance; a host that never frees the instance leaks three
    small objects.
    """
    for obj in (type(instance), instance, instance._get_log_queue()):
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))


# ---------------------------------------------------------------------- in the host
class LogRouter:
    """Instance name -> the object that owns it (weakly), to route log messages.

    PythonFMU 0.7 hands every message to the callback registered last; the callback
    looks the message's ``instanceName`` up here. :meth:`unique_name` gives each live
    instance a name no other live instance has (``plant``, ``plant2`` ...).
    """

    def __init__(self) -> None:
        self._live: "weakref.WeakValueDictionary[str, Any]" = weakref.WeakValueDictionary()

    def unique_name(self, base: str, owner: Any) -> str:
        """``base``, or ``base2``, ``base3`` ... : the first name free or owned by ``owner``."""
        name, i = base, 1
        while self._live.get(name) not in (None, owner):
            i += 1
            name = f"{base}{i}"
        return name

    def register(self, name: str, owner: Any) -> None:
        self._live[name] = owner

    def unregister(self, name: str, owner: Any) -> None:
        if self._live.get(name) is owner:
            del self._live[name]

    def owner(self, name: str, default: Any) -> Any:
        """Who owns the instance ``name`` (``default`` if nobody does)."""
        return self._live.get(name, default)


#: The process's one router: every FMU unit registers its instance here.
ROUTER = LogRouter()

_KEPT: list[Any] = []


def keep_alive(obj: Any) -> None:
    """Keep ``obj`` referenced until the process ends (a logger callback a PythonFMU
    binary may still call; an instance abandoned after fmi2Fatal), through the
    interpreter's shutdown too: the extra reference is never released, so clearing the
    modules at exit does not free a callback a binary may still call then."""
    _KEPT.append(obj)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))


def script_module(unzipdir: Path) -> str | None:
    """The module name a PythonFMU FMU imports its script by (None: not a PythonFMU FMU)."""
    marker = Path(unzipdir) / "resources" / "slavemodule.txt"
    return marker.read_text(encoding="utf-8").strip() if marker.is_file() else None


@contextlib.contextmanager
def own_script_first(unzipdir: Path, who: str = "") -> Iterator[None]:
    """While instantiating, make a PythonFMU FMU import its *own* script.

    A same-named module of another FMU in ``sys.modules`` is dropped (instances made
    from it keep their class) and this FMU's ``resources`` folder is put first on
    ``sys.path``; the path entry is removed afterwards (PythonFMU keeps its own). A
    folder without ``resources/slavemodule.txt`` (not PythonFMU) is left alone.
    """
    res = (Path(unzipdir) / "resources").resolve()
    module = script_module(unzipdir)
    if module is None:
        yield
        return
    loaded = sys.modules.get(module)
    where = getattr(loaded, "__file__", None) if loaded is not None else None
    if loaded is not None and (where is None or not Path(where).resolve().is_relative_to(res)):
        log.info("%s: dropping the foreign module %s (%s) from sys.modules", who, module, where)
        del sys.modules[module]
    sys.path.insert(0, str(res))
    try:
        yield
    finally:
        if sys.path and sys.path[0] == str(res):
            del sys.path[0]
