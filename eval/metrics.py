"""Error metrics on planar trajectories: the paper's L1 accuracies, ATE, RPE, NEES, coverage.

Pure numpy (plus the chi-square quantile from scipy). Inputs are poses ``(T, 3)`` float64 in
mm / mm / rad; outputs report translation in mm and rotation in degrees (degrees appear only
here and in reports, as the house rules ask).

- :func:`paper_accuracy` is the paper's metric (Anzai & Takahashi 2020, Sec. V-A):
  ``acc_trans = mean(|dx - dx'| + |dy - dy'|)`` in mm and ``acc_rot = mean |dtheta - dtheta'|``
  in degrees, averaged over **all steps of all sequences** (not per-sequence means), with the
  angle difference wrapped into (-pi, pi].
- :func:`ate` / :func:`rpe` follow evo's APE / RPE (``evo.core.metrics``) with translation and
  rotation-angle relations and the RMSE statistic. ATE applies **no alignment**: estimate and
  reference are expressed in the same frame (the robot frame, or the hand frame at contact),
  so an alignment would hide exactly the pre-grasp and drift errors we want to measure.
- :func:`nees` uses the error in the estimate's body frame, ``e = log(inv(est) * ref)``, the
  frame gtsam's marginal covariances live in (``x = est * exp(xi)``, ``xi ~ N(0, P)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from eval.errors import EvalError
from fusion import se2

#: chi-square 95 % quantile with 3 degrees of freedom (x, y, theta).
CHI2_95_3DOF = 7.814727903251178


def _poses(name: str, value: np.ndarray) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise EvalError(f"{name}: expected poses of shape (T, 3) (x mm, y mm, theta rad), "
                        f"got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise EvalError(f"{name}: poses must be finite (NaN/inf at step "
                        f"{int(np.argmax(~np.isfinite(arr).all(axis=1)))})")
    return arr


def _pair(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    est, ref = _poses("estimate", est), _poses("reference", ref)
    if est.shape != ref.shape:
        raise EvalError(f"estimate {est.shape} and reference {ref.shape} differ in length")
    return est, ref


def l1_errors(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-step paper errors: ``(|dx-dx'| + |dy-dy'|)`` (T,) mm and ``|dtheta-dtheta'|`` (T,) deg."""
    pred, truth = _pair(pred, truth)
    trans = np.abs(pred[:, 0] - truth[:, 0]) + np.abs(pred[:, 1] - truth[:, 1])
    rot = np.degrees(np.abs(se2.wrap_angle(pred[:, 2] - truth[:, 2])))
    return trans, rot


@dataclass(frozen=True)
class Accuracy:
    """The paper's accuracies: ``trans_mm``, ``rot_deg``, over ``steps`` steps in total."""

    trans_mm: float
    rot_deg: float
    steps: int

    def as_dict(self) -> dict[str, float]:
        return {"trans_mm": self.trans_mm, "rot_deg": self.rot_deg}


def paper_accuracy(pairs: Iterable[tuple[np.ndarray, np.ndarray]]) -> Accuracy:
    """acc_trans (mm) and acc_rot (deg) over all steps of all ``(pred, truth)`` pairs (paper Sec. V-A).

    Each pair is two (T_i, 3) arrays of pose changes from step 1; the mean is taken over the
    concatenation of every step, so long sequences weigh more, as in the paper.
    """
    trans, rot = [], []
    for pred, truth in pairs:
        t, r = l1_errors(pred, truth)
        trans.append(t)
        rot.append(r)
    if not trans:
        raise EvalError("paper_accuracy: no sequences given")
    t_all, r_all = np.concatenate(trans), np.concatenate(rot)
    if t_all.size == 0:
        raise EvalError("paper_accuracy: the sequences hold no steps")
    return Accuracy(float(t_all.mean()), float(r_all.mean()), int(t_all.size))


def _rmse(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")


@dataclass(frozen=True)
class TrajectoryError:
    """Per-pair translation errors (mm) and rotation errors (deg) with their RMSE."""

    trans_mm: np.ndarray
    rot_deg: np.ndarray

    @property
    def trans_rmse(self) -> float:
        return _rmse(self.trans_mm)

    @property
    def rot_rmse(self) -> float:
        return _rmse(self.rot_deg)


def ate(est: np.ndarray, ref: np.ndarray) -> TrajectoryError:
    """Absolute trajectory error without alignment (evo APE, translation_part / rotation_angle_deg).

    est, ref: (T, 3) absolute poses in the same frame. Translation error is the Euclidean
    distance of positions; rotation error the absolute wrapped angle of ``inv(ref) * est``.
    """
    est, ref = _pair(est, ref)
    trans = np.linalg.norm(est[:, :2] - ref[:, :2], axis=1)
    rot = np.degrees(np.abs(se2.wrap_angle(est[:, 2] - ref[:, 2])))
    return TrajectoryError(trans, rot)


def rpe(est: np.ndarray, ref: np.ndarray, *, delta: int = 1, all_pairs: bool = False) -> TrajectoryError:
    """Relative pose error over ``delta`` steps (evo RPE with ``delta_unit=frames``).

    Pairs are ``(0, d), (d, 2d), ...`` or, with ``all_pairs``, every ``(i, i + d)``. The error of
    a pair is ``E = inv(inv(Q_i) Q_j) (inv(P_i) P_j)``: its translation norm (mm) and angle (deg).
    """
    est, ref = _pair(est, ref)
    if delta < 1:
        raise EvalError(f"rpe: delta must be a positive number of steps, got {delta}")
    n = est.shape[0]
    if all_pairs:
        i = np.arange(0, max(n - delta, 0))
    else:
        i = np.arange(0, n, delta)[:-1] if n > delta else np.zeros(0, int)
    j = i + delta
    err = se2.between(se2.between(ref[i], ref[j]), se2.between(est[i], est[j]))
    return TrajectoryError(np.linalg.norm(err[:, :2], axis=1), np.degrees(np.abs(err[:, 2])))


def nees(est: np.ndarray, cov: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared per step, (T,) float64.

    est, ref: (T, 3) poses; cov: (T, 3, 3) covariances of ``est`` in its body frame (mm^2,
    rad^2). ``e = log(inv(est) * ref)``; ``NEES = e^T P^-1 e``; for a consistent estimator it is
    chi-square with 3 degrees of freedom (mean 3).
    """
    est, ref = _pair(est, ref)
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (est.shape[0], 3, 3):
        raise EvalError(f"covariance: expected shape ({est.shape[0]}, 3, 3), got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise EvalError("covariance: values must be finite")
    e = se2.log(se2.between(est, ref))
    sym = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    try:
        sol = np.linalg.solve(sym, e[..., None])[..., 0]
    except np.linalg.LinAlgError:
        raise EvalError("covariance: a step's covariance is singular") from None
    return np.einsum("ti,ti->t", e, sol)


def consistency(nees_values: np.ndarray) -> dict[str, float]:
    """Average NEES (``anees``, 3 when consistent) and the fraction inside the 95 % ellipse."""
    v = np.asarray(nees_values, dtype=np.float64).ravel()
    if v.size == 0:
        return {"anees": float("nan"), "coverage95": float("nan")}
    return {"anees": float(v.mean()), "coverage95": float(np.mean(v <= CHI2_95_3DOF))}


def tracking_metrics(est: np.ndarray, cov: np.ndarray, ref: np.ndarray, *,
                     rpe_delta: int = 1) -> dict[str, float]:
    """The tracking table's row for one trajectory: ATE/RPE RMSE, ANEES, coverage95, steps."""
    a, r = ate(est, ref), rpe(est, ref, delta=rpe_delta)
    out = {"ate_trans_mm": a.trans_rmse, "ate_rot_deg": a.rot_rmse,
           "rpe_trans_mm": r.trans_rmse, "rpe_rot_deg": r.rot_rmse}
    out.update(consistency(nees(est, cov, ref)))
    out["steps"] = int(np.asarray(est).shape[0])
    return out


def pool_tracking(rows: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], *,
                  rpe_delta: int = 1) -> dict[str, float]:
    """Tracking metrics pooled over several sequences: RMSE over all steps / pairs of all of them.

    rows: ``(est (T,3), cov (T,3,3), ref (T,3))`` per sequence.
    """
    at, ar, rt, rr, nv, steps = [], [], [], [], [], 0
    for est, cov, ref in rows:
        a, r = ate(est, ref), rpe(est, ref, delta=rpe_delta)
        at.append(a.trans_mm), ar.append(a.rot_deg), rt.append(r.trans_mm), rr.append(r.rot_deg)
        nv.append(nees(est, cov, ref))
        steps += int(np.asarray(est).shape[0])
    if not at:
        raise EvalError("pool_tracking: no sequences given")
    out = {"ate_trans_mm": _rmse(np.concatenate(at)), "ate_rot_deg": _rmse(np.concatenate(ar)),
           "rpe_trans_mm": _rmse(np.concatenate(rt)), "rpe_rot_deg": _rmse(np.concatenate(rr))}
    out.update(consistency(np.concatenate(nv)))
    out["steps"] = steps
    return out
