"""Statistics of the fault matrix (:mod:`eval.experiments.robustness`) beyond the pooled rows.

Per-grasp ATE and the paired bootstrap of "DGML + classical against classical-only" over grasps
(issue 15: an interval that excludes zero), the consistency of the tracked motion since contact
with the pre-grasp prior taken out, per-estimator NEES of the raw measurements, and a long
grasp's ATE over its first steps (the bounded-drift rule).
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

from eval.experiments.tracking import HOLD, Source
from eval.store import Dataset
from fusion import se2
#: a measurement claiming more than this std (mm, mm, rad) says "cannot tell" (a lost or blind
#: step: 1 m / 3 rad, DGML's blind window x100): left out of the per-estimator NEES; one
#: definition, shared with the trackers' chain terms
from fusion.consistency import UNINFORMATIVE_STD, measurement_error

#: a long grasp's ATE is compared with the same setup's over its first steps (a paper grasp)
LONG_EARLY_STEPS = 150
#: paired bootstrap over grasps (DGML + classical against classical-only): resamples and seed
BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED = 2000, 0


def per_grasp_ate(kept: Mapping[tuple[str, str, str], tuple]) -> dict[str, dict[str, dict[str, float]]]:
    """``{scenario: {setup: {grasp: translation ATE (mm, RMSE over the grasp's steps)}}}`` from
    :func:`run_tracking`'s kept trajectories."""
    from eval.metrics import ate

    out: dict = {}
    for (setup, scen, grasp), (track, ref) in kept.items():
        out.setdefault(scen, {}).setdefault(setup, {})[grasp] = ate(track.poses, ref).trans_rmse
    return out


def change_nees(track, ref: np.ndarray) -> np.ndarray:
    """NEES (T-1,) of the tracked in-hand motion since contact, the pre-grasp prior taken out.

    The in-hand pose is ``q_t = dp_t . q_0`` with the prior ``q_0`` composed at output, so one
    grasp's error is dominated by the prior's, constant over the grasp: with 8 grasps the pooled
    95 % coverage can only take a few values (all 8 priors inside their ellipses, 1.00, has
    probability 0.95^8 = 0.66 when honest). ``dp_t = q_t . inv(q_0)`` (both estimate and
    reference), covariance ``Ad(q_0) (P_t - P_0) Ad(q_0)^T`` (the prior's part removed; exact
    for the harness's tracks, which start at ``dp_0 = 0``)."""
    est, cov = np.asarray(track.poses, np.float64), np.asarray(track.covariances, np.float64)
    q0 = est[0]
    dp_e = se2.compose(est[1:], se2.inverse(q0)[None])
    dp_r = se2.compose(ref[1:], se2.inverse(ref[0])[None])
    ad = se2.adjoint(q0)
    c = ad @ (cov[1:] - cov[0]) @ ad.T
    w, v = np.linalg.eigh(0.5 * (c + np.swapaxes(c, 1, 2)))
    c = (v * np.maximum(w, 1e-12)[:, None, :]) @ np.swapaxes(v, 1, 2)
    e = se2.log(se2.between(dp_e, dp_r))
    return np.einsum("ti,ti->t", e, np.linalg.solve(c, e[..., None])[..., 0])


def change_consistency(kept: Mapping[tuple[str, str, str], tuple]) -> dict[str, dict[str, dict]]:
    """``{scenario: {setup: {anees, coverage95}}}`` of :func:`change_nees`, pooled over grasps."""
    from eval.metrics import consistency

    pooled: dict = {}
    for (setup, scen, _), (track, ref) in kept.items():
        if not setup.startswith(HOLD.tracker + "/"):
            pooled.setdefault(scen, {}).setdefault(setup, []).append(change_nees(track, ref))
    return {scen: {k: consistency(np.concatenate(v)) for k, v in rows.items()}
            for scen, rows in pooled.items()}


def motion_since_contact(ref: np.ndarray) -> np.ndarray:
    """(T, 3) in-hand motion since contact ``dp_t = q_t . inv(q_0)`` of the (T, 3) in-hand poses
    ``ref``: the frame the estimators' measurements chain in (``dp_i1 = dp_i0 . z``)."""
    return se2.compose(ref, se2.inverse(ref[0])[None])


def measurement_consistency(ds: Dataset, names: Iterable[str], sources: Mapping[str, Source]
                            ) -> dict[str, dict]:
    """Per source, NEES / 95 % coverage of its own measurements (each ``i0 -> i1`` against the
    true in-hand motion over that span) on the clean grasps ``names``; uninformative ones
    (:data:`UNINFORMATIVE_STD`) are counted apart (``uninformative_share``)."""
    from estimators.calibration import consistency
    from eval.experiments.tracking import reference_poses

    errs: dict = {}
    for name in names:
        seq = ds.load(name)
        ref = reference_poses(seq)
        dp = motion_since_contact(ref)
        for src, run in sources.items():
            e, c, skipped = errs.setdefault(src, ([], [], [0]))
            for m in run(seq):
                if np.any(np.sqrt(np.diag(m.covariance)) > UNINFORMATIVE_STD):
                    skipped[0] += 1
                    continue
                e.append(measurement_error(m, dp))
                c.append(m.covariance)
    out = {}
    for src, (e, c, skipped) in errs.items():
        out[src] = consistency(np.array(e).reshape(-1, 3), np.array(c).reshape(-1, 3, 3))
        out[src]["uninformative_share"] = skipped[0] / max(1, skipped[0] + len(e))
    return out


def early_ate(kept: Mapping[tuple[str, str, str], tuple], scenario: str = "long",
              steps: int = LONG_EARLY_STEPS) -> dict[str, dict[str, float]]:
    """``{setup: {ate_trans_mm, ate_rot_deg}}`` over the first ``steps`` steps of the grasps of
    ``scenario``, pooled: the issue bounds a long grasp's ATE by 2x this (bounded drift)."""
    from eval.metrics import ate

    rows: dict = {}
    for (setup, scen, _), (track, ref) in kept.items():
        if scen == scenario:
            rows.setdefault(setup, []).append(ate(track.poses[:steps], ref[:steps]))
    return {k: {"ate_trans_mm": _rms([a.trans_mm for a in v]), "ate_rot_deg": _rms([a.rot_deg for a in v])}
            for k, v in rows.items()}


def _rms(parts: list[np.ndarray]) -> float:
    return float(np.sqrt(np.mean(np.square(np.concatenate(parts)))))


def mean_interval(d: np.ndarray, *, resamples: int = BOOTSTRAP_RESAMPLES,
                  seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95 % percentile interval of the mean of the (N,) per-grasp values ``d``: grasps
    resampled with replacement ``resamples`` times (seeded)."""
    idx = np.random.default_rng(seed).integers(0, len(d), (int(resamples), len(d)))
    lo, hi = np.percentile(np.asarray(d)[idx].mean(axis=1), [2.5, 97.5])
    return float(lo), float(hi)


def paired_bootstrap(a: Mapping[str, float], b: Mapping[str, float], *,
                     resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> dict | None:
    """Paired bootstrap of the mean per-grasp difference ``a - b`` (mm) over the grasps both
    have: grasps resampled with replacement ``resamples`` times (seeded); the 95 % percentile
    interval. ``a`` the classical-only graph, ``b`` the everything graph: an interval above 0
    means DGML + classical beats classical-only. None with fewer than 2 common grasps."""
    keys = sorted(set(a) & set(b))
    if len(keys) < 2:
        return None
    d = np.array([a[k] - b[k] for k in keys])
    lo, hi = mean_interval(d, resamples=resamples, seed=seed)
    return {"mean_diff_mm": float(d.mean()), "ci95_mm": [lo, hi], "grasps": len(d),
            "fused_better_grasps": int(np.sum(d > 0)), "resamples": int(resamples), "seed": int(seed),
            "excludes_zero": bool(lo > 0 or hi < 0)}


def bootstrap_rows(summary: Mapping) -> tuple[list[str], list[list[str]]]:
    """Per scenario: the paired bootstrap of classical-only minus everything graph ATE."""
    head = ["scenario", "grasps", "mean diff (mm)", "95 % CI (mm)", "fused better (grasps)",
            "DGML + classical beats classical-only"]
    rows = []
    for scen, v in summary.items():
        b = v.get("paired_bootstrap")
        if not b:
            continue
        lo, hi = b["ci95_mm"]
        rows.append([scen, str(b["grasps"]), f"{b['mean_diff_mm']:.3f}", f"[{lo:.3f}, {hi:.3f}]",
                     str(b["fused_better_grasps"]), "yes" if lo > 0 else "no"])
    return head, rows
