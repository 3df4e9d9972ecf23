"""Calibrated covariances of the classical estimators: a small model of their quality signals,
fitted on held-out residuals, on top of a physical floor from the sensor.

Every classical estimator computes a Gauss-Newton covariance ``C`` of its own fit. That is a
claim, and on real gel it is far too small (a marker tracker claimed 0.01 mm per step). Here
each axis ``a`` (x, y, theta) gets a scale from the measurement's quality signals ``q_k``
(inlier share, texture SNR, residual ratio, span, ...):

    log s_a^2 = b_a0 + sum_k b_ak log(q_k)               (log-variance regression)
    C_cal     = S C S + diag(floor^2),   S = diag(s)

``fit`` estimates ``b`` from normalised residuals ``z_a = e_a^2 / C_aa`` on held-out data:
``log z_a`` regressed on ``[1, log q]``; since ``E[log chi2_1] = psi(1/2) + log 2 = -1.270``,
the intercept is shifted by 1.270 so that ``E[z / s^2] = 1``. The floor is physical, not
fitted: translation ``floor_px x mm_per_px`` (nothing claims sub-pixel certainty: the estimators
match pixels, JPEG blocks and marker blobs, not sub-pixel edges) and rotation that floor over
the field's radius; on marker gels also a share of the marker spacing (a marker centroid is
known to a fraction of its pitch, not better). NEES and 95 % coverage on a held-out split are
what :func:`consistency` reports. Models serialise to JSON (:meth:`CovarianceModel.to_dict`);
the shipped defaults live in ``estimators/calibration/*.json`` (package data).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from estimators.chain_calibration import ChainTerm
from estimators.errors import EstimatorError
from estimators.keyframe import LOST_STD
from fusion.types import Measurement

LOG_CHI2_1 = -1.2703628454614782  # E[log chi2_1] = digamma(1/2) + log 2
AXES = ("x", "y", "theta")
CHI2_3_95 = 7.814727903251178
#: the covariance of a withheld measurement (std mm, mm, rad): the estimators' "cannot tell"
WITHHELD_STD = LOST_STD
#: health flag of a withheld measurement: the fit itself is not to be trusted
WITHHELD_FLAG = "lost"


@dataclass(frozen=True)
class CovarianceModel:
    """Per-axis log-variance scale on quality signals plus a physical floor.

    ``estimator``: the estimator's name. ``signals``: names of ``Measurement.extras`` used as
    regressors (``log(max(value, 1e-6))``; ``"span"`` is ``i1 - i0``). ``coef``: 3 rows (x, y,
    theta) of ``1 + len(signals)`` numbers. ``floor_px``: translation floor in pixels of the
    sensor; ``marker_floor``: share of the marker spacing (0 without markers). ``flag_inflation``:
    variance factor for a measurement that carries a non-blinding health flag. ``fitted_on``:
    where the numbers came from (free text, for the record). ``withhold_below``: pairs
    ``(signal, value)``: a healthy measurement whose signal is below the value is withheld
    (covariance :data:`WITHHELD_STD`, flag :data:`WITHHELD_FLAG`): on the fit split, such
    measurements were confidently wrong (:func:`fit_withhold`). ``chain``: the source's chained
    error model (:mod:`estimators.chain_calibration`), passed on in every measurement's extras.
    ``checkpoint_sha256`` / ``checkpoint_name``: for a learned estimator (DGML), the content
    digest and the name of the checkpoint its chain term was fitted on (:func:`checkpoint_digest`;
    "" for the classical estimators): the term is attached only to that checkpoint
    (:func:`estimators.learned_chain.chain_for_checkpoint`).
    """

    estimator: str
    signals: tuple[str, ...] = ()
    coef: tuple[tuple[float, ...], ...] = ((0.0,), (0.0,), (0.0,))
    floor_px: float = 1.0
    marker_floor: float = 0.0
    flag_inflation: float = 9.0
    fitted_on: str = "not fitted: the estimator's own covariance"
    withhold_below: tuple[tuple[str, float], ...] = ()
    chain: ChainTerm | None = None
    checkpoint_sha256: str = ""
    checkpoint_name: str = ""

    def __post_init__(self) -> None:
        coef = tuple(tuple(float(c) for c in row) for row in self.coef)
        if len(coef) != 3 or any(len(r) != 1 + len(self.signals) for r in coef):
            raise EstimatorError(f"CovarianceModel({self.estimator}).coef: expected 3 rows of "
                                 f"{1 + len(self.signals)} numbers, got {coef}")
        if not all(math.isfinite(c) for r in coef for c in r):
            raise EstimatorError(f"CovarianceModel({self.estimator}).coef: values must be finite")
        if self.floor_px < 0 or self.marker_floor < 0 or self.flag_inflation < 1:
            raise EstimatorError(f"CovarianceModel({self.estimator}): floor_px and marker_floor "
                                 f"must be >= 0 and flag_inflation >= 1")
        object.__setattr__(self, "coef", coef)
        object.__setattr__(self, "signals", tuple(str(s) for s in self.signals))
        raw: Any = self.withhold_below
        items = list(raw.items()) if isinstance(raw, Mapping) else list(raw)
        try:
            pairs = tuple((str(k), float(v)) for k, v in items)
        except (TypeError, ValueError):
            raise EstimatorError(f"CovarianceModel({self.estimator}).withhold_below: expected "
                                 f"{{signal: value}}, got {self.withhold_below!r}") from None
        object.__setattr__(self, "withhold_below", pairs)
        if isinstance(self.chain, Mapping):
            object.__setattr__(self, "chain", ChainTerm.from_dict(self.chain))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["signals"], d["coef"] = list(self.signals), [list(r) for r in self.coef]
        d["withhold_below"] = dict(self.withhold_below)
        d["chain"] = None if self.chain is None else self.chain.to_dict()
        for key in ("checkpoint_sha256", "checkpoint_name"):  # classical models: not written
            if not d[key]:
                del d[key]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CovarianceModel":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown or "estimator" not in d:
            raise EstimatorError(f"CovarianceModel: unknown field(s) {unknown} or no 'estimator' "
                                 f"(expected fields {sorted(names)})")
        return cls(**{**d, "signals": tuple(d.get("signals", ())),
                      "coef": tuple(tuple(r) for r in d.get("coef", ((0.0,),) * 3))})

    def scale(self, signals: Mapping[str, float]) -> np.ndarray:
        """(3,) standard-deviation scales ``s`` for one measurement's signals."""
        x = regressors([signals], self.signals)[0]
        return np.exp(0.5 * np.asarray(self.coef) @ x)


def regressors(rows: Sequence[Mapping[str, float]], names: Sequence[str]) -> np.ndarray:
    """(N, 1 + K) design matrix ``[1, log q_1, ...]`` of signal dicts (missing: 1e-6)."""
    out = np.ones((len(rows), 1 + len(names)))
    for i, r in enumerate(rows):
        for k, n in enumerate(names):
            v = float(r.get(n, 0.0))
            out[i, 1 + k] = math.log(max(v if math.isfinite(v) else 0.0, 1e-6))
    return out


@dataclass(frozen=True)
class Floor:
    """Physical floor of one sensor: (3,) standard deviations (mm, mm, rad)."""

    std: tuple[float, float, float]

    @classmethod
    def from_sensor(cls, *, mm_per_px: float, radius_mm: float, floor_px: float,
                    marker_spacing_mm: float = 0.0, marker_floor: float = 0.0) -> "Floor":
        t = max(floor_px * mm_per_px, marker_floor * marker_spacing_mm)
        return cls(std=(t, t, t / max(radius_mm, 1e-6)))


def calibrate(meas: Measurement, model: CovarianceModel, floor: Floor, *,
              healthy: bool) -> Measurement:
    """``meas`` with the calibrated covariance: scaled by the model when ``healthy`` (the lost
    covariance of an unhealthy step is already "cannot tell"), inflated by ``flag_inflation``
    when it carries health flags, plus the floor; withheld (``model.withhold_below``) when a
    quality signal says the fit cannot be trusted. Extras gain ``floor_mm`` and the model's
    chain terms."""
    cov = np.asarray(meas.covariance)
    if healthy and withheld(meas, model):
        healthy, cov = False, np.diag(np.square(WITHHELD_STD))
        meas = dataclasses.replace(meas, health=tuple(dict.fromkeys(meas.health + (WITHHELD_FLAG,))))
    if healthy:
        sig = dict(meas.extras, span=float(meas.i1 - meas.i0))
        s = model.scale(sig)
        cov = cov * np.outer(s, s)
        if meas.health:
            cov = cov * model.flag_inflation
    cov = cov + np.diag(np.square(floor.std))
    extras = dict(meas.extras, floor_mm=float(floor.std[0]))
    if model.chain is not None:
        extras.update(model.chain.extras())
    return dataclasses.replace(meas, covariance=0.5 * (cov + cov.T), extras=extras)


def withheld(meas: Measurement, model: CovarianceModel) -> bool:
    """True when one of ``model.withhold_below``'s signals of ``meas`` is below its value."""
    return any(float(meas.extras.get(k, math.inf)) < v for k, v in model.withhold_below)


def fit_withhold(values: np.ndarray, nees: np.ndarray, *, limit: float = 30.0, window: int = 15,
                 lowest: float = 0.2) -> float | None:
    """The value of one quality signal below which measurements are confidently wrong: sorted
    by the signal, the centre of the last run of ``window`` neighbours whose median NEES exceeds
    ``limit`` (10x the chi-square(3) mean), searched in the ``lowest`` share of the values; None
    when there is no such run (nothing to withhold). ``values``, ``nees``: (N,) per measurement
    of the fit split (its calibrated NEES)."""
    v, n = np.asarray(values, float), np.asarray(nees, float)
    order = np.argsort(v)
    v, n = v[order], n[order]
    stop = max(window, int(lowest * len(v)))
    last = None
    for k in range(0, min(stop, len(v) - window + 1)):
        if np.median(n[k:k + window]) > limit:
            last = k + window // 2 + 1
    if last is None or last >= len(v):
        return None
    return float(0.5 * (v[last - 1] + v[last]))


def fit(residuals: np.ndarray, variances: np.ndarray, signals: Sequence[Mapping[str, float]], *,
        names: Sequence[str], estimator: str, ridge: float = 1e-3, **fields) -> CovarianceModel:
    """Fit the log-variance model: ``residuals`` (N, 3) tangent errors, ``variances`` (N, 3)
    the estimator's own variances (diagonal of its covariance, floor not included), ``signals``
    N dicts of quality signals. ``fields``: other :class:`CovarianceModel` fields."""
    e, v = np.asarray(residuals, float), np.asarray(variances, float)
    if e.shape != v.shape or e.ndim != 2 or e.shape[1] != 3 or len(signals) != len(e):
        raise EstimatorError(f"fit: residuals {e.shape} and variances {v.shape} must be (N, 3) "
                             f"with N signal dicts (got {len(signals)})")
    if len(e) < 2 * (1 + len(names)):
        raise EstimatorError(f"fit({estimator}): {len(e)} residuals for {1 + len(names)} "
                             f"coefficients per axis")
    x = regressors(signals, names)
    z = np.log(np.maximum(e**2 / np.maximum(v, 1e-18), 1e-12))
    reg = ridge * np.eye(x.shape[1])
    reg[0, 0] = 0.0
    coef = np.linalg.solve(x.T @ x + reg * len(x), x.T @ z).T  # (3, 1 + K)
    coef[:, 0] -= LOG_CHI2_1
    return CovarianceModel(estimator=estimator, signals=tuple(names),
                           coef=tuple(tuple(r) for r in coef), **fields)


def consistency(residuals: np.ndarray, covariances: np.ndarray) -> dict[str, float]:
    """NEES (mean squared Mahalanobis error, 3 expected), its median, and the share inside the
    95 % chi-square(3) ellipsoid, of (N, 3) errors under (N, 3, 3) covariances."""
    e, c = np.asarray(residuals, float), np.asarray(covariances, float)
    if len(e) == 0:
        return {"nees": float("nan"), "nees_median": float("nan"), "coverage95": float("nan"), "n": 0}
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(c, e[..., None])[..., 0])
    return {"nees": float(d2.mean()), "nees_median": float(np.median(d2)),
            "coverage95": float(np.mean(d2 <= CHI2_3_95)), "n": int(len(d2))}


def is_calibration_path(name: str) -> bool:
    """Whether ``name`` is a path to a calibration file (it ends in ``.json`` or contains a path
    separator) rather than the name of a shipped one."""
    return name.endswith(".json") or "/" in name or "\\" in name


def shipped_calibration(name: str) -> Any:
    """The shipped file ``estimators/calibration/<name>.json`` (an importlib.resources
    Traversable; it may not exist)."""
    return resources.files("estimators") / "calibration" / f"{name}.json"


def load_models(name: str) -> dict[str, CovarianceModel]:
    """The calibration ``name`` names: a shipped one, ``estimators/calibration/<name>.json``
    (``"sim"`` or ``"gelsight"``), or a path to a calibration file (``name`` ends in ``.json``
    or contains a path separator; written by ``inhand calibrate-estimators``): estimator name
    -> model."""
    if is_calibration_path(name):
        try:
            text = Path(name).read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise EstimatorError(f"{name}: covariance_calibration file cannot be read "
                                 f"({getattr(exc, 'strerror', None) or exc}); expected a "
                                 f"calibration JSON ({{'models': {{estimator: model}}}})") from None
        where = f"{name} (covariance_calibration)"
        try:
            return models_from_json(text, where=where)
        except EstimatorError as exc:  # a model's own check: say which file it came from
            raise EstimatorError(str(exc) if where in str(exc) else f"{where}: {exc}") from None
    try:
        text = shipped_calibration(name).read_text()
    except (FileNotFoundError, OSError):
        raise EstimatorError(f"no shipped calibration {name!r} (estimators/calibration/{name}.json)") from None
    return models_from_json(text, where=f"estimators/calibration/{name}.json")


def models_from_json(text: str, *, where: str) -> dict[str, CovarianceModel]:
    """Parse a calibration file's text: ``{"models": {estimator: model dict}, ...}``."""
    try:
        data = json.loads(text)
        return {k: CovarianceModel.from_dict(v) for k, v in data["models"].items()}
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise EstimatorError(f"{where}: expected {{'models': {{estimator: model}}}}: {exc}") from None


def models_to_json(models: Mapping[str, CovarianceModel], **record) -> str:
    """The text of a calibration file (``record``: e.g. the NEES / coverage measured; NaN, as
    for an estimator with no healthy step, is written as null)."""
    return json.dumps(_finite({**record, "models": {k: m.to_dict() for k, m in models.items()}}), indent=1)


def _finite(value):
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def resolve(calibration, estimator: str) -> CovarianceModel:
    """A model for ``estimator`` from ``calibration``: a :class:`CovarianceModel`, a shipped
    name (``"sim"``, ``"gelsight"``), a dict of models, or None (uncalibrated, floor only)."""
    if calibration is None:
        return CovarianceModel(estimator=estimator)
    if isinstance(calibration, CovarianceModel):
        return calibration
    models = load_models(calibration) if isinstance(calibration, str) else calibration
    return models.get(estimator, CovarianceModel(estimator=estimator))


def default_for(section: Mapping[str, Any]) -> str:
    """The shipped calibration a sensor section asks for: its ``covariance_calibration`` field
    (``"sim"`` or ``"gelsight"``), else ``"gelsight"``: a sensor nobody declared is treated as
    a real one, with the one-pixel floor (the simulator's gel is far easier than real gel, and
    its calibration's 0.01 px floor would make a real sensor claim sub-pixel certainty)."""
    return str(section.get("covariance_calibration", "gelsight"))


def sensor_with_default(meta: Mapping[str, Any], *, calibration: Any = None) -> dict[str, Any]:
    """``meta["sensor"]`` of a stored sequence with each section's calibration made explicit.
    ``calibration`` (a calibration file, ``inhand calibrate-estimators``): every section uses it
    (as an absolute path, never taken for a shipped name). Otherwise the shipped default: a
    section that declares ``covariance_calibration`` keeps it; on a simulated
    sequence (``meta["source"] == "sim"``) the others get ``"sim"``, elsewhere they keep the
    :func:`default_for` rule (``"gelsight"``). Why: with the 1-px floor the simulator's
    estimators claim 10-100x their per-step error (NEES 0.01-1, fused coverage 1.00 in the
    fault matrix), and a too-wide classical input lets a confidently wrong one (DGML blind to
    rotation on a long grasp) pull the fused pose; ``sim.json`` was fitted on the simulator's
    train split and is checked on the unknown objects (docs/robustness.md)."""
    sensor = {k: (dict(v) if isinstance(v, Mapping) else v)
              for k, v in dict(meta.get("sensor", {})).items()}
    for v in sensor.values():
        if isinstance(v, dict) and calibration is not None:
            v["covariance_calibration"] = str(Path(calibration).resolve())
        elif isinstance(v, dict) and meta.get("source") == "sim":
            v.setdefault("covariance_calibration", "sim")
    return sensor


def learned_model(sensor: Mapping[str, Any], name: str = "dgml") -> tuple[str, CovarianceModel | None]:
    """The calibration a sensor asks for (``meta["sensor"]`` with its calibration made explicit,
    :func:`sensor_with_default`: the tactile section's, else the camera's) and the entry of the
    learned estimator ``name`` in it (None: no such entry or no section). A calibration file that
    cannot be read is an :class:`EstimatorError` naming it."""
    section = sensor.get("tactile") or sensor.get("camera")
    if not isinstance(section, Mapping):
        return "", None
    name_or_path = default_for(section)
    return name_or_path, load_models(name_or_path).get(name)


def learned_chain(meta: Mapping, name: str = "dgml") -> ChainTerm | None:
    """The chain term stored for learned estimator ``name`` in the calibration a stored
    sequence's sensor asks for, or None, *as stored*, whichever checkpoint it was fitted on:
    estimators get it only through
    :func:`estimators.learned_chain.chain_for_checkpoint`, which checks that."""
    try:
        model = learned_model(sensor_with_default(meta), name)[1]
    except EstimatorError:
        return None
    return None if model is None else model.chain
