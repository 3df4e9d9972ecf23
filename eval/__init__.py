"""Sequence store, simulator, importers, metrics, experiments, report and the ``inhand`` CLI."""

from eval.errors import DatasetError, EvalError

__all__ = ["DatasetError", "EvalError"]
