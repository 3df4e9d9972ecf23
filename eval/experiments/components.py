"""The pieces the evaluation plugs in: DGML predictors from checkpoints, measurement sources
(classical estimators and DGML, built as ``track`` builds them) and trackers.

Each piece is imported lazily (torch and the classical estimators load only when a table needs
them); notes for the report say what a run lacks (no checkpoint, an uncalibrated one).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable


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


def _classical_factory(build, kind: str, calibration: Path | None = None) -> Callable[[Sequence], object]:
    from estimators.calibration import sensor_with_default

    def make(seq: Sequence):   # simulated data: the simulator's calibration (sim.json)
        return build(kind, sensor_with_default(seq.meta, calibration=calibration))

    return make


def classical_sources(kinds=CLASSICAL, *, calibration: Path | None = None
                      ) -> tuple[dict[str, Source], list[str]]:
    """``{kind: Source}`` built per sequence from its ``meta["sensor"]`` by ``build_classical``
    (``calibration``: a calibration file every sensor section uses instead of its default)."""
    from estimators.runner import build_classical as build

    return {k: source_from_estimator(_classical_factory(build, k, calibration)) for k in kinds}, []


def dgml_source(predictor: Predictor | None, checkpoint: Path | None, dataset=None
                ) -> tuple[dict[str, Source], list[str]]:
    """DGML as a tracking source: the run-time path ``estimators.dgml.DGMLEstimator`` (its
    default window emission and gate covariance), as ``inhand track`` runs it."""
    if predictor is None or checkpoint is None:
        return {}, ["source dgml: no DGML checkpoint given"]
    from estimators.dgml import DGMLEstimator

    est = DGMLEstimator.from_checkpoint(checkpoint)
    note = [] if est.calibrated else [
        f"dgml gate covariance: {checkpoint} is not calibrated (inhand calibrate); the "
        "estimator's residual-based default is used"]
    return {"dgml": source_from_estimator(lambda seq: _with_setting(est, checkpoint, seq))}, note


def _with_setting(est, checkpoint: Path, seq: Sequence):
    """``est`` with the blind inflation recorded for ``checkpoint`` in the calibration ``seq``'s
    sensor asks for (as the factory builds it, ``estimators.learned_chain``)."""
    from estimators.calibration import sensor_with_default
    from estimators.dgml import BLIND_INFLATION
    from estimators.learned_chain import learned_for_checkpoint

    blind = learned_for_checkpoint(sensor_with_default(seq.meta), checkpoint=checkpoint).blind_inflation
    est.set_blind_inflation(BLIND_INFLATION if blind is None else blind)
    return est


def calibration_split(checkpoint: Path | None) -> str | None:
    """The split a checkpoint's gate covariance was fitted on (``calibration.split``), if any."""
    if checkpoint is None:
        return None
    from dgml.checkpoint import load_checkpoint

    cal = load_checkpoint(checkpoint).get("calibration")
    return str(cal.get("split")) if isinstance(cal, dict) and cal.get("split") else None


def trackers() -> tuple[dict, list[str]]:
    """``{name: TrackFn}`` for the trackers in ``fusion.trackers`` (:mod:`eval.experiments.tracker_adapters`)."""
    from eval.experiments.tracker_adapters import available_trackers

    return available_trackers()
