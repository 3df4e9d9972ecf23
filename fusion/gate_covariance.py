"""Gate -> covariance: a calibrated map from DGML's gate values to a measurement covariance.

DGML's gate (paper Eq. 1-2) gives ``alpha`` (image) and ``beta = 1 - alpha`` (tactile), a
*relative* reliability without a teaching signal. This module turns it into an absolute 3x3
covariance of the pose-change measurement, fitted on held-out residuals.

Model, per axis k in (x, y, theta) and with ``l = logit(alpha / (alpha + beta))`` clipped to the
range seen in fitting (no extrapolation)::

    var_k(alpha, span) = s * max(f_k(l), floor_k) * span ** p_k
    cov = D R D,  D = diag(sqrt(var_k))

``f_k`` is either ``"logit_quadratic"`` (``log f_k = a + b l + c l^2``, a Gaussian variance
regression fitted by Fisher scoring), ``"binned"`` (per-quantile-bin variances, made monotone in
``l`` by isotonic regression in the better of the two directions, interpolated in log space) or
``"constant"`` (the gate ignored: the null model every gate law must beat).
``fit(kind="auto")`` fits all three on 75 % of the rows (of the ``groups``, e.g. sequences, when
given: rows of one sequence are correlated, so a row split flatters flexible laws) and keeps the
one with the higher held-out Gaussian log-likelihood (all kept in ``heldout_loglik``), then refits
it on all rows.
``p_k`` (variance growth with span, 1 = random walk) is fitted with the quadratic law and clipped
to [0, 2]. ``R`` is the correlation of the standardised residuals.

What it can capture: how the error level moves with the gate on data like the fitting data
(e.g. image noise -> alpha falls -> error rises), and the span growth.
What it cannot: the gate is relative, so *both modalities bad* (blur + slip, unknown textureless
object) leaves alpha unchanged and is invisible to it; neither can a confidently wrong network.
Two residual-statistics terms guard against that: ``floor_k`` (a fraction of the pooled
variance, estimated robustly from the median squared residual, so the gate can never claim more
than ``1 / floor_fraction`` times better than the typical measurement) and the global inflation ``s``, chosen so that the mean NEES on the fitting rows is 3 (the
chi-square(3) mean). Run-time inconsistency beyond that is the trackers' job (Mahalanobis gate and
health flags in :mod:`fusion.health`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fusion.errors import FusionError
from fusion.se2 import wrap_angle

FORMAT = "inhand.gate_covariance"
VERSION = 1
KINDS = ("logit_quadratic", "binned", "constant")
_EPS = 1e-6            # alpha clipped into [eps, 1 - eps] before the logit
_RIDGE = 1e-6          # keeps Fisher scoring well-posed when a regressor is constant
_CHI2_1_MEDIAN = 0.4549  # median of chi-square(1): median(r^2) / this estimates a variance robustly


def _logit(share: np.ndarray) -> np.ndarray:
    share = np.clip(share, _EPS, 1.0 - _EPS)
    return np.log(share) - np.log1p(-share)


def _share(alpha: np.ndarray, beta: np.ndarray | None) -> np.ndarray:
    """Image share ``alpha / (alpha + beta)``; equals alpha for DGML (beta = 1 - alpha) and 0.5
    for the paper's "without gate" model (alpha = beta = 1)."""
    alpha = np.asarray(alpha, dtype=np.float64)
    if beta is None:
        return alpha
    total = alpha + np.asarray(beta, dtype=np.float64)
    return np.where(total > 0, alpha / np.where(total > 0, total, 1.0), 0.5)


def _fit_log_variance(x: np.ndarray, r2: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Fisher scoring for ``r ~ N(0, exp(x @ w + offset))``; returns w. ``x`` (N, P)."""
    w = np.zeros(x.shape[1])
    w[0] = np.log(max(float(np.mean(r2 / np.exp(offset))), 1e-300))
    info = x.T @ x + _RIDGE * len(r2) * np.eye(x.shape[1])
    info[0, 0] -= _RIDGE * len(r2)  # leave the intercept free
    for _ in range(100):
        v = np.exp(np.clip(x @ w + offset, -700, 700))
        step = np.linalg.solve(info, x.T @ (r2 / v - 1.0))
        # Damped: a full scoring step overshoots when a few huge residuals dominate (heavy
        # tails on thousands of rows), and exp() then overflows; a bounded step converges.
        step = np.clip(np.nan_to_num(step, nan=0.0), -1.0, 1.0)
        w = w + step
        if np.max(np.abs(step)) < 1e-10:
            break
    return w


def _isotonic(y: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Pool-adjacent-violators: the non-decreasing fit of ``y`` minimising weighted SSE."""
    blocks: list[list[float]] = []  # [mean, weight, count]
    for yi, wi in zip(y, weight):
        blocks.append([float(yi), float(wi), 1])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            m2, w2, c2 = blocks.pop()
            m1, w1, c1 = blocks.pop()
            blocks.append([(m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2, c1 + c2])
    return np.concatenate([np.full(c, m) for m, _, c in blocks])


def _monotone(y: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """The better (weighted SSE) of the non-decreasing and non-increasing isotonic fits."""
    up, down = _isotonic(y, weight), -_isotonic(-y, weight)
    return up if np.sum(weight * (y - up) ** 2) <= np.sum(weight * (y - down) ** 2) else down


def _gauss_loglik(res: np.ndarray, covs: np.ndarray) -> float:
    """Mean Gaussian log-likelihood of residuals (N, 3) under covariances (N, 3, 3)."""
    chol = np.linalg.cholesky(covs)
    z = np.linalg.solve(chol, res[..., None])[..., 0]
    logdet = 2.0 * np.sum(np.log(np.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    return float(np.mean(-0.5 * (np.sum(z * z, -1) + logdet + 3.0 * np.log(2.0 * np.pi))))


@dataclass(frozen=True)
class GateCovarianceModel:
    """Calibrated gate -> covariance map (see the module docstring for the law).

    Plain tuples throughout so that the value is immutable and JSON-able (``to_dict``).
    ``coef``: per axis ``(a, b, c)`` of the quadratic law; ``knots`` / ``knot_log_var``: logit
    bin centres (K,) and per-knot log variances (K, 3) of the binned law; ``span_power`` (3,);
    ``floor`` (3,) mm^2, mm^2, rad^2 per unit span; ``correlation`` 3x3; ``inflation`` s;
    ``logit_range`` the clipping interval; ``heldout_loglik`` and ``n`` are fit diagnostics.
    """

    kind: str = "logit_quadratic"
    coef: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),) * 3
    knots: tuple[float, ...] = ()
    knot_log_var: tuple[tuple[float, float, float], ...] = ()
    span_power: tuple[float, float, float] = (1.0, 1.0, 1.0)
    floor: tuple[float, float, float] = (0.0, 0.0, 0.0)
    correlation: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                                                           (0.0, 0.0, 1.0))
    inflation: float = 1.0
    logit_range: tuple[float, float] = (-20.0, 20.0)
    heldout_loglik: dict[str, float] = field(default_factory=dict, compare=False)
    n: int = 0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise FusionError(f"GateCovarianceModel.kind: expected one of {KINDS}, got {self.kind!r}")
        if self.kind == "binned" and (len(self.knots) < 1 or len(self.knots) != len(self.knot_log_var)):
            raise FusionError("GateCovarianceModel.knots / knot_log_var: expected equal, non-zero lengths")
        if not (np.isfinite(self.inflation) and self.inflation > 0):
            raise FusionError(f"GateCovarianceModel.inflation: expected > 0, got {self.inflation}")
        if np.any(~np.isfinite(np.asarray(self.correlation))) or np.any(
                np.linalg.eigvalsh(np.asarray(self.correlation, dtype=float)) <= 0):
            raise FusionError("GateCovarianceModel.correlation: expected a 3x3 positive-definite matrix")

    # ------------------------------------------------------------------ evaluation
    def _base_log_var(self, l: np.ndarray) -> np.ndarray:
        """log f_k(l) for logits (N,), returns (N, 3)."""
        l = np.clip(l, *self.logit_range)
        if self.kind != "binned":   # quadratic law; "constant" has b = c = 0
            c = np.asarray(self.coef)
            return c[:, 0] + np.outer(l, c[:, 1]) + np.outer(l * l, c[:, 2])
        knots, lv = np.asarray(self.knots), np.asarray(self.knot_log_var)
        return np.stack([np.interp(l, knots, lv[:, k]) for k in range(3)], axis=-1)

    def covariances(self, *, alpha: np.ndarray, spans: np.ndarray,
                    beta: np.ndarray | None = None) -> np.ndarray:
        """Batched :meth:`covariance`: alpha (N,), spans (N,) -> (N, 3, 3)."""
        l = _logit(_share(alpha, beta))
        var = np.maximum(np.exp(self._base_log_var(l)), np.asarray(self.floor))
        var = self.inflation * var * np.asarray(spans, dtype=np.float64)[:, None] ** np.asarray(self.span_power)
        sd = np.sqrt(var)
        return sd[:, :, None] * np.asarray(self.correlation)[None] * sd[:, None, :]

    def covariance(self, *, alpha: float, beta: float, span: int) -> np.ndarray:
        """(3, 3) SPD covariance (mm^2, rad^2) of a DGML measurement over ``span`` >= 1 steps.

        Non-finite gate values give the largest covariance over the fitted logit range (the
        model's most pessimistic answer) rather than an exception: bad sensor content must not
        crash a tracker. ``span`` must be a positive integer (a programming error otherwise).
        """
        if not (np.isfinite(span) and span >= 1):
            raise FusionError(f"GateCovarianceModel.covariance: span must be >= 1, got {span}")
        if not (np.isfinite(alpha) and np.isfinite(beta)):
            grid = np.linspace(*self.logit_range, 33)
            covs = self.covariances(alpha=1.0 / (1.0 + np.exp(-grid)), spans=np.full(33, span))
            return covs[int(np.argmax(np.trace(covs, axis1=1, axis2=2)))]
        return self.covariances(alpha=np.array([alpha]), beta=np.array([beta]),
                                spans=np.array([span]))[0]

    def nees(self, *, alpha: np.ndarray, residuals: np.ndarray, spans: np.ndarray) -> np.ndarray:
        """Normalised estimation error squared per row (N,), chi-square(3) if calibrated."""
        res = _check_inputs(alpha, residuals, spans)[1]
        covs = self.covariances(alpha=alpha, spans=spans)
        return np.einsum("ni,nij,nj->n", res, np.linalg.inv(covs), res)

    def loglik(self, *, alpha: np.ndarray, residuals: np.ndarray, spans: np.ndarray) -> float:
        """Mean Gaussian log-likelihood of residuals (N, 3) under the model."""
        res = _check_inputs(alpha, residuals, spans)[1]
        return _gauss_loglik(res, self.covariances(alpha=alpha, spans=spans))

    def inflated(self, factor: float) -> "GateCovarianceModel":
        """A copy with the covariance multiplied by ``factor`` (e.g. from validation NEES)."""
        return replace(self, inflation=float(self.inflation * factor))

    # ------------------------------------------------------------------ fitting
    @classmethod
    def constant(cls, *, variances: tuple[float, float, float],
                 span_power: float = 1.0) -> "GateCovarianceModel":
        """A gate-independent model ``diag(variances) * span ** span_power`` (uncalibrated default)."""
        v = np.asarray(variances, dtype=np.float64)
        if v.shape != (3,) or np.any(~np.isfinite(v)) or np.any(v <= 0):
            raise FusionError(f"variances: expected 3 positive values (mm^2, mm^2, rad^2), got {variances}")
        return cls(coef=tuple((float(np.log(x)), 0.0, 0.0) for x in v),
                   span_power=(float(span_power),) * 3)

    @classmethod
    def fit(cls, *, alpha: np.ndarray, residuals: np.ndarray, spans: np.ndarray,
            kind: str = "auto", floor_fraction: float = 0.1, seed: int = 0,
            groups: np.ndarray | None = None) -> "GateCovarianceModel":
        """Fit on held-out DGML residuals.

        alpha (N,) gate values in [0, 1]; residuals (N, 3) = measured - true pose change
        (mm, mm, rad; the angle is wrapped here); spans (N,) steps >= 1. ``kind``: "auto"
        (pick by held-out log-likelihood) or one of :data:`KINDS`. ``groups`` (N,) optional
        labels (sequence ids): the held-out part is then whole groups.
        """
        alpha, res, spans = _check_inputs(alpha, residuals, spans)
        if kind not in KINDS + ("auto",):
            raise FusionError(f"kind: expected 'auto' or one of {KINDS}, got {kind!r}")
        if kind != "auto" or len(alpha) < 40:
            return _fit_kind(alpha, res, spans, "logit_quadratic" if kind == "auto" else kind,
                             floor_fraction)
        tr, te = _split(len(alpha), groups, seed)
        scores = {}
        for k in KINDS:
            m = _fit_kind(alpha[tr], res[tr], spans[tr], k, floor_fraction)
            scores[k] = m.loglik(alpha=alpha[te], residuals=res[te], spans=spans[te])
        best = max(scores, key=scores.get)
        return replace(_fit_kind(alpha, res, spans, best, floor_fraction), heldout_loglik=scores)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """Plain JSON-able values (stored inside DGML checkpoints)."""
        return {"format": FORMAT, "version": VERSION, "kind": self.kind,
                "coef": [list(map(float, c)) for c in self.coef],
                "knots": [float(k) for k in self.knots],
                "knot_log_var": [list(map(float, r)) for r in self.knot_log_var],
                "span_power": [float(p) for p in self.span_power],
                "floor": [float(f) for f in self.floor],
                "correlation": [list(map(float, r)) for r in self.correlation],
                "inflation": float(self.inflation),
                "logit_range": [float(x) for x in self.logit_range],
                "heldout_loglik": {k: float(v) for k, v in self.heldout_loglik.items()},
                "n": int(self.n)}

    @classmethod
    def from_dict(cls, d: dict) -> "GateCovarianceModel":
        """Inverse of :meth:`to_dict`; names the field on malformed input."""
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise FusionError(f"gate covariance model: expected a dict with format={FORMAT!r}")
        if d.get("version") != VERSION:
            raise FusionError(f"gate covariance model: unsupported version {d.get('version')!r}, "
                              f"expected {VERSION}")
        try:
            return cls(kind=str(d["kind"]), coef=_rows(d["coef"], 3, "coef"),
                       knots=tuple(float(k) for k in d["knots"]),
                       knot_log_var=_rows(d["knot_log_var"], None, "knot_log_var"),
                       span_power=tuple(_rows([d["span_power"]], 1, "span_power")[0]),
                       floor=tuple(_rows([d["floor"]], 1, "floor")[0]),
                       correlation=_rows(d["correlation"], 3, "correlation"),
                       inflation=float(d["inflation"]),
                       logit_range=tuple(float(x) for x in d["logit_range"]),
                       heldout_loglik={str(k): float(v) for k, v in d.get("heldout_loglik", {}).items()},
                       n=int(d.get("n", 0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise FusionError(f"gate covariance model: malformed field ({exc!r})") from None


def _split(n: int, groups: np.ndarray | None, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """75 / 25 split of row indices, by whole groups when ``groups`` (N,) is given."""
    rng = np.random.default_rng(seed)
    if groups is None:
        order = rng.permutation(n)
        return order[:int(0.75 * n)], order[int(0.75 * n):]
    groups = np.asarray(groups)
    if groups.shape != (n,):
        raise FusionError(f"gate covariance fit: groups must have shape ({n},), got {groups.shape}")
    labels = rng.permutation(np.unique(groups))
    if len(labels) < 2:
        raise FusionError("gate covariance fit: groups needs at least 2 distinct labels")
    test = np.isin(groups, labels[:max(1, len(labels) // 4)])
    return np.flatnonzero(~test), np.flatnonzero(test)


def _rows(value: Any, n_rows: int | None, name: str) -> tuple[tuple[float, float, float], ...]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0 and n_rows is None:
        return ()
    if arr.ndim != 2 or arr.shape[1] != 3 or (n_rows is not None and arr.shape[0] != n_rows) \
            or not np.all(np.isfinite(arr)):
        raise FusionError(f"gate covariance model: field {name!r} expected finite rows of 3 values, "
                          f"got shape {arr.shape}")
    return tuple(tuple(float(x) for x in r) for r in arr)


def _check_inputs(alpha: Any, residuals: Any, spans: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    alpha = np.asarray(alpha, dtype=np.float64)
    res = np.array(residuals, dtype=np.float64)
    spans = np.asarray(spans, dtype=np.float64)
    n = alpha.shape[0] if alpha.ndim == 1 else -1
    if n < 1 or res.shape != (n, 3) or spans.shape != (n,):
        raise FusionError(f"gate covariance fit: expected alpha (N,), residuals (N, 3), spans (N,); "
                          f"got {alpha.shape}, {res.shape}, {spans.shape}")
    for name, arr in (("alpha", alpha), ("residuals", res), ("spans", spans)):
        if not np.all(np.isfinite(arr)):
            raise FusionError(f"gate covariance fit: {name} must be finite")
    if np.any((alpha < 0) | (alpha > 1)):
        raise FusionError("gate covariance fit: alpha must lie in [0, 1]")
    if np.any(spans < 1):
        raise FusionError("gate covariance fit: spans must be >= 1 step")
    res[:, 2] = wrap_angle(res[:, 2])
    return alpha, res, spans


def _fit_kind(alpha: np.ndarray, res: np.ndarray, spans: np.ndarray, kind: str,
              floor_fraction: float) -> GateCovarianceModel:
    """Fit one law on all given rows: variances, span power, floor, correlation, inflation."""
    l = _logit(alpha)
    lo, hi = float(np.min(l)), float(np.max(l))
    ls = np.log(spans)
    gate_varies, span_varies = kind != "constant" and np.std(l) > 1e-3, np.std(ls) > 1e-6
    cols = [np.ones_like(l)] + ([l, l * l] if gate_varies else []) + ([ls] if span_varies else [])
    x = np.stack(cols, axis=1)
    coef, power = [], []
    for k in range(3):
        r2 = res[:, k] ** 2 + 1e-300
        w = _fit_log_variance(x, r2, np.zeros_like(l) if span_varies else ls)
        p = float(np.clip(w[-1], 0.0, 2.0)) if span_varies else 1.0
        if span_varies and p != w[-1]:  # clipped: refit the gate terms with the span law fixed
            w = np.append(_fit_log_variance(x[:, :-1], r2, p * ls), p)
        coef.append((float(w[0]), float(w[1]) if gate_varies else 0.0, float(w[2]) if gate_varies else 0.0))
        power.append(p)
    r2n = res ** 2 / spans[:, None] ** np.asarray(power)   # span-normalised squared residuals
    floor = tuple(float(floor_fraction * np.median(r2n[:, k]) / _CHI2_1_MEDIAN) for k in range(3))
    knots: tuple = ()
    knot_lv: tuple = ()
    if kind == "binned":
        knots, knot_lv = _bins(l, r2n)
    model = GateCovarianceModel(kind=kind, coef=tuple(coef), knots=knots, knot_log_var=knot_lv,
                                span_power=tuple(power), floor=floor,
                                logit_range=(lo, hi) if hi > lo else (lo - 1.0, lo + 1.0), n=len(l))
    sd = np.sqrt(np.diagonal(model.covariances(alpha=alpha, spans=spans), axis1=1, axis2=2))
    corr = _correlation(res / sd)
    corr = 0.95 * corr + 0.05 * np.eye(3)  # shrink towards identity: keeps R well-conditioned
    model = replace(model, correlation=tuple(tuple(float(c) for c in r) for r in corr))
    # Inflation: mean NEES on the fitting rows = 3 (chi-square(3) mean).
    return replace(model, inflation=float(np.mean(model.nees(alpha=alpha, residuals=res, spans=spans)) / 3.0))


def _correlation(z: np.ndarray) -> np.ndarray:
    """Correlation (3, 3) of standardised residuals ``z`` (N, 3); identity where it is undefined
    (too few finite rows, or a channel without spread, e.g. a variant that never moves in it)."""
    z = z[np.all(np.isfinite(z), axis=1)]
    if len(z) <= 3 or np.any(np.std(z, axis=0) < 1e-12):
        return np.eye(3)
    corr = np.corrcoef(z.T)
    return corr if np.all(np.isfinite(corr)) else np.eye(3)


def _bins(l: np.ndarray, r2n: np.ndarray) -> tuple[tuple, tuple]:
    """Quantile bins in logit, per-bin mean squared residual, monotone in log space."""
    n_bins = int(np.clip(len(l) // 50, 1, 10))
    edges = np.unique(np.quantile(l, np.linspace(0, 1, n_bins + 1)))
    idx = np.clip(np.searchsorted(edges, l, side="right") - 1, 0, max(len(edges) - 2, 0))
    centres, lv, counts = [], [], []
    for b in np.unique(idx):
        sel = idx == b
        centres.append(float(np.median(l[sel])))
        lv.append(np.log(np.mean(r2n[sel], axis=0) + 1e-300))
        counts.append(float(np.sum(sel)))
    lv_arr, w = np.asarray(lv), np.asarray(counts)
    mono = np.stack([_monotone(lv_arr[:, k], w) for k in range(3)], axis=1)
    return tuple(centres), tuple(tuple(float(v) for v in r) for r in mono)
