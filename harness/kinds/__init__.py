"""Scenario kinds: one module each, holding its metrics, its report rows and its figure.

Adding a kind is adding one module here that defines ``KIND =``
:class:`harness.kinds.base.Kind` (``name``, the metric names, ``rows``, ``plot``,
``caption``, figure size); :data:`KINDS` finds it by itself.
"""
from __future__ import annotations

import importlib
import pkgutil

from harness.errors import HarnessError
from harness.kinds.base import Kind


def _discover() -> dict[str, Kind]:
    found: dict[str, Kind] = {}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if info.name == "base":
            continue
        kind = getattr(importlib.import_module(f"{__name__}.{info.name}"), "KIND", None)
        if isinstance(kind, Kind):
            found[kind.name] = kind
    return found


#: Every kind by name.
KINDS: dict[str, Kind] = _discover()


def get_kind(name: str) -> Kind:
    """The kind ``name``, or :class:`HarnessError` listing the kinds."""
    try:
        return KINDS[name]
    except KeyError:
        raise HarnessError(f"unknown kind {name!r} (kinds: {', '.join(KINDS)})") from None
