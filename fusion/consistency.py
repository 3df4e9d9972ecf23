"""Consistency statistics: NEES, its chi-square acceptance interval, ellipse coverage.

A calibrated 3-DoF estimate has ``NEES = e^T C^-1 e ~ chi-square(3)`` (mean 3); the 95 % ellipse
``NEES <= chi2_3(0.95) = 7.815`` holds the truth 95 % of the time. Errors are taken in the tangent
space of the estimate, ``e = log(inv(estimate) . truth)`` for poses (the convention of every
covariance in this project), or as given for residual vectors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from fusion import se2
from fusion.errors import FusionError
from fusion.pose1 import inv3
from fusion.types import Measurement, derived


def true_motion(m: Measurement, truth: np.ndarray) -> np.ndarray:
    """(3,) mm/mm/rad: the true value of measurement ``m`` over its span, ``inv(truth_i0) .
    truth_i1``, on the trajectory ``truth`` (T, 3) (the motion since contact or the ground-truth
    pose changes)."""
    return se2.between(truth[m.i0], truth[m.i1])


def measurement_error(m: Measurement, truth: np.ndarray) -> np.ndarray:
    """(3,) tangent error ``log(inv(true) . mean)`` of ``m`` against :func:`true_motion` (the
    convention of every covariance here)."""
    return se2.log(se2.between(true_motion(m, truth), m.mean))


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


# --------------------------------------------------------------------------- chained errors
#: Measurement.extras keys of a source's chained-error model (estimators.chain_calibration):
#: per axis, the j-th hop of a source's chain has its variance scaled by ``a + 2 b j``
CHAIN_A = ("chain_a_x", "chain_a_y", "chain_a_theta")
CHAIN_B = ("chain_b_x", "chain_b_y", "chain_b_theta")
#: and the bias's persistence ``L`` in hops (absent: a bias that lasts the whole grasp)
CHAIN_L = ("chain_l_x", "chain_l_y", "chain_l_theta")
#: the least hop factor: errors that cancel along a chain (``b < 0``, finite ``L``) lower the
#: late hops' variance, never to nothing
CHAIN_FLOOR = 0.01
#: correlation of a source's chained errors with the other sources of its input group
SHARED_RHO = "shared_rho"
#: sources that read the same sensor image; their errors are correlated with each other
INPUT_GROUP = {"tactile_slip": "tactile", "tactile_icp": "tactile", "tactile_markers": "tactile"}
#: Measurement.extras key of a source's scale error (estimators.chain_calibration): the 1-sigma
#: share of its translations it misreads, one unknown factor for the whole grasp (the tactile
#: estimators read 0.1-0.4 % short on some objects, the same on every hop: docs/robustness.md
#: section 14); and the key under which a tracker records the variance it added for it (mm^2)
SCALE_SIGMA = "scale_sigma"
SCALE_VAR = "scale_var"
#: Measurement.extras keys of a learned source's motion term (estimators.chain_calibration):
#: per axis, its window's variance is ``s2 var + (k |motion|)^2``, ``motion`` the window's true
#: motion, which a tracker estimates from its belief over the window (docs/robustness.md
#: section 18): DGML under-reads fast turns while its gate covariance stays flat
MOTION_S2 = ("motion_s2_x", "motion_s2_y", "motion_s2_theta")
MOTION_K = ("motion_k_x", "motion_k_y", "motion_k_theta")
#: a measurement claiming more than this std (mm, mm, rad) says "cannot tell" (lost / blind)
UNINFORMATIVE_STD = (100.0, 100.0, 1.0)


def informative(m) -> bool:
    """False for a lost or blind measurement (its std above :data:`UNINFORMATIVE_STD`)."""
    (a, _, _), (_, b, _), (_, _, c) = m.covariance.tolist()   # scalar: runs per measurement
    return not (a > UNINFORMATIVE_STD[0] ** 2 or b > UNINFORMATIVE_STD[1] ** 2
                or c > UNINFORMATIVE_STD[2] ** 2)


def chain_factor(extras, hop: int) -> np.ndarray:
    """(3,) variance factors ``a + 2 b g_L(hop)`` of a measurement's chained-error model (ones
    when the measurement carries none); ``g_L(j) = L (1 - exp(-j / L))``, ``j`` for ``L = inf``;
    ``b < 0`` (with a finite ``L``): errors that cancel along the chain."""
    return np.array(chain_factors(extras, hop))


def chain_factors(extras, hop: int) -> tuple[float, float, float]:
    """:func:`chain_factor` as three floats, in scalar arithmetic (the trackers call it per
    measurement; :func:`persistence` is its array form)."""
    j = float(max(int(hop), 0))
    out = []
    for ka, kb, kl in zip(CHAIN_A, CHAIN_B, CHAIN_L):
        length = float(extras.get(kl, math.inf))
        g = -length * math.expm1(-j / length) if math.isfinite(length) else j
        out.append(max(float(extras.get(ka, 1.0)) + 2.0 * float(extras.get(kb, 0.0)) * g, CHAIN_FLOOR))
    return out[0], out[1], out[2]


def chained_covariance(cov: np.ndarray, factor, mean: np.ndarray, var: float) -> np.ndarray:
    """``S cov S + var w w^T`` (3, 3): ``S = diag(sqrt(factor))`` (per-axis variance factors,
    > 0) and the scale share ``var`` (mm^2, 0 for none) along the measured translation of
    ``mean`` (:func:`scale_covariance`). Scalar arithmetic, exactly symmetric for a symmetric
    ``cov``, SPD for an SPD one: a value :func:`fusion.types.derived` may carry unchecked."""
    sq = [math.sqrt(v) for v in factor]
    c = cov.tolist()
    out = [[c[i][j] * (sq[i] * sq[j]) for j in range(3)] for i in range(3)]
    x, y, th = mean.tolist()
    n2 = x * x + y * y
    if var > 0.0 and n2 > 0.0:
        n, ct, st = math.sqrt(n2), math.cos(th), math.sin(th)
        w = (ct * x / n + st * y / n, -st * x / n + ct * y / n)
        for i in range(2):
            for j in range(2):
                out[i][j] += var * (w[i] * w[j])
    return np.array(out)


def first_hop(m: Measurement) -> Measurement:
    """``m`` as the first hop of its source's chain claims it: covariance scaled by the chain
    model at hop 0 (``a``, :func:`chain_factor`) plus the hop's own share of a scale error
    (``sigma^2 |z|^2`` along ``z``, :func:`scale_covariance`, no motion before it),
    ``extras["scale_var"]`` set to that share. The chain's growth (``2 b g_L(j)``) and the scale
    error's cross term with the motion since contact model how hop errors add up along a chain;
    a test of one measurement against another over a common span involves no chain, so the
    robust step weighs its pair and innovation tests by this claim and fuses the chained one.
    ``a`` is fitted at 99 % coverage of each hop bin (:mod:`estimators.chain_calibration`), so the
    99.9 % gate weighs a claim honest in its tail. Scalar arithmetic: it runs per measurement."""
    if not informative(m):
        return m
    ex = m.extras
    f = [max(float(ex.get(k, 1.0)), CHAIN_FLOOR) for k in CHAIN_A]   # a + 2 b g_L(0) = a
    sigma = float(ex.get(SCALE_SIGMA, 0.0))
    if f == [1.0, 1.0, 1.0] and not sigma > 0.0:
        return m
    x, y, _ = m.mean.tolist()
    var = sigma * sigma * (x * x + y * y) if sigma > 0.0 else 0.0
    return derived(m, covariance=chained_covariance(m.covariance, f, m.mean, var),
                   extras={**ex, SCALE_VAR: var} if var > 0.0 else None)


def persistence(hop, length) -> np.ndarray:
    """``g_L(j) = L (1 - exp(-j / L))`` (broadcast): the summed correlation of a bias whose
    correlation decays as ``exp(-k / L)`` over ``k`` hops; ``j`` itself where ``L`` is inf."""
    j, length = np.asarray(hop, np.float64), np.asarray(length, np.float64)
    finite = np.isfinite(length)
    safe = np.where(finite, length, 1.0)
    return np.where(finite, -safe * np.expm1(-j / safe), j)


def chain_scaled(cov: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """``S cov S`` with ``S = diag(sqrt(factor))`` (per-axis variance factors)."""
    s = np.sqrt(np.asarray(factor, np.float64))
    return np.asarray(cov, np.float64) * np.outer(s, s)


# --------------------------------------------------------------------------- scale errors
def scale_variance(sigma: float, anchor: np.ndarray, mean: np.ndarray) -> float:
    """Variance (mm^2) a shared scale error of 1-sigma share ``sigma`` adds to one measurement
    ``mean`` (3,) from a step at ``anchor`` (3,) (its motion since contact, mm/mm/rad), so that
    a chain of independent factors claims what one factor shared by every hop gives the motion
    since contact, ``sigma^2 |D|^2`` along ``D`` (``D`` the translation since contact): the
    increment ``sigma^2 (|z|^2 + 2 max(t_a . R(theta_a) z, 0))`` from the anchor's ``t_a`` to
    ``t_a + R(theta_a) z``. Clipped at the hop's own share ``sigma^2 |z|^2`` where the motion
    turns back (a chain of independent factors cannot claim less than that)."""
    ax, ay, at = np.asarray(anchor, np.float64).tolist()
    zx, zy, _ = np.asarray(mean, np.float64).tolist()
    c, s = math.cos(at), math.sin(at)
    cross = ax * (c * zx - s * zy) + ay * (s * zx + c * zy)
    return float(sigma) ** 2 * (zx * zx + zy * zy + 2.0 * max(cross, 0.0))


def scale_covariance(mean: np.ndarray, var: float) -> np.ndarray:
    """(3, 3) tangent covariance of a translation error of variance ``var`` (mm^2) along the
    measured translation of ``mean`` (3,): ``z . exp(xi)`` moves the translation by
    ``R(theta_z) xi_xy``, so the direction is ``R(theta_z)^T u``; no rotation error. Scalar
    arithmetic (the robust step calls it per measurement), exactly symmetric."""
    x, y, th = (float(v) for v in mean)
    n = math.hypot(x, y)
    if n == 0.0 or not var > 0.0:
        return np.zeros((3, 3))
    c, s = math.cos(th), math.sin(th)
    ux, uy = x / n, y / n
    w0, w1 = c * ux + s * uy, -s * ux + c * uy
    v = float(var)
    off = v * (w0 * w1)
    return np.array([[v * (w0 * w0), off, 0.0], [off, v * (w1 * w1), 0.0], [0.0, 0.0, 0.0]])


# --------------------------------------------------------------------------- motion terms
def has_motion_term(m) -> bool:
    """True when ``m`` carries a motion term (:data:`MOTION_K`) and is informative."""
    return MOTION_K[0] in m.extras and informative(m)


def motion_scaled(m: Measurement, motion, motion_var) -> Measurement:
    """``m`` with the motion term of its extras applied: covariance ``S C S + diag(k^2 (motion^2
    + motion_var))``, ``S = diag(sqrt(s2))``; ``motion`` (3,) the best estimate of the true
    motion over ``m``'s span (mm, mm, rad, in ``m``'s anchor frame; the fit regressed on the
    true one), ``motion_var`` (3,) its variance, so an uncertain regressor widens the claim as
    the expected square does. Unchanged without a term. Scalar arithmetic (per measurement)."""
    if not has_motion_term(m):
        return m
    ex = m.extras
    s = [math.sqrt(max(float(ex.get(k, 1.0)), 0.0)) for k in MOTION_S2]
    k = [float(ex.get(key, 0.0)) for key in MOTION_K]
    c = m.covariance.tolist()
    cov = [[c[i][j] * (s[i] * s[j]) for j in range(3)] for i in range(3)]
    for i in range(3):
        cov[i][i] += k[i] * k[i] * (float(motion[i]) ** 2 + max(float(motion_var[i]), 0.0))
    return derived(m, covariance=np.array(cov))


def window_motion(z: np.ndarray, c: np.ndarray, belief: np.ndarray | None = None,
                  belief_cov: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Best estimate (3,) of a window's true motion and its variance (3,): the information
    mean of the measurement ``z`` (covariance ``c``) and, when given, the tracker's belief over
    the same span (``belief``, ``belief_cov``), both as vectors (windows turn < 30 deg, where
    the tangent and the vector difference agree to first order). Without a belief (a learned
    source alone, or its anchor no longer held) it is the measurement itself."""
    if belief is None or belief_cov is None:
        return np.asarray(z, np.float64), np.diag(c).copy()
    ic, ib = inv3(c), inv3(belief_cov + 1e-12 * np.eye(3))
    p = inv3(ic + ib)
    return p @ (ic @ z + ib @ belief), np.diag(p).copy()
