"""Per grasp: how honest the tracked motion since contact is, and how its error is shaped.

The fault matrix pools the NEES of the motion since contact over grasps
(:func:`eval.experiments.robustness_stats.change_consistency`); a pooled 95 % coverage below
0.90 can be a general under-statement or a few grasps that are far off. Per grasp this reports
the NEES, the share of steps outside the 95 % ellipse, the largest distance moved and the error
along and across the motion as a share of the distance (a consistent share along it is a scale
error, which grows with the slide and is correlated over every hop of a chain).

    python -m eval.experiments.since_contact --data DATA --checkpoint dgml/pretrained/dgml.pt \
        [--max-sequences 128] [--out FILE.json]
    python -m eval.experiments.since_contact --data DATA --measurements train [--max-sequences 60]
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from eval.experiments.robustness_stats import change_nees, motion_since_contact
from eval.metrics import CHI2_95_3DOF as CHI2_3_95

#: steps that moved less than this (mm since contact) are left out of the error shape
MIN_DISTANCE_MM = 3.0
EVERYTHING = "graph/dgml+optical_flow+tactile_slip+tactile_icp"
CLASSICAL = "graph/optical_flow+tactile_slip+tactile_icp"


def error_shape(est: np.ndarray, ref: np.ndarray, *, min_mm: float = MIN_DISTANCE_MM
                ) -> tuple[float, float] | None:
    """Median (along, across) translation error of the motion since contact over the steps
    that moved at least ``min_mm``, each as a share of the distance moved (signed; along < 0:
    the estimate fell short). ``est`` / ``ref``: (T, 3) in-hand poses (mm, mm, rad); the motion
    since contact is ``q_t . inv(q_0)``, as in :func:`change_nees`. None when no step moved far
    enough."""
    est, ref = np.asarray(est, np.float64), np.asarray(ref, np.float64)
    dp_e, dp_r = motion_since_contact(est)[:, :2], motion_since_contact(ref)[:, :2]
    dist = np.linalg.norm(dp_r, axis=1)
    keep = dist >= min_mm
    if not np.any(keep):
        return None
    e, d, n = dp_e[keep] - dp_r[keep], dp_r[keep], dist[keep] ** 2
    along = np.sum(e * d, axis=1) / n
    across = (e[:, 0] * d[:, 1] - e[:, 1] * d[:, 0]) / n
    return float(np.median(along)), float(np.median(across))


def per_grasp(kept: Mapping[tuple[str, str, str], tuple], setup: str) -> list[dict]:
    """Rows per grasp of ``setup`` in :func:`eval.experiments.tracking.run_tracking`'s kept
    trajectories, most steps outside the 95 % ellipse first."""
    from eval.metrics import ate

    rows = []
    for (s, scen, grasp), (track, ref) in kept.items():
        if s != setup:
            continue
        nees = change_nees(track, ref)
        shape = error_shape(track.poses, ref)
        dist = np.linalg.norm(motion_since_contact(ref)[:, :2], axis=1)
        rows.append({"grasp": grasp, "scenario": scen, "steps": int(nees.size),
                     "anees": float(np.mean(nees)), "outside95": int(np.sum(nees > CHI2_3_95)),
                     "max_distance_mm": float(dist.max()),
                     "ate_trans_mm": float(ate(track.poses, ref).trans_rmse),
                     "along_share": None if shape is None else shape[0],
                     "across_share": None if shape is None else shape[1]})
    return sorted(rows, key=lambda r: -r["outside95"])


def measurement_shape(ds, names, source, *, min_mm: float = 2.0) -> list[dict]:
    """Per grasp of ``names``: the median error along / across the true motion of ``source``'s
    informative measurements that span at least ``min_mm``, as shares of their distance
    (:func:`estimators.chain_calibration.motion_shares`); grasps with fewer than 5 such
    measurements are left out."""
    from estimators.chain_calibration import SCALE_MIN_MEASUREMENTS, motion_shares
    from eval.experiments.tracking import reference_poses

    out = []
    for name in names:
        seq = ds.load(name)
        dp = motion_since_contact(reference_poses(seq))
        along, across = motion_shares(source(seq), dp, min_mm=min_mm)
        if len(along) < SCALE_MIN_MEASUREMENTS:
            continue
        out.append({"grasp": name, "measurements": len(along),
                    "along_share": float(np.median(along)), "across_share": float(np.median(across))})
    return out


def pooled_without(rows: list[dict], k: int) -> float:
    """Pooled 95 % coverage of ``rows`` without their first ``k`` (the worst grasps)."""
    keep = rows[k:]
    steps = sum(r["steps"] for r in keep)
    return 1.0 - sum(r["outside95"] for r in keep) / steps if steps else float("nan")


def _run(data: Path, checkpoint: Path, max_sequences: int) -> dict:
    from dgml.data import evenly_spaced
    from eval.experiments import components
    from eval.experiments.base import eval_groups
    from eval.experiments.robustness import robustness_setups, shared_cache, with_learned_chain
    from eval.experiments.tracking import run_tracking
    from eval.store import Dataset

    ds = Dataset.open(data)
    names = evenly_spaced(eval_groups(ds)["unknown"], max_sequences)
    sources, _ = components.classical_sources()
    preds, _, _ = components.dgml_predictors([checkpoint])
    dgml, _ = components.dgml_source(preds.get("dgml"), checkpoint, ds)
    trackers, _ = components.trackers()
    shared = shared_cache(with_learned_chain({**dgml, **sources}, checkpoint=checkpoint),
                          components.SOURCE_INPUTS)
    setups = [s for s in robustness_setups(shared, trackers) if s.name in (EVERYTHING, CLASSICAL)]
    _, kept = run_tracking(ds, {"normal": (names, ())}, shared, trackers, setups,
                           keep=lambda s, n: True, inputs=components.SOURCE_INPUTS)
    return {s.name: per_grasp(kept, s.name) for s in setups}


def _measurements(args) -> int:
    import json

    from common.atomic import atomic_write_text
    from dgml.data import evenly_spaced
    from eval.experiments import components
    from eval.store import Dataset

    ds = Dataset.open(args.data)
    names = evenly_spaced(ds.split(args.measurements), args.max_sequences)
    sources, _ = components.classical_sources()
    res = {s: measurement_shape(ds, names, src) for s, src in sources.items()}
    for s, rows in res.items():
        along = np.array([r["along_share"] for r in rows])
        if not len(along):
            print(f"{s}: no grasp with 5 measurements of >= 2 mm")
            continue
        by: dict = {}
        for r in rows:
            by.setdefault(r["grasp"].rsplit("_", 2)[0], []).append(r["along_share"])
        objs = ", ".join(f"{o} {100 * np.median(v):+.2f} %" for o, v in by.items())
        print(f"{s}: {len(rows)} grasps, along the motion median {100 * np.median(along):+.2f} %, "
              f"RMS {100 * np.sqrt(np.mean(along ** 2)):.2f} %; per object: {objs}")
    if args.out is not None:
        atomic_write_text(args.out, json.dumps(res, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Print the worst grasps per setup (and write ``--out`` JSON with every grasp)."""
    import argparse
    import json

    from common.atomic import atomic_write_text
    from dgml.runtime import set_threads

    ap = argparse.ArgumentParser(prog="python -m eval.experiments.since_contact")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, help="DGML checkpoint (needed without --measurements)")
    ap.add_argument("--max-sequences", type=int, default=128)
    ap.add_argument("--worst", type=int, default=15, help="grasps printed per setup")
    ap.add_argument("--measurements", metavar="SPLIT",
                    help="instead: each classical source's own measurements on SPLIT, error along / "
                         "across their motion per grasp (a scale error shows along)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    set_threads(1)
    if args.measurements:
        return _measurements(args)
    if args.checkpoint is None:
        ap.error("--checkpoint is required (the everything graph's DGML source)")
    res = _run(args.data, args.checkpoint, args.max_sequences)
    for setup, rows in res.items():
        print(f"{setup}: pooled coverage {pooled_without(rows, 0):.3f}")
        for k, r in enumerate(rows[:args.worst], 1):
            shape = "-" if r["along_share"] is None else \
                f"{100 * r['along_share']:+.2f} % / {100 * r['across_share']:+.2f} %"
            print(f"  {r['grasp']:<30} ANEES {r['anees']:6.2f}  outside {r['outside95']:3d}/{r['steps']}"
                  f"  moved {r['max_distance_mm']:5.1f} mm  error along / across {shape}"
                  f"  coverage without the {k} worst {pooled_without(rows, k):.3f}")
    if EVERYTHING in res and CLASSICAL in res:
        print("translation ATE, everything graph minus classical graph, largest first:")
        for g, e, c in ate_differences(res[EVERYTHING], res[CLASSICAL])[:args.worst]:
            print(f"  {g:<30} {e:6.3f} - {c:6.3f} = {e - c:+.3f} mm")
    if args.out is not None:
        atomic_write_text(args.out, json.dumps(res, indent=1))
    return 0


def ate_differences(a: list[dict], b: list[dict]) -> list[tuple[str, float, float]]:
    """(grasp, ATE of ``a``, ATE of ``b``) for the grasps in both, largest ``a - b`` first."""
    other = {r["grasp"]: r["ate_trans_mm"] for r in b}
    rows = [(r["grasp"], r["ate_trans_mm"], other[r["grasp"]]) for r in a if r["grasp"] in other]
    return sorted(rows, key=lambda r: -(r[1] - r[2]))


if __name__ == "__main__":
    from eval.errors import reporting_errors

    raise SystemExit(reporting_errors("python -m eval.experiments.since_contact", main))
