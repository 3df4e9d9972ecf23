"""The pieces the evaluation plugs in, found at run time: DGML predictors from checkpoints,
measurement sources (classical estimators, DGML) and trackers.

Each piece is imported lazily and only if its module exists, so a table gains a row the moment
another engineer's estimator or tracker lands; what is missing is returned as a note for the
report instead of failing the run.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

import numpy as np

from eval.experiments.base import Predictor
from eval.experiments.tracking import Source, source_from_estimator
from eval.sequence import Sequence

#: the classical sources the comparison runs (``estimators.runner.build_classical`` kinds);
#: ``tactile_markers`` joins when the tactile sensor prints markers
CLASSICAL = ("optical_flow", "tactile_slip", "tactile_icp")
#: the modalities each source reads (lets the harness reuse outputs across conditions)
SOURCE_INPUTS = {"optical_flow": frozenset({"camera"}), "tactile_slip": frozenset({"tactile"}),
                 "tactile_markers": frozenset({"tactile"}), "tactile_icp": frozenset({"tactile"}),
                 "dgml": frozenset({"camera", "tactile"})}


def _load(module: str, attr: str):
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError):
        return None


def dgml_predictors(checkpoints: list[Path]) -> tuple[dict[str, Predictor], list[str], dict[str, Path]]:
    """``{variant: predictor}`` from checkpoint files (first checkpoint of a variant wins)."""
    from eval.experiments.dgml_predictor import DGMLPredictor

    preds, notes, paths = {}, [], {}
    for path in checkpoints:
        p = DGMLPredictor(path)
        if p.variant in preds:
            notes.append(f"checkpoint {path} ignored: variant {p.variant!r} already given by {paths[p.variant]}")
            continue
        preds[p.variant], paths[p.variant] = p, path
    return preds, notes, paths


def _classical_factory(build, kind: str) -> Callable[[Sequence], object]:
    def make(seq: Sequence):
        return build(kind, dict(seq.meta.get("sensor", {})))

    return make


def classical_sources(kinds=CLASSICAL) -> tuple[dict[str, Source], list[str]]:
    """``{kind: Source}`` built per sequence from its ``meta["sensor"]`` by ``build_classical``."""
    build = _load("estimators.runner", "build_classical")
    if build is None:
        return {}, ["classical sources: estimators.runner.build_classical not available yet"]
    return {k: source_from_estimator(_classical_factory(build, k)) for k in kinds}, []


#: fallback when no calibrated gate model exists: per-step std 0.5 mm, 0.5 mm, 0.5 deg
UNCALIBRATED_VARIANCES = (0.25, 0.25, float(np.radians(0.5)) ** 2)
MAX_CALIBRATION_SEQUENCES = 8


def dgml_source(predictor: Predictor | None, checkpoint: Path | None, dataset
                ) -> tuple[dict[str, Source], list[str]]:
    """DGML as a tracking source: the run-time path ``estimators.dgml.DGMLEstimator`` (its
    default window emission and gate covariance) when it exists, else per-step measurements
    from the (cached) predictor with a gate model from the checkpoint / ``train`` split."""
    if predictor is None or checkpoint is None:
        return {}, ["source dgml: no DGML checkpoint given"]
    cls = _load("estimators.dgml", "DGMLEstimator")
    if cls is not None:
        est = cls.from_checkpoint(checkpoint)
        note = [] if getattr(est, "calibrated", True) else [
            f"dgml gate covariance: {checkpoint} is not calibrated (inhand calibrate); the "
            "estimator's residual-based default is used"]
        return {"dgml": source_from_estimator(lambda seq: est)}, note
    return _prediction_source(predictor, checkpoint, dataset)


def calibration_split(checkpoint: Path | None) -> str | None:
    """The split a checkpoint's gate covariance was fitted on (``calibration.split``), if any."""
    if checkpoint is None:
        return None
    from dgml.checkpoint import load_checkpoint

    cal = load_checkpoint(checkpoint).get("calibration")
    return str(cal.get("split")) if isinstance(cal, dict) and cal.get("split") else None


def _prediction_source(predictor: Predictor, checkpoint: Path, dataset) -> tuple[dict[str, Source], list[str]]:
    from eval.experiments import dgml_source as ds
    from fusion.gate_covariance import GateCovarianceModel

    model = ds.gate_model_from_checkpoint(checkpoint)
    note = []
    if model is None:
        train = dataset.manifest.get("splits", {}).get("train", [])
        if train:
            keep = np.linspace(0, len(train) - 1, min(len(train), MAX_CALIBRATION_SEQUENCES)).round()
            names = [train[int(i)] for i in sorted(set(keep))]
            model = ds.fit_gate_model(predictor, dataset, names)
            note = [f"dgml gate covariance: fitted on {len(names)} 'train' sequences (none in the checkpoint)"]
        else:
            model = GateCovarianceModel.constant(variances=UNCALIBRATED_VARIANCES)
            note = ["dgml gate covariance: UNCALIBRATED constant model (no model in the checkpoint, no "
                    "'train' split): DGML NEES/coverage are not meaningful"]
    return {"dgml": ds.prediction_source(predictor, model)}, note


def trackers() -> tuple[dict, list[str]]:
    """``{name: TrackFn}`` for the trackers in ``fusion.trackers`` (:mod:`eval.experiments.tracker_adapters`)."""
    adapters = _load("eval.experiments.tracker_adapters", "available_trackers")
    if adapters is None:
        return {}, ["trackers: fusion.trackers adapters not available"]
    return adapters()
