"""A tiny DGML training run: simulate a few grasps, train a few epochs, stream the result.

Run from the repository root::

    python examples/small_training.py --out OUT --epochs 2

It simulates a handful of short grasps (``eval.sim``), trains the ``tiny`` preset of DGML on
them with ``inhand train`` (Huber loss, Adam, validation every epoch on the known objects),
then loads the run's ``best.pt`` as a streaming estimator and feeds it one grasp. The numbers
mean nothing at this size; the real recipe is in docs/results.md ("Shipped models").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def tiny_dataset(root: Path, *, steps: int, seed: int = 0):
    """Short grasps of two objects: a training split and a known-object validation split."""
    from eval.sim.config import preset
    from eval.sim.generate import generate

    cfg = preset("small")
    # counts are grasps per object and motion; train_counts of them go to the training split
    motion = cfg.motion.model_copy(update={"counts": {"translation": 1, "combined": 1},
                                           "train_counts": {"combined": 1}, "steps": steps})
    return generate(cfg.model_copy(update={"objects": ["tape_a", "box_a"], "motion": motion}),
                    root, seed=seed)


def stream(checkpoint: Path, seq) -> int:
    """Feed one grasp through the trained model as the trackers do; returns the measurements."""
    from estimators.dgml import DGMLEstimator
    from fusion.protocols import Frame

    est = DGMLEstimator.from_checkpoint(checkpoint)

    def frame(t: int) -> Frame:
        return Frame(index=t, stamp=float(seq.stamps[t]), camera=seq.camera[t], tactile=seq.tactile[t])

    est.reset(first_frame=frame(0))
    count = 0
    for t in range(1, seq.length):
        m = est.update(frame=frame(t))
        if m is not None:
            count += 1
            print(f"window {m.i0}->{m.i1}: change {m.mean.round(3)} mm/mm/rad, "
                  f"alpha {m.extras.get('alpha', float('nan')):.3f}")
    return count


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="working directory (created)")
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=24, help="steps per simulated grasp")
    args = parser.parse_args(argv)
    from eval.cli import main as inhand

    ds = tiny_dataset(args.out / "sim", steps=args.steps)
    run = args.out / "run"
    command = ["train", str(ds.root), "--preset", "tiny", "--variant", "dgml",
               "--out", str(run), "--epochs", str(args.epochs), "--window", "5",
               "--windows-per-epoch", "16", "--threads", "1", "--no-progress"]
    print("inhand", " ".join(command))
    rc = inhand(command)
    if rc != 0:
        return rc
    best = json.loads((run / "metrics.json").read_text())["best"]
    print(f"best validation: {best['val_acc_trans_mm']:.3f} mm, {best['val_acc_rot_deg']:.3f} deg")
    seq = ds.load(ds.split("eval_known")[0])
    return 0 if stream(run / "best.pt", seq) > 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
