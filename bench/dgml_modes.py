"""Which DGML sequence mode should the trackers chain? Windowed vs paper mode on held-out grasps.

    python bench/dgml_modes.py --windowed RUN_W --paper RUN_P --data DIR [--split eval_unknown]
                               [--max-sequences N]
    python bench/dgml_modes.py --model NAME=CKPT [--model ...] --data DIR
                               --split eval_known,eval_unknown    # any models, every grasp

The second form compares any checkpoints the same way (the shipped variants on whole splits:
the numbers behind "DGML beats both single-modality variants" in the README).

Streams every sequence through :class:`estimators.dgml.DGMLEstimator` (``emit="window"``) for
both checkpoints. Windowed measurements (``i0 -> i0 + W - 1``) are chained by plain composition
(dead reckoning, what a tracker does without other sources); paper-mode measurements are already
``0 -> t``. Both give the pose change since grasp start at the same steps (multiples of W - 1);
the JSON reports the paper's L1 metrics there (mean |dx| + |dy| mm, |dtheta| deg), at each
sequence's last such step, and the zero-motion predictor's, plus the mean NEES of the chained
covariance (first-order, compounded) when the checkpoints are calibrated.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from eval.pipelines.calibrate import sequences as _sequences
from estimators.dgml import DGMLEstimator
from fusion import se2
from fusion.protocols import Frame


def _track(est, seq) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Steps, poses since grasp start (N, 3), covariances (N, 3, 3) at emission steps."""
    frames = [Frame(index=t, stamp=float(seq.stamps[t]), camera=seq.camera[t], tactile=seq.tactile[t])
              for t in range(len(seq.stamps))]
    est.reset(first_frame=frames[0])
    pose, cov = np.zeros(3), np.zeros((3, 3))
    steps, poses, covs = [], [], []
    for f in frames[1:]:
        m = est.update(frame=f)
        if m is None:
            continue
        if m.i0 == 0:
            pose, cov = m.mean, m.covariance
        else:  # compose: pose <- pose . m, covariance through the adjoint
            ad = se2.adjoint(se2.inverse(m.mean))
            pose, cov = se2.compose(pose, m.mean), ad @ cov @ ad.T + m.covariance
        steps.append(m.i1)
        poses.append(pose)
        covs.append(cov)
    return steps, np.array(poses).reshape(-1, 3), np.array(covs).reshape(-1, 3, 3)


def _stats(errs: list[np.ndarray], last: list[np.ndarray], nees: list[float]) -> dict:
    e, el = np.concatenate(errs), np.array(last)
    return {"acc_trans_mm": float(np.mean(np.abs(e[:, 0]) + np.abs(e[:, 1]))),
            "acc_rot_deg": float(np.degrees(np.mean(np.abs(e[:, 2])))),
            "final_trans_mm": float(np.mean(np.abs(el[:, 0]) + np.abs(el[:, 1]))),
            "final_rot_deg": float(np.degrees(np.mean(np.abs(el[:, 2])))),
            "mean_nees": float(np.mean(nees)) if nees else None, "steps": int(len(e))}


def compare(runs: dict[str, str], data: str, split: str, max_sequences: int | None) -> dict:
    seqs = _sequences(data, split, max_sequences)
    out = {}
    zero_e, zero_l = [], []
    for name, run in runs.items():
        est = DGMLEstimator.from_checkpoint(run)
        errs, last, nees, per_seq = [], [], [], {}
        for seq in seqs:
            gt = np.asarray(seq.ground_truth, np.float64)
            steps, poses, covs = _track(est, seq)
            if not steps:
                continue
            e = poses - gt[steps]
            e[:, 2] = se2.wrap_angle(e[:, 2])
            errs.append(e)
            last.append(e[-1])
            per_seq[seq.name] = float(np.mean(np.abs(e[:, 0]) + np.abs(e[:, 1])))
            nees += [float(x @ np.linalg.solve(c, x)) for x, c in zip(e, covs)]
            if name == next(iter(runs)):
                zero_e.append(gt[steps])
                zero_l.append(gt[steps[-1]])
        out[name] = {"checkpoint": run, "calibrated": est.calibrated, **_stats(errs, last, nees),
                     "per_sequence_trans_mm": per_seq}
    out["zero_motion"] = _stats(zero_e, zero_l, [])
    return {"data": data, "split": split, "sequences": len(seqs), "modes": out,
            "paired": _paired(out, list(runs))}


def _paired(out: dict, names: list[str], resamples: int = 2000) -> dict:
    """Each model against the first, grasp by grasp (the same grasps): mean difference of the
    per-grasp trans error (other - first; > 0: the first is better), its 95 % bootstrap interval
    over grasps (seeded), and the share of grasps where the first is better."""
    rng, res = np.random.default_rng(0), {}
    first = out[names[0]]["per_sequence_trans_mm"]
    for name in names[1:]:
        other = out[name]["per_sequence_trans_mm"]
        keys = sorted(set(first) & set(other))
        if not keys:
            continue
        d = np.array([other[k] - first[k] for k in keys])
        boot = d[rng.integers(0, len(d), (resamples, len(d)))].mean(1)
        res[f"{name}-{names[0]}"] = {
            "mean_diff_trans_mm": float(d.mean()),
            "ci95_trans_mm": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
            "first_better_share": float(np.mean(d > 0)), "grasps": len(d)}
    return res


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windowed")
    ap.add_argument("--paper")
    ap.add_argument("--model", action="append", default=[], metavar="NAME=CKPT",
                    help="compare these instead (repeat)")
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="eval_unknown", help="comma-separated splits")
    ap.add_argument("--max-sequences", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="also write DIR/results.json (with the command "
                    "and options) and DIR/trans_error.png")
    args = ap.parse_args(argv)
    if args.model:
        if any("=" not in m for m in args.model):
            ap.error("--model: expected NAME=CHECKPOINT")
        runs = dict(m.split("=", 1) for m in args.model)
    elif args.windowed and args.paper:
        runs = {"windowed_chained": args.windowed, "paper": args.paper}
    else:
        ap.error("give --windowed and --paper, or --model NAME=CKPT (repeat)")
    torch.set_num_threads(args.threads)
    splits = [s for s in args.split.split(",") if s]
    res = [compare(runs, args.data, split, args.max_sequences) for split in splits]
    print(json.dumps(res[0] if len(res) == 1 else res, indent=1))
    if args.out:
        _write(args.out, {"command": ["python", "bench/dgml_modes.py", *(argv or sys.argv[1:])],
                          "options": vars(args), "results": res})


def _write(out: str, doc: dict) -> None:
    """``results.json`` and a bar plot of trans error per model and split (both atomic)."""
    from eval.experiments.plots import _plt, _save
    from eval.store import atomic_write_text

    root = Path(out)
    atomic_write_text(root / "results.json", json.dumps(doc, indent=1) + "\n")
    fig, ax = _plt().subplots(figsize=(7, 3.5))
    res = doc["results"]
    names = list(res[0]["modes"])
    width = 0.8 / len(res)
    for k, r in enumerate(res):
        ax.bar(np.arange(len(names)) + k * width, [r["modes"][n]["acc_trans_mm"] for n in names],
               width, label=f"{r['split']} ({r['sequences']} grasps)")
    ax.set(xticks=np.arange(len(names)) + width * (len(res) - 1) / 2, xticklabels=names,
           ylabel="trans error, mm (change since grasp start)", title="DGML models, windows chained")
    ax.legend()
    _save(fig, root / "trans_error.png")

if __name__ == "__main__":
    main()
