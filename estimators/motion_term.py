"""A learned source's motion term: a window's error grows with the motion in it.

DGML reads fast turns short (its windows of 15-30 deg turn about 0.7 of the truth on held-out
objects) while the covariance its gate gives stays flat, about 2.4 deg, whatever the motion:
under-confident for still windows (rotation NEES 0.07), over-confident for fast ones (5.9;
docs/robustness.md section 11). The motion term replaces, per axis ``a`` (x, y, theta),

    var_a = s2_a C_aa + k_a^2 motion_a^2

(``S C S + diag(...)`` with ``S = diag(sqrt(s2))``), ``motion`` the window's *true* motion:
fitted by maximum likelihood on held-out windows of known objects, where the truth is known, and
applied by a tracker with its estimate of the window's motion (its belief over the window with
the window itself, :func:`fusion.consistency.window_motion`), the regressor's variance included.
DGML's own reading is no regressor: it is the shrunk quantity (a fit on it gave k = 0 on one
sample and 0.38 on another, section 11). The term travels with the source's chain term
(:class:`estimators.chain_calibration.ChainTerm`): ``python -m eval.pipelines.calibrate_chain
... --motion-term`` fits the term and then the chain term on top of it; the shipped term was
added with ``--motion-only``, which keeps the file's chain term (docs/robustness.md section 18).
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Sequence

import numpy as np

from estimators.errors import EstimatorError
from fusion import se2
from fusion.consistency import MOTION_K, MOTION_S2, informative, motion_scaled, true_motion
from fusion.types import Measurement

#: fewest informative windows a fit needs (per axis two parameters, from heavy-tailed errors)
MIN_ROWS = 50


def motion_rows(grasps: Iterable[tuple[Sequence[Measurement], np.ndarray]]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Over ``(measurements, truth)`` per grasp, each informative measurement's error (measured
    minus true, angle wrapped), claimed variances and absolute true motion: (N, 3) each."""
    err, var, mot = [], [], []
    for ms, truth in grasps:
        for m in (m for m in ms if informative(m)):
            t = true_motion(m, truth)
            e = m.mean - t
            e[2] = se2.wrap_angle(e[2])
            err.append(e)
            var.append(np.diag(m.covariance))
            mot.append(np.abs(t))
    e, v, t = (np.asarray(x, np.float64).reshape(-1, 3) for x in (err, var, mot))
    return e, v, t


def fit_axis(err: np.ndarray, var: np.ndarray, motion: np.ndarray, *, s2: float | None = None
             ) -> tuple[float, float]:
    """Maximum-likelihood ``(s2, k)`` of ``N(0, s2 var + (k motion)^2)`` errors (N,) each, solved
    in ``(s2, k^2)`` with both bounded at 0 (L-BFGS-B): a small motion share stays identifiable,
    where a search in ``log k`` runs off to ``k = 0``. ``s2`` given: held there, only ``k`` fitted."""
    from scipy.optimize import minimize

    e2, m2 = err ** 2, motion ** 2

    def nll(x):
        v = np.maximum(x[0] * var + x[1] * m2, 1e-300)
        return float(np.sum(np.log(v) + e2 / v))

    if s2 is not None:
        k2 = minimize(lambda x: nll([s2, x[0]]), x0=[0.0], method="L-BFGS-B", bounds=[(0.0, None)]).x[0]
        return float(s2), float(np.sqrt(k2))
    x0 = [max(float(np.mean(e2 / var)), 1e-6), 0.0]
    s2_, k2 = minimize(nll, x0=x0, method="L-BFGS-B", bounds=[(1e-9, None), (0.0, None)]).x
    return float(s2_), float(np.sqrt(k2))


def fit_motion(err: np.ndarray, var: np.ndarray, motion: np.ndarray, *, widen_only: bool = True
               ) -> tuple[tuple[float, ...], tuple[float, ...], list[dict]]:
    """Per axis ``s2``, ``k`` (:func:`fit_axis`) and a record: the 1-dof NEES of the most- and
    least-moving tenth of the windows before and after (the term is for those). ``widen_only``
    (the shipped rule): ``s2 = 1``, so the term never claims a window better than the gate law
    does; it only widens the moving ones. The gate law is under-confident for still windows on
    held-out objects (rotation NEES 0.07), a free ``s2`` (0.02-0.06) takes that back, and the
    chain term fitted for the gate law then claims long chains of still windows far too tightly
    (docs/robustness.md section 18)."""
    if len(err) < MIN_ROWS:
        raise EstimatorError(f"fit_motion: at least {MIN_ROWS} informative windows needed, got {len(err)}")
    s2s, ks, record = [], [], []
    for a in range(3):
        s2, k = fit_axis(err[:, a], var[:, a], motion[:, a], s2=1.0 if widen_only else None)
        after = s2 * var[:, a] + (k * motion[:, a]) ** 2
        top = motion[:, a] >= np.percentile(motion[:, a], 90)
        low = motion[:, a] <= np.percentile(motion[:, a], 10)
        r2 = err[:, a] ** 2
        record.append({"axis": ("x", "y", "theta")[a], "s2": s2, "k": k, "windows": int(len(err)),
                       "nees_before": float(np.mean(r2 / var[:, a])), "nees_after": float(np.mean(r2 / after)),
                       "nees_top10_before": float(np.mean(r2[top] / var[top, a])),
                       "nees_top10_after": float(np.mean(r2[top] / after[top])),
                       "nees_low10_before": float(np.mean(r2[low] / var[low, a])),
                       "nees_low10_after": float(np.mean(r2[low] / after[low]))})
        s2s.append(s2)
        ks.append(k)
    return tuple(s2s), tuple(ks), record


def with_true_motion(m: Measurement, truth: np.ndarray) -> Measurement:
    """``m`` with its motion term applied at its true motion (the fit-time regressor): what the
    chain term of a source with a motion term is fitted on."""
    return motion_scaled(m, np.abs(true_motion(m, truth)), np.zeros(3))


def attached(ms: Sequence[Measurement], term) -> list[Measurement]:
    """``ms`` carrying only the motion keys of ``term``'s extras (a :class:`ChainTerm`), so the
    motion term can be applied before the source's chain term is fitted."""
    extra = {k: v for k, v in term.extras().items() if k in MOTION_S2 + MOTION_K}
    return [dataclasses.replace(m, extras={**m.extras, **extra}) for m in ms]
