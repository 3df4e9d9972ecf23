"""Consistency statistics: NEES, its chi-square acceptance interval, ellipse coverage.

A calibrated 3-DoF estimate has ``NEES = e^T C^-1 e ~ chi-square(3)`` (mean 3); the 95 % ellipse
``NEES <= chi2_3(0.95) = 7.815`` holds the truth 95 % of the time. Errors are taken in the tangent
space of the estimate, ``e = log(inv(estimate) . truth)`` for poses (the convention of every
covariance in this project), or as given for residual vectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from fusion import se2
from fusion.errors import FusionError


def pose_errors(estimates: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Tangent errors (N, 3) ``log(inv(est) . truth)`` of poses (N, 3) mm/mm/rad."""
    return se2.log(se2.between(np.asarray(estimates, np.float64), np.asarray(truth, np.float64)))


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """Per-row NEES (N,) of errors (N, d) under covariances (N, d, d)."""
    e = np.asarray(errors, np.float64)
    c = np.asarray(covariances, np.float64)
    if e.ndim != 2 or c.shape != e.shape + (e.shape[1],):
        raise FusionError(f"nees: expected errors (N, d) and covariances (N, d, d), got {e.shape}, {c.shape}")
    return np.einsum("ni,ni->n", e, np.linalg.solve(c, e[..., None])[..., 0])


def nees_interval(n: int, *, dof: int = 3, level: float = 0.95) -> tuple[float, float]:
    """Two-sided acceptance interval of the *average* NEES over ``n`` independent samples."""
    if n < 1:
        raise FusionError(f"nees_interval: n must be >= 1, got {n}")
    lo, hi = stats.chi2.ppf([(1 - level) / 2, (1 + level) / 2], df=dof * n)
    return float(lo / n), float(hi / n)


def coverage(values: np.ndarray, *, dof: int = 3, level: float = 0.95) -> float:
    """Fraction of NEES values inside the ``level`` ellipse (should be close to ``level``)."""
    return float(np.mean(np.asarray(values) <= stats.chi2.ppf(level, df=dof)))


@dataclass(frozen=True)
class Consistency:
    """Summary: mean NEES, its interval for ``n`` samples, 95 % coverage, and a verdict."""

    n: int
    mean_nees: float
    interval: tuple[float, float]
    coverage95: float

    @property
    def consistent(self) -> bool:
        return self.interval[0] <= self.mean_nees <= self.interval[1]

    def to_dict(self) -> dict:
        return {"n": self.n, "mean_nees": self.mean_nees, "interval": list(self.interval),
                "coverage95": self.coverage95, "consistent": self.consistent}


def summarize(errors: np.ndarray, covariances: np.ndarray, *, level: float = 0.95) -> Consistency:
    """NEES summary of errors (N, d) under covariances (N, d, d).

    The interval assumes independent samples; errors along one trajectory are correlated, so
    treat it as a guide there, and pool over many sequences for a verdict.
    """
    v = nees(errors, covariances)
    d = np.asarray(errors).shape[1]
    return Consistency(n=len(v), mean_nees=float(np.mean(v)),
                       interval=nees_interval(len(v), dof=d, level=level),
                       coverage95=coverage(v, dof=d, level=0.95))
