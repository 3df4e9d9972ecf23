"""The one rule for attaching a learned estimator's chained-error term to a checkpoint.

A chain term (:mod:`estimators.chain_calibration`) models the errors of one model's windows
chained along a grasp, fitted on that model's residuals (``eval.pipelines.calibrate_chain``).
The calibration file's entry for the learned estimator (``dgml``) therefore records the
checkpoint it was fitted on: the sha256 of the checkpoint file's bytes and its name
(:func:`fitted_checkpoint`). :func:`chain_for_checkpoint` attaches the term to a loaded
checkpoint with the same digest and to no other (the factory, ``estimators.factory``, and the
fault matrix, ``eval.experiments.robustness.with_learned_chain``, both ask it). The shipped
``sim.json`` records the shipped ``dgml/pretrained/dgml.pt``. One calibration may hold terms for
several checkpoints (:func:`learned_for_checkpoint`): entries ``dgml@<digest prefix>`` and, for a
shipped calibration, its companion ``<name>-learned.json`` (``sim-learned.json``: ``dgml-ca``),
each with an optional setting (its blind-modality inflation) in the file's ``settings`` record.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from estimators.calibration import (CovarianceModel, is_calibration_path, learned_model, load_models,
                                    shipped_calibration)
from estimators.chain_calibration import ChainTerm
from estimators.errors import EstimatorError


class CalibrationWarning(UserWarning):
    """A calibration entry that does not apply (a chain term fitted on another checkpoint)."""


_DIGESTS: dict[tuple, str] = {}   # (path, size, mtime_ns) -> sha256: a changed file is re-read
_WARNED: set[tuple] = set()       # (calibration, checkpoint, digest) already warned about
#: a shipped calibration's companion file of further checkpoints' entries (``sim-learned.json``)
LEARNED_SUFFIX = "-learned"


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


@dataclass(frozen=True)
class LearnedCalibration:
    """What a calibration holds for one learned checkpoint: its chain term (None: per-window
    calibration only), its blind-modality inflation setting (None: the estimator's default,
    :data:`estimators.dgml.BLIND_INFLATION`; a mapping ``{"camera": c, "tactile": t}`` for a gate
    that reacts, :meth:`estimators.dgml.DGMLEstimator.set_blind_inflation`) and where it was found."""

    chain: ChainTerm | None = None
    blind_inflation: Mapping[str, float] | None = None
    where: str = ""


def _settings(name: str) -> Mapping[str, Any]:
    """The ``settings`` record of calibration ``name`` (entry key -> settings), {} without one."""
    try:
        text = (Path(name).read_text() if is_calibration_path(name) else
                shipped_calibration(name).read_text())
        data = json.loads(text).get("settings", {})
    except (OSError, ValueError, AttributeError):
        return {}
    return data if isinstance(data, Mapping) else {}


def _candidates(where: str, name: str) -> list[tuple[str, str, CovarianceModel]]:
    """(file, key, model) of every entry for learned estimator ``name`` in calibration ``where``
    (the entry ``name`` first, then entries ``name@...``) and, for a shipped calibration, in its
    shipped companion ``<where>-learned.json`` (terms of further checkpoints, e.g. extensions)."""
    files = [where]
    if not is_calibration_path(where) and shipped_calibration(where + LEARNED_SUFFIX).is_file():
        files.append(where + LEARNED_SUFFIX)
    out = []
    for f in files:
        models = load_models(f)
        keys = ([name] if name in models else []) + sorted(k for k in models if k.startswith(name + "@"))
        out += [(f, k, models[k]) for k in keys if models[k].estimator == name]
    return out


def learned_for_checkpoint(sensor: Mapping[str, Any], *, checkpoint: Path | str,
                           name: str = "dgml") -> LearnedCalibration:
    """The one rule for a learned estimator's calibration: among the entries for ``name`` in the
    calibration ``sensor`` asks for (:func:`estimators.calibration.learned_model`; the entry
    ``name``, entries ``name@<digest prefix>`` and, for a shipped calibration, its companion
    ``<calibration>-learned.json``: one file may hold terms for several checkpoints), the one
    fitted on ``checkpoint`` (same content digest, :func:`checkpoint_digest`) with its settings;
    none: an empty :class:`LearnedCalibration` (per-window calibration, default inflation) and,
    when entries exist, one :class:`CalibrationWarning` per calibration and checkpoint naming
    them. Why: a term models the chained errors of one model's residuals
    (``eval.pipelines.calibrate_chain``); another model's errors are not those."""
    where, model = learned_model(sensor, name)
    if not where:
        return LearnedCalibration()
    found = _candidates(where, name)
    if not any(m.chain is not None for _, _, m in found):
        return LearnedCalibration()
    digest = checkpoint_digest(checkpoint)
    for f, key, m in found:
        if m.checkpoint_sha256 == digest and m.chain is not None:
            setting = _settings(f).get(key, {})
            blind = setting.get("blind_inflation") if isinstance(setting, Mapping) else None
            return LearnedCalibration(chain=m.chain, where=f,
                                      blind_inflation=dict(blind) if isinstance(blind, Mapping) else None)
    if (where, str(checkpoint), digest) not in _WARNED:
        _WARNED.add((where, str(checkpoint), digest))
        fitted = ", ".join(f"{m.checkpoint_name or 'a checkpoint'} (sha256 {m.checkpoint_sha256[:12]})"
                           if m.checkpoint_sha256 else "a checkpoint it does not record (no checkpoint_sha256)"
                           for _, _, m in found if m.chain is not None)
        shown = where if where.endswith(".json") else f"estimators/calibration/{where}.json"
        warnings.warn(f"{shown}: the {name} chain term was fitted on {fitted}, not on {checkpoint} "
                      f"(sha256 {digest[:12]}): {name} keeps its per-window calibration (fit one "
                      f"for it: inhand calibrate RUN --data DATA)", CalibrationWarning, stacklevel=3)
    return LearnedCalibration()


def chain_for_checkpoint(sensor: Mapping[str, Any], *, checkpoint: Path | str,
                         name: str = "dgml") -> ChainTerm | None:
    """The chain term :func:`learned_for_checkpoint` finds for ``checkpoint`` (None: the
    estimator keeps its per-window calibration)."""
    return learned_for_checkpoint(sensor, checkpoint=checkpoint, name=name).chain


def entry_key(name: str, checkpoint: Path | str) -> str:
    """The key of a further checkpoint's entry: ``name@<first 12 hex of its digest>``."""
    return f"{name}@{checkpoint_digest(checkpoint)[:12]}"
