"""Lazy package exports (PEP 562): ``import fusion`` must not import gtsam, nor ``import dgml``
torch, yet ``fusion.InHandTracker`` and ``dgml.resolve_checkpoint`` should work."""

from __future__ import annotations

import importlib
from typing import Any, Callable, Mapping


def lazy_exports(package: str, table: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` that imports ``table[name]`` (a module path) on first use of
    ``name`` and returns its attribute ``name``."""
    def __getattr__(name: str) -> Any:
        if name in table:
            return getattr(importlib.import_module(table[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
