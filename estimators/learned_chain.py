"""The one rule for attaching a learned estimator's chained-error term to a checkpoint.

A chain term (:mod:`estimators.chain_calibration`) models the errors of one model's windows
chained along a grasp, fitted on that model's residuals (``eval.pipelines.calibrate_chain``).
The calibration file's entry for the learned estimator (``dgml``) therefore records the
checkpoint it was fitted on: the sha256 of the checkpoint file's bytes and its name
(:func:`fitted_checkpoint`). :func:`chain_for_checkpoint` attaches the term to a loaded
checkpoint with the same digest and to no other (the factory, ``estimators.factory``, and the
fault matrix, ``eval.experiments.robustness.with_learned_chain``, both ask it). The shipped
``sim.json`` records the shipped ``dgml/pretrained/dgml.pt``.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path
from typing import Any, Mapping

from estimators.calibration import learned_model
from estimators.chain_calibration import ChainTerm
from estimators.errors import EstimatorError


class CalibrationWarning(UserWarning):
    """A calibration entry that does not apply (a chain term fitted on another checkpoint)."""


_DIGESTS: dict[tuple, str] = {}   # (path, size, mtime_ns) -> sha256: a changed file is re-read
_WARNED: set[tuple] = set()       # (calibration, checkpoint, digest) already warned about


def checkpoint_file(checkpoint: Path | str) -> Path:
    """The file ``checkpoint`` names: itself, or a run directory's checkpoint as the loader
    resolves it (:func:`dgml.checkpoint.resolve_checkpoint`: calibrated.pt, else best.pt, ...)."""
    path = Path(checkpoint)
    if path.is_dir():
        from dgml.checkpoint import resolve_checkpoint

        path = resolve_checkpoint(path)
    return path


def checkpoint_digest(checkpoint: Path | str) -> str:
    """sha256 (hex) of the bytes of the checkpoint file ``checkpoint`` names
    (:func:`checkpoint_file`); memoised by path, size and modification time."""
    path = checkpoint_file(checkpoint)
    try:
        st = path.resolve().stat()
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
        if key not in _DIGESTS:
            h = hashlib.sha256()
            with path.open("rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            _DIGESTS[key] = h.hexdigest()
    except OSError as exc:
        raise EstimatorError(f"{checkpoint}: checkpoint cannot be read ({exc.strerror or exc})") from None
    return _DIGESTS[key]


def fitted_checkpoint(checkpoint: Path | str, *, name: str | None = None) -> dict[str, str]:
    """The :class:`estimators.calibration.CovarianceModel` fields recording the checkpoint a
    learned estimator's chain term is fitted on: its digest and ``name`` (default: the file's
    path, for messages)."""
    return {"checkpoint_sha256": checkpoint_digest(checkpoint),
            "checkpoint_name": str(checkpoint_file(checkpoint) if name is None else name)}


def chain_for_checkpoint(sensor: Mapping[str, Any], *, checkpoint: Path | str,
                         name: str = "dgml") -> ChainTerm | None:
    """The one rule for a learned estimator's chain term: the term of entry ``name`` in the
    calibration ``sensor`` asks for (:func:`learned_model`) when the entry was fitted on
    ``checkpoint`` (same content digest, :func:`checkpoint_digest`); otherwise None (the
    estimator keeps its per-window calibration) and one :class:`CalibrationWarning` per
    calibration and checkpoint naming both. Why: the term models the chained errors of one
    model's residuals (``eval.pipelines.calibrate_chain``); another model's errors are not those."""
    where, model = learned_model(sensor, name)
    if model is None or model.chain is None:
        return None
    digest = checkpoint_digest(checkpoint)
    if model.checkpoint_sha256 == digest:
        return model.chain
    if (where, str(checkpoint), digest) not in _WARNED:
        _WARNED.add((where, str(checkpoint), digest))
        fitted = (f"{model.checkpoint_name or 'a checkpoint'} (sha256 {model.checkpoint_sha256[:12]})"
                  if model.checkpoint_sha256 else "a checkpoint it does not record (no checkpoint_sha256)")
        shown = where if where.endswith(".json") else f"estimators/calibration/{where}.json"
        warnings.warn(f"{shown}: the {name} chain term was fitted on {fitted}, not on {checkpoint} "
                      f"(sha256 {digest[:12]}): {name} keeps its per-window calibration (fit one "
                      f"for it: inhand calibrate RUN --data DATA)", CalibrationWarning, stacklevel=2)
    return None
