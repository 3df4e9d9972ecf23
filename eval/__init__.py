"""Sequence store, simulator, importers, metrics, experiments, report and the ``inhand`` CLI."""

from __future__ import annotations

from common.lazy import lazy_exports
from eval.errors import DatasetError, EvalError

_LAZY = {
    "Dataset": "eval.store",
    "Sequence": "eval.sequence",
}

__all__ = ["Dataset", "DatasetError", "EvalError", "Sequence"]

__getattr__ = lazy_exports(__name__, _LAZY)
