"""Does DGML's gate react? Gate and accuracy under failed inputs, and calibration on them.

``python -m eval.experiments.gate_check measure --data DATA --model NAME=CKPT ... [--split
eval_unknown] [--max-sequences 32] [--out FILE.json]``: for each checkpoint, on the split's
grasps, mean alpha and the paper's Table I accuracy (acc_trans mm, acc_rot deg) clean, with the
camera replaced by uniform noise (``no_image``), with the tactile replaced (``no_tactile``),
under Gaussian tactile noise of variance 400 / 450 / 500 (paper Sec. V-C), and under failures
the corruption-augmented model trained on (camera blackout mid-grasp, tactile contact lost
mid-grasp); the issue's three gate checks (alpha < 0.15 camera noise, > 0.85 tactile replaced,
rising with the tactile noise variance) per model.

``python -m eval.experiments.gate_check calibrate CKPT --data DATA --out FILE.pt``: fit the gate
-> covariance law (:func:`dgml.calibrate.calibrate`, on ``eval_known``) on every clean grasp
plus one corrupted copy of it (the corruptions of :data:`CALIBRATION_CORRUPTIONS` in turn,
each of a family the augmented model trained on, never the held-out uniform noise), so a
failing modality's larger error is in the fit; NEES is reported on clean unknown objects.
"""

from __future__ import annotations

import argparse
import json
import zlib
from pathlib import Path

import numpy as np

from eval.corruptions import CONDITIONS, corrupt_sequence, parse, tactile_noise
from eval.experiments import paper

EXTRA_CONDITIONS = {"camera_blackout_mid": "camera:blackout(at=0.5)",
                    "tactile_contact_lost_mid": "tactile:contact_lost(at=0.5)"}
CALIBRATION_CORRUPTIONS = ("camera:gaussian_noise(variance=1500)", "tactile:gaussian_noise(variance=1500)",
                           "camera:blackout(at=0.5)", "tactile:contact_lost(at=0.5)",
                           "camera:occlusion(rate=0.1,length=10,size=0.5)", "tactile:defocus(sigma=2)")


def conditions() -> dict[str, tuple]:
    out = dict(CONDITIONS)
    out.update({f"noise_{v}": tactile_noise(v) for v in (400, 450, 500)})
    out.update({k: parse(v) for k, v in EXTRA_CONDITIONS.items()})
    return out


def _alpha(rows) -> float | None:
    a = [np.asarray(r.prediction.alpha, np.float64) for r in rows if r.prediction.alpha is not None]
    a = np.concatenate(a) if a else np.zeros(0)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def measure(models: dict[str, Path], data: Path, *, split: str = "eval_unknown",
            max_sequences: int | None = 32, seed: int = 0) -> dict:
    """``{model: {"alpha": {cond: mean}, "table1": {cond: {trans_mm, rot_deg}}, "checks"}}``."""
    from dgml.data import evenly_spaced
    from eval.experiments.base import run_conditions
    from eval.experiments.dgml_predictor import DGMLPredictor
    from eval.metrics import paper_accuracy
    from eval.store import Dataset

    ds = Dataset.open(data)
    names = evenly_spaced(ds.split(split), max_sequences)
    preds = {k: DGMLPredictor(p) for k, p in models.items()}
    res = run_conditions(ds, names, preds, conditions(), seed=seed)
    out: dict = {"split": split, "sequences": len(names), "models": {}}
    for m in models:
        alpha = {c: _alpha(res[(m, c)]) for c in conditions()}
        alpha["noise_0"] = alpha["normal"]
        t1 = {c: paper_accuracy((r.prediction.changes, r.truth) for r in res[(m, c)]).as_dict()
              for c in conditions()}
        sweep = [alpha[f"noise_{v}"] for v in paper.NOISE_LEVELS]
        checks = {"alpha_camera_noise_below_0.15": alpha["no_image"] < 0.15,
                  "alpha_tactile_replaced_above_0.85": alpha["no_tactile"] > 0.85,
                  "alpha_rises_with_tactile_noise": bool(np.all(np.diff(sweep) > 0))}
        out["models"][m] = {"checkpoint": str(models[m]), "alpha": alpha, "table1": t1,
                            "checks": checks}
    return out


def corrupted_copies(seed: int = 0):
    """``variants(seq) -> [one corrupted copy]``, cycling through CALIBRATION_CORRUPTIONS by a
    hash of the sequence name (deterministic)."""
    specs = [parse(s) for s in CALIBRATION_CORRUPTIONS]

    def variants(seq):
        k = zlib.crc32(seq.name.encode()) % len(specs)
        return [corrupt_sequence(seq, specs[k], seed=seed)]

    return variants


def calibrate_corrupted(ckpt: Path, data: Path, out: Path, *, max_sequences: int | None = None,
                        seed: int = 0) -> dict:
    from eval.pipelines.calibrate import calibrate

    return calibrate(ckpt, data, out=out, max_sequences=max_sequences,
                     variants=corrupted_copies(seed), progress=False)


def _print(rep: dict) -> None:
    for m, v in rep["models"].items():
        a, t = v["alpha"], v["table1"]
        print(f"{m}: alpha " + ", ".join(f"{c} {x:.3f}" for c, x in a.items() if x is not None))
        print(f"{m}: trans/rot " + ", ".join(f"{c} {t[c]['trans_mm']:.2f}/{t[c]['rot_deg']:.2f}"
                                             for c in t))
        print(f"{m}: checks {v['checks']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.experiments.gate_check",
                                 description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    me = sub.add_parser("measure")
    me.add_argument("--data", type=Path, required=True)
    me.add_argument("--model", action="append", required=True, help="NAME=CHECKPOINT")
    me.add_argument("--split", default="eval_unknown")
    me.add_argument("--max-sequences", type=int, default=32)
    me.add_argument("--out", type=Path)
    ca = sub.add_parser("calibrate")
    ca.add_argument("checkpoint", type=Path)
    ca.add_argument("--data", type=Path, required=True)
    ca.add_argument("--out", type=Path, required=True)
    ca.add_argument("--max-sequences", type=int)
    args = ap.parse_args(argv)
    from dgml.runtime import set_threads

    set_threads(1)
    if args.cmd == "calibrate":
        rep = calibrate_corrupted(args.checkpoint, args.data, args.out, max_sequences=args.max_sequences)
        print(json.dumps(rep["splits"], indent=1))
        return 0
    models = dict(m.split("=", 1) for m in args.model)
    rep = measure({k: Path(v) for k, v in models.items()}, args.data, split=args.split,
                  max_sequences=args.max_sequences)
    _print(rep)
    if args.out:
        from common.atomic import atomic_write_text

        atomic_write_text(args.out, json.dumps(rep, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
