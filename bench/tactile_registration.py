"""Tactile registration, direct path vs KISS-ICP: accuracy, health and cost of ``tactile_icp``.

Runs :class:`estimators.tactile_icp.TactileICPEstimator` twice per grasp, with
``registration="direct"`` (Gauss-Newton on the depth maps, KISS-ICP only as fallback: the
default) and ``registration="icp"`` (KISS-ICP on every step, the path before), in alternating
order, and reports for each over all grasps:

* the paper's per-step error of the estimator's chained in-hand pose changes
  (``eval.metrics.paper_accuracy``: mean |dx| + |dy| mm, mean |dtheta| deg) and the ATE (RMSE,
  no alignment, ``eval.metrics.ate``) of the same trajectories;
* the share of healthy steps, of steps per health flag, of direct steps that fell back to ICP,
  and NEES / 95 % coverage of the healthy measurements (``estimators.calibration.consistency``);
* CPU time of ``update`` (``time.thread_time``, one OpenCV thread), median / p90 / p99, and the
  ratio icp / direct of the same run.

    python bench/tactile_registration.py --data DATA --known false --per-object 4 \
        [--out results/speed/tactile_registration.json]

``--known false`` takes the unknown objects (the paper's evaluation objects); ``--per-object N``
the first N grasps of each (translation, rotation, combined in turn). A dataset written by
``inhand import-folder`` (real recordings, no ground truth) gives health and cost only.
``--fused`` adds the factory's graph tracker with optical flow, tactile slip and tactile ICP in
each mode (``--dgml shipped`` adds DGML): the paper's error and ATE of the fused pose changes. Prints JSON; ``--out`` also writes it (atomically).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from common.atomic import emit_json

MODES = ("direct", "icp")


def pick(ds, known: bool | None, per_object: int) -> list[str]:
    """The first ``per_object`` grasps of each object (motions interleaved), ``known`` filter."""
    by_obj: dict[str, dict[str, list[str]]] = {}
    for name in ds.names:
        meta = ds.load(name).meta
        if known is not None and bool(meta.get("known", True)) != known:
            continue
        by_obj.setdefault(meta.get("object", name), {}).setdefault(meta.get("motion", ""), []).append(name)
    out = []
    for motions in by_obj.values():
        order = [n for group in zip(*[sorted(v) for v in motions.values()]) for n in group]
        rest = sorted(set(sum(motions.values(), [])) - set(order))
        out += (order + rest)[:per_object]
    return out


def run_one(seq, mode: str) -> dict:
    """One grasp through tactile_icp with ``registration=mode``: poses, measurements, CPU s."""
    from estimators.runner import build_classical, run

    est = build_classical("tactile_icp", seq.meta["sensor"], {"registration": mode})
    cpu = []
    update = est.update

    def timed(**kw):
        c = time.thread_time()
        try:
            return update(**kw)
        finally:
            cpu.append(time.thread_time() - c)

    est.update = timed
    poses, ms = run(est, stamps=seq.stamps, tactile=seq.tactile)
    return {"poses": poses, "measurements": ms, "cpu": cpu}


def run_fused(seq, mode: str, checkpoint: str | None) -> np.ndarray:
    """(T, 3) in-hand pose changes of the factory's graph tracker with optical flow, tactile slip,
    tactile ICP (``registration=mode``) and, with ``checkpoint``, DGML: the fused effect."""
    from estimators.factory import build

    ests = [{"name": "optical_flow"}, {"name": "tactile_slip"},
            {"name": "tactile_icp", "params": {"registration": mode}}]
    if checkpoint:
        ests.insert(0, {"name": "dgml", "params": {"checkpoint": checkpoint}})
    tr = build({"estimators": ests}, sensor=dict(seq.meta["sensor"]))
    tr.start(pre_grasp_pose=seq.pregrasp_pose, covariance=seq.pregrasp_cov, camera=seq.camera[0],
             tactile=seq.tactile[0], stamp=float(seq.stamps[0]))
    poses = np.zeros((len(seq.stamps), 3))
    for t in range(1, len(seq.stamps)):
        poses[t] = tr.step(camera=seq.camera[t], tactile=seq.tactile[t], stamp=float(seq.stamps[t]),
                           gripper_pose=seq.gripper_poses[t]).change.pose
    return poses


def fused_summary(pairs: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    from eval.metrics import ate, paper_accuracy

    acc = paper_accuracy(pairs)
    errs = [ate(p, gt) for p, gt in pairs]
    return {"acc_trans_mm": acc.trans_mm, "acc_rot_deg": acc.rot_deg,
            "ate_trans_rmse_mm": float(np.sqrt(np.mean(np.concatenate([e.trans_mm for e in errs]) ** 2))),
            "ate_rot_rmse_deg": float(np.sqrt(np.mean(np.concatenate([e.rot_deg for e in errs]) ** 2))),
            "per_grasp_acc_trans_mm": [paper_accuracy([pg]).trans_mm for pg in pairs]}


def summarise(runs: list[tuple[object, dict]]) -> dict:
    from estimators.calibration import consistency
    from eval.metrics import ate, paper_accuracy
    from fusion import se2

    ms = [m for _, r in runs for m in r["measurements"]]
    flags: dict[str, int] = {}
    for m in ms:
        for f in m.health:
            flags[f] = flags.get(f, 0) + 1
    cpu = np.asarray([c for _, r in runs for c in r["cpu"]]) * 1e3
    out = {"grasps": len(runs), "steps": len(ms),
           "healthy": float(np.mean([m.extras.get("health_ok", 1.0) for m in ms])),
           "flag_share": {k: v / max(len(ms), 1) for k, v in sorted(flags.items())},
           "icp_fallback": float(np.mean([m.extras.get("icp_fallback", 0.0) for m in ms])),
           "cpu_ms": {"median": float(np.median(cpu)), "p90": float(np.percentile(cpu, 90)),
                      "p99": float(np.percentile(cpu, 99)), "mean": float(cpu.mean())}}
    truth = [(seq, r) for seq, r in runs if seq.ground_truth is not None]
    if truth:
        acc = paper_accuracy((r["poses"], seq.ground_truth) for seq, r in truth)
        errs = [ate(r["poses"], seq.ground_truth) for seq, r in truth]
        e, c = [], []
        for seq, r in truth:
            for m in r["measurements"]:
                if m.extras.get("health_ok", 1.0) > 0:
                    gt = se2.between(seq.ground_truth[m.i0], seq.ground_truth[m.i1])
                    e.append(se2.log(se2.between(gt, m.mean)))
                    c.append(m.covariance)
        out.update(acc_trans_mm=acc.trans_mm, acc_rot_deg=acc.rot_deg,
                   ate_trans_rmse_mm=float(np.sqrt(np.mean(np.concatenate([x.trans_mm for x in errs]) ** 2))),
                   ate_rot_rmse_deg=float(np.sqrt(np.mean(np.concatenate([x.rot_deg for x in errs]) ** 2))),
                   per_grasp=[_grasp(s, r) for s, r in truth],
                   consistency=consistency(np.asarray(e).reshape(-1, 3), np.asarray(c).reshape(-1, 3, 3)))
    return out


def _grasp(seq, run: dict) -> dict:
    from eval.metrics import paper_accuracy

    acc = paper_accuracy([(run["poses"], seq.ground_truth)])
    return {"acc_trans_mm": acc.trans_mm, "acc_rot_deg": acc.rot_deg}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--known", choices=("true", "false", "any"), default="false")
    ap.add_argument("--per-object", type=int, default=4)
    ap.add_argument("--names", type=lambda s: s.split(","), default=None, help="grasps (overrides)")
    ap.add_argument("--fused", action="store_true",
                    help="also the factory's graph tracker with optical flow, slip and tactile ICP")
    ap.add_argument("--dgml", default=None, help="with --fused: a DGML checkpoint to add "
                    "('shipped': dgml/pretrained/dgml.pt)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    import cv2

    from eval.store import Dataset

    cv2.setNumThreads(1)
    ds = Dataset.open(args.data)
    known = {"true": True, "false": False, "any": None}[args.known]
    names = args.names or pick(ds, known, args.per_object)
    load0, wall0, runs = os.getloadavg(), time.perf_counter(), {m: [] for m in MODES}
    for i, name in enumerate(names):
        seq = ds.load(name)
        for mode in MODES[::1 if i % 2 == 0 else -1]:  # alternate: load drift falls on both
            runs[mode].append((seq, run_one(seq, mode)))
    res = {m: summarise(runs[m]) for m in MODES}
    if args.fused:
        ckpt = args.dgml
        if ckpt == "shipped":
            from dgml import pretrained

            ckpt = str(pretrained.path("dgml"))
        for m in MODES:
            res[m]["fused"] = fused_summary([(run_fused(seq, m, ckpt), seq.ground_truth)
                                             for seq, _ in runs[m]])
    res["ratio_cpu_icp_over_direct"] = {q: res["icp"]["cpu_ms"][q] / res["direct"]["cpu_ms"][q]
                                        for q in ("median", "p90", "p99", "mean")}
    res["config"] = {"argv": sys.argv[1:] if argv is None else list(argv), "grasps": names,
                     "threads": "OpenCV 1", "load_average_before": list(load0),
                     "load_average_after": list(os.getloadavg()), "wall_s": time.perf_counter() - wall0}
    emit_json(res, args.out)


if __name__ == "__main__":
    main()
