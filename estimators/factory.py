"""Build an :class:`fusion.api.InHandTracker` from a typed configuration.

Configuration objects are mapped onto plain constructors here and only here; names resolve
through the explicit dicts :data:`ESTIMATORS` and :data:`TRACKERS` (no class names from strings).
Tracker back-ends have exactly three names: ``graph`` (GTSAM iSAM2), ``ekf``, ``dead_reckoning``.
Example::

    cfg = InHandConfig(estimators=[EstimatorConfig(name="tactile_slip")],
                       tracker=TrackerConfig(backend="graph", robust="huber"))
    tracker = build(cfg, sensor=seq.meta["sensor"])
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Literal, Mapping

from pydantic import BaseModel, ConfigDict, Field

from estimators.errors import EstimatorError
from estimators.runner import Classical, build_classical
from fusion.api import InHandTracker
from fusion.health import GateMonitor
from fusion.protocols import Estimator
from fusion.trackers import DeadReckoning, EKFTracker, FactorGraphTracker, Tracker


class EstimatorConfig(BaseModel):
    """One estimator: a name from :data:`ESTIMATORS` and its config fields."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    params: dict[str, Any] = Field(default_factory=dict)


#: the tracker back-end names (the same in the CLI, the API and the experiments)
Backend = Literal["graph", "ekf", "dead_reckoning"]


class TrackerConfig(BaseModel):
    """Back-end settings (see :mod:`fusion.trackers`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backend: Backend = "graph"
    process_sigma: tuple[float, float, float] = (5.0, 5.0, 0.1)
    gate_chi2: float | None = Field(16.266, gt=0)
    robust: Literal["huber", "cauchy"] | None = None
    robust_k: float = Field(1.345, gt=0)
    lag: int | None = Field(None, ge=2)
    factorization: Literal["QR", "CHOLESKY"] = "QR"
    # graph only: loop closures to an exact start as unary factors (FactorGraphTracker, docs/speed.md):
    # the same estimates, a bounded cost per closure; False keeps the start a variable
    pin_start: bool = True
    # EKF clone slots must outnumber the longest measurement span, or measurements from an
    # evicted step are dropped as stale: DGML's windowed measurements span window - 1 = 19.
    slots: int = Field(24, ge=2)
    ekf_backend: Literal["numpy", "filterpy"] = "numpy"
    iterations: int = Field(1, ge=1)


class HealthConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    saturation_low: float = Field(0.02, ge=0, le=1)
    saturation_high: float = Field(0.98, ge=0, le=1)
    saturation_steps: int = Field(5, ge=1)
    failure_steps: int = Field(10, ge=1)


class InHandConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    estimators: list[EstimatorConfig] = Field(min_length=1)
    tracker: TrackerConfig = TrackerConfig()
    health: HealthConfig = HealthConfig()
    strict: bool = False
    # estimators in worker threads (fusion.parallel); deadline_s None = same output as sequential
    parallel: bool = False
    deadline_s: float | None = Field(None, ge=0)
    # with a contact-bound estimator (gel markers), mix in a track without it by the slip
    # probability (fusion.hypotheses); False: the single track of every estimator
    slip_track: bool = True


def _dgml(sensor: Mapping[str, Any], params: Mapping[str, Any]) -> Estimator:
    """DGML (torch) is imported only when asked for; ``params["checkpoint"]`` (a .pt file or a
    run directory, :func:`dgml.checkpoint.resolve_checkpoint`) loads a checkpoint, the other
    ``params`` go to the constructor. Its chained-error term comes from the calibration the
    sensor asks for when that entry was fitted on this checkpoint (same content digest,
    :func:`estimators.learned_chain.chain_for_checkpoint`: the shipped model on simulated
    sensors, ``sim.json``; ``dgml-ca`` with ``sim-learned.json``; a user's model with the file
    ``inhand calibrate`` wrote for it), with the blind-modality inflation recorded beside it
    (:func:`estimators.learned_chain.learned_for_checkpoint`); otherwise DGML keeps its
    per-window calibration and default inflation."""
    from dgml.checkpoint import resolve_checkpoint
    from estimators.dgml import DGMLEstimator
    from estimators.learned_chain import learned_for_checkpoint

    params = dict(params)
    if "checkpoint" in params:
        file = resolve_checkpoint(params.pop("checkpoint"))
        if "chain" not in params or "blind_inflation" not in params:
            learned = learned_for_checkpoint(sensor, checkpoint=file)
            params.setdefault("chain", learned.chain)
            if learned.blind_inflation is not None:  # recorded with this checkpoint's calibration
                params.setdefault("blind_inflation", learned.blind_inflation)
        return DGMLEstimator.from_checkpoint(file, **params)
    return DGMLEstimator(**params)


def _classical(kind: Classical) -> Callable[[Mapping[str, Any], Mapping[str, Any]], Estimator]:
    return lambda sensor, params: build_classical(kind, sensor, params)


#: estimator name -> builder(sensor meta, params)
ESTIMATORS: dict[str, Callable[[Mapping[str, Any], Mapping[str, Any]], Estimator]] = {
    "dgml": _dgml,
    "optical_flow": _classical("optical_flow"),
    "tactile_slip": _classical("tactile_slip"),
    "tactile_markers": _classical("tactile_markers"),
    "tactile_icp": _classical("tactile_icp"),
}


def tracker_settings(cfg: TrackerConfig) -> dict[str, Any]:
    """The constructor keywords of ``cfg.backend``'s tracker class."""
    if cfg.backend == "graph":
        return {"process_sigma": cfg.process_sigma, "gate_chi2": cfg.gate_chi2, "robust": cfg.robust,
                "robust_k": cfg.robust_k, "lag": cfg.lag, "factorization": cfg.factorization,
                "pin_start": cfg.pin_start}
    if cfg.backend == "ekf":
        return {"process_sigma": cfg.process_sigma, "gate_chi2": cfg.gate_chi2, "slots": cfg.slots,
                "backend": cfg.ekf_backend, "iterations": cfg.iterations}
    return {"process_sigma": cfg.process_sigma}


def build_tracker(cfg: TrackerConfig) -> Tracker:
    """The back-end named by ``cfg.backend`` with its settings."""
    cls = {"graph": FactorGraphTracker, "ekf": EKFTracker}.get(cfg.backend, DeadReckoning)
    return cls(**tracker_settings(cfg))


TRACKERS: dict[str, Callable[[TrackerConfig], Tracker]] = {
    "graph": build_tracker, "ekf": build_tracker, "dead_reckoning": build_tracker}


def build(cfg: InHandConfig | Mapping[str, Any], *, sensor: Mapping[str, Any] | None = None,
          registry: Mapping[str, Callable] | None = None,
          calibration: str | os.PathLike | None = None) -> InHandTracker:
    """An :class:`InHandTracker` for ``cfg`` (a config or its dict); ``sensor`` is the
    sequence's ``meta["sensor"]`` (best with its calibration made explicit,
    :func:`estimators.calibration.sensor_with_default`); ``calibration``: a calibration file
    (``inhand calibrate``, ``inhand calibrate-estimators``) every sensor section uses instead;
    ``registry`` adds or overrides estimator builders."""
    if calibration is not None:
        from estimators.calibration import load_models, sensor_with_default

        load_models(str(Path(calibration).resolve()))  # a bad file: one error naming it, first
        sensor = sensor_with_default({"sensor": dict(sensor or {})}, calibration=calibration)
    if not isinstance(cfg, InHandConfig):
        try:
            cfg = InHandConfig.model_validate(cfg)
        except ValueError as exc:
            raise EstimatorError(f"tracker config: {exc}") from None
    table = {**ESTIMATORS, **(registry or {})}
    ests = []
    for e in cfg.estimators:
        if e.name not in table:
            raise EstimatorError(f"tracker config: unknown estimator {e.name!r}; expected one of {sorted(table)}")
        ests.append(table[e.name](dict(sensor or {}), e.params))
    h = cfg.health
    monitor = GateMonitor(low=h.saturation_low, high=h.saturation_high, steps=h.saturation_steps,
                          failure_steps=h.failure_steps)
    return InHandTracker(estimators=ests, backend=TRACKERS[cfg.tracker.backend](cfg.tracker),
                         monitor=monitor, strict=cfg.strict, parallel=cfg.parallel,
                         deadline_s=cfg.deadline_s, slip_track=cfg.slip_track)
