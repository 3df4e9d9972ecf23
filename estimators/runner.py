"""Build the classical estimators from a sensor description and run one over a sequence.

``build_classical`` is the one place where typed configurations meet constructors; ``run``
streams frames through any :class:`fusion.protocols.Estimator` and chains its measurements
(dead reckoning from each measurement's reference step) so they compare with ground truth.
"""

from __future__ import annotations

from typing import Any, Literal, Mapping

import numpy as np
from pydantic import BaseModel

from estimators.errors import EstimatorError
from estimators.flow import OpticalFlowConfig, OpticalFlowEstimator
from estimators.tactile_icp import TactileICPConfig, TactileICPEstimator
from estimators.tactile_slip import TactileSlipConfig, TactileSlipEstimator
from fusion import se2
from fusion.consistency import measurement_error
from fusion.protocols import Estimator, Frame
from fusion.types import Measurement

Classical = Literal["optical_flow", "tactile_slip", "tactile_markers", "tactile_icp"]
CLASSICAL: tuple[str, ...] = ("optical_flow", "tactile_slip", "tactile_markers", "tactile_icp")


def build_classical(kind: Classical, sensor: Mapping[str, Any],
                    overrides: Mapping[str, Any] | None = None, *,
                    calibration: Any = "default") -> Estimator:
    """A classical estimator for ``meta["sensor"]`` with config fields ``overrides`` and a
    covariance ``calibration`` (see :func:`estimators.calibration.resolve`; None: uncalibrated)."""
    over = dict(overrides or {})
    try:
        if kind == "optical_flow":
            return OpticalFlowEstimator(camera=dict(_section(sensor, "camera")),
                                        config=OpticalFlowConfig(**over), calibration=calibration)
        if kind in ("tactile_slip", "tactile_markers"):
            over.setdefault("method", "imprint" if kind == "tactile_slip" else "markers")
            return TactileSlipEstimator(tactile=dict(_section(sensor, "tactile")),
                                        config=TactileSlipConfig(**over), calibration=calibration)
        if kind == "tactile_icp":
            return TactileICPEstimator(tactile=dict(_section(sensor, "tactile")),
                                       config=TactileICPConfig(**over), calibration=calibration)
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        raise EstimatorError(f"{kind} config: {exc}") from None
    raise EstimatorError(f"unknown classical estimator {kind!r}; expected one of {CLASSICAL}")


def config_fields(kind: Classical) -> frozenset[str]:
    """The config field names of the classical estimator ``kind``."""
    configs: dict[str, type[BaseModel]] = {
        "optical_flow": OpticalFlowConfig, "tactile_slip": TactileSlipConfig,
        "tactile_markers": TactileSlipConfig, "tactile_icp": TactileICPConfig}
    cls = configs.get(kind)
    if cls is None:
        raise EstimatorError(f"unknown classical estimator {kind!r}; expected one of {CLASSICAL}")
    return frozenset(cls.model_fields)


def _section(sensor: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    if key not in sensor:
        raise EstimatorError(f"meta['sensor'] has no {key!r} section (has {sorted(sensor)})")
    return sensor[key]


def run(estimator: Estimator, *, stamps: np.ndarray, camera: np.ndarray | None = None,
        tactile: np.ndarray | None = None) -> tuple[np.ndarray, list[Measurement]]:
    """Stream (T,) stamps and (T, ...) frames through ``estimator``.

    Returns the chained pose changes (T, 3) (mm, mm, rad; row 0 zero; a step without a
    measurement keeps the previous pose) and the measurements in order.
    """
    def frame(t: int) -> Frame:
        return Frame(index=t, stamp=float(stamps[t]),
                     camera=None if camera is None else camera[t],
                     tactile=None if tactile is None else tactile[t])

    n = len(stamps)
    poses = np.zeros((n, 3))
    out: list[Measurement] = []
    estimator.reset(first_frame=frame(0))
    for t in range(1, n):
        m = estimator.update(frame=frame(t))
        if m is None:
            poses[t] = poses[t - 1]
            continue
        poses[t] = se2.compose(poses[m.i0], m.mean)
        out.append(m)
    return poses, out


def normalised_errors(measurements: list[Measurement], truth: np.ndarray) -> np.ndarray:
    """(M,) squared Mahalanobis errors of measurements against ``between(gt[i0], gt[i1])``;
    chi-square with 3 degrees of freedom when the covariances are right."""
    errs = []
    for m in measurements:
        e = measurement_error(m, truth)
        errs.append(float(e @ np.linalg.solve(m.covariance, e)))
    return np.asarray(errs)
