"""A source's rotation error against the motion it has to explain (docs/robustness.md section 11).

Per measurement window: the true rotation over its span, the error of the measured rotation and
the claimed standard deviation. Binned by the true rotation, this shows whether a covariance that
is honest on average is honest for still and for fast windows alike (DGML's is not: its error
grows with the motion, its gate-based claim stays flat).

    python -m eval.experiments.motion_error --data DATA --checkpoint dgml/pretrained/dgml.pt \
        [--max-sequences 32] [--splits eval_known,eval_unknown] [--fit eval_known] [--gains]
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from eval.experiments.robustness_stats import motion_since_contact
from eval.experiments.tracking import Source, reference_poses
from eval.store import Dataset
from fusion import se2
from fusion.consistency import true_motion

#: bin edges of the true rotation per window, deg
EDGES_DEG = (0.0, 2.0, 5.0, 10.0, 15.0, 30.0)


def window_rows(ds: Dataset, names: Iterable[str], source: Source) -> np.ndarray:
    """(N, 4) float64 per measurement of ``source`` over ``names``: |true rotation| (deg),
    rotation error (deg, measured - true), claimed rotation std (deg), measured rotation in the
    direction of the true one (deg; its mean over a bin against the true one is the shrinkage)."""
    rows = []
    for name in names:
        seq = ds.load(name)
        dp = motion_since_contact(reference_poses(seq))
        for m in source(seq):
            true = float(true_motion(m, dp)[2])
            err = float(se2.wrap_angle(m.mean[2] - true))
            rows.append((abs(true), err, float(np.sqrt(m.covariance[2, 2])),
                         float(m.mean[2]) * float(np.sign(true))))
    return np.degrees(np.asarray(rows, np.float64).reshape(-1, 4))


def by_motion(rows: np.ndarray, edges: Sequence[float] = EDGES_DEG) -> list[dict]:
    """Per bin ``[lo, hi)`` of the true rotation (deg) of :func:`window_rows`: count, RMS error,
    RMS claimed std, rotation NEES (1 dof; 1 when honest) and predicted / true rotation.
    Empty bins are left out."""
    rows = np.asarray(rows, np.float64).reshape(-1, 4)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        s = rows[(rows[:, 0] >= lo) & (rows[:, 0] < hi)]
        if not len(s):
            continue
        true_mean = float(np.mean(s[:, 0]))
        out.append({"lo_deg": float(lo), "hi_deg": float(hi), "n": int(len(s)),
                    "rms_error_deg": float(np.sqrt(np.mean(s[:, 1] ** 2))),
                    "rms_claimed_std_deg": float(np.sqrt(np.mean(s[:, 2] ** 2))),
                    "nees_rot": float(np.mean((s[:, 1] / s[:, 2]) ** 2)),
                    "predicted_over_true": float(np.mean(s[:, 3]) / true_mean) if true_mean > 0 else None})
    return out


def axis_rows(ds: Dataset, names: Iterable[str], source: Source, *, regressor: str = "true"
              ) -> tuple[np.ndarray, ...]:
    """Per informative measurement of ``source``: the (N, 3) error (measured minus
    :func:`fusion.consistency.true_motion`, mm/mm/rad), the (N, 3) claimed variances and the (N, 3) absolute motion
    (``regressor`` "true": the true one, as the shipped term is fitted; "measured": the
    measurement's own, the shrunk reading section 11 of docs/robustness.md found unstable),
    for :func:`fit_motion_term`."""
    from estimators.motion_term import motion_rows
    from fusion.consistency import informative

    grasps = []
    for name in names:
        seq = ds.load(name)
        grasps.append((source(seq), motion_since_contact(reference_poses(seq))))
    err, var, mot = motion_rows(grasps)
    if regressor == "measured":
        mot = np.abs(np.array([m.mean for ms, _ in grasps for m in ms if informative(m)]).reshape(-1, 3))
    return err, var, mot


def gain_rows(ds: Dataset, names: Iterable[str], source: Source) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) measured and (N, 3) true motion (mm/mm/rad, :func:`fusion.consistency.true_motion`)
    of every informative measurement of ``source`` over ``names``, for :func:`gains`."""
    from fusion.consistency import informative

    meas, true = [], []
    for name in names:
        seq = ds.load(name)
        dp = motion_since_contact(reference_poses(seq))
        for m in source(seq):
            if informative(m):
                meas.append(np.asarray(m.mean, np.float64))
                true.append(true_motion(m, dp))
    return np.asarray(meas, np.float64).reshape(-1, 3), np.asarray(true, np.float64).reshape(-1, 3)


def gains(meas: np.ndarray, true: np.ndarray) -> list[dict]:
    """Per axis, whether a mean correction ``gain x measured`` would help: ``attenuation`` (the
    slope of measured on true, through 0; < 1 when readings fall short of the motion), ``gain``
    (the slope of true on measured: the least-squares correction, 1 when none helps), their
    correlation and the RMS error before and after the gain. A noisy reading is attenuated by
    regression to the mean without being biased: then ``attenuation`` < 1 but ``gain`` ~ 1."""
    out = []
    for a, axis in enumerate(("x", "y", "theta")):
        m, t = meas[:, a], true[:, a]
        g = float(m @ t / (m @ m)) if m @ m > 0 else 1.0
        out.append({"axis": axis, "n": int(len(m)), "attenuation": float(m @ t / (t @ t)) if t @ t > 0 else None,
                    "gain": g, "correlation": float(np.corrcoef(m, t)[0, 1]) if len(m) > 2 else None,
                    "rms_error": float(np.sqrt(np.mean((m - t) ** 2))),
                    "rms_error_with_gain": float(np.sqrt(np.mean((g * m - t) ** 2)))})
    return out


def fit_motion_term(err: np.ndarray, var: np.ndarray, pred: np.ndarray, *, widen_only: bool = False
                    ) -> list[dict]:
    """Per axis, the maximum-likelihood ``s^2`` and ``k`` of ``var' = s^2 var + (k |pred|)^2``
    (Gaussian errors; :func:`estimators.motion_term.fit_motion`, ``widen_only``: ``s^2 = 1``, the
    shipped rule): whether a measurement's error grows with the motion ``pred``. Also the NEES
    of the most-moving tenth before and after."""
    from estimators.motion_term import fit_motion

    return fit_motion(err, var, pred, widen_only=widen_only)[2]


def with_term(rows: np.ndarray, s2: float, k: float) -> np.ndarray:
    """:func:`window_rows` with the claimed rotation std replaced by the motion term's at the
    true rotation, ``sqrt(s2 sd^2 + (k |true|)^2)`` (degrees throughout)."""
    out = np.array(rows, np.float64).reshape(-1, 4)
    out[:, 2] = np.sqrt(s2 * out[:, 2] ** 2 + (k * out[:, 0]) ** 2)
    return out


def _table(split: str, bins: list[dict]) -> str:
    head = (f"{split}\n| true rotation (deg) | n | RMS error (deg) | claimed std (deg) | NEES (1 dof) "
            "| predicted / true |\n|---|---|---|---|---|---|")
    lines = [f"| {b['lo_deg']:g}-{b['hi_deg']:g} | {b['n']} | {b['rms_error_deg']:.2f} | "
             f"{b['rms_claimed_std_deg']:.2f} | {b['nees_rot']:.2f} | "
             f"{'-' if b['predicted_over_true'] is None else format(b['predicted_over_true'], '.2f')} |"
             for b in bins]
    return "\n".join([head, *lines])


def main(argv: list[str] | None = None) -> int:
    """Print the table per split (and write ``--out`` JSON if given)."""
    import argparse
    import json

    from common.atomic import atomic_write_text
    from dgml.data import evenly_spaced
    from dgml.runtime import set_threads
    from eval.experiments import components

    ap = argparse.ArgumentParser(prog="python -m eval.experiments.motion_error")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, required=True, help="DGML checkpoint")
    ap.add_argument("--max-sequences", type=int, default=32)
    ap.add_argument("--splits", default="eval_known,eval_unknown")
    ap.add_argument("--fit", metavar="SPLIT", help="also fit a motion term per axis on SPLIT "
                                                    "(fit_motion_term), e.g. eval_known")
    ap.add_argument("--regressor", choices=("true", "measured"), default="true",
                    help="--fit's regressor: the window's true motion or its own reading")
    ap.add_argument("--widen-only", action="store_true", help="--fit with s^2 = 1 (the shipped rule)")
    ap.add_argument("--gains", action="store_true", help="also each split's attenuation and "
                    "least-squares gain per axis (gains): would a mean correction help?")
    ap.add_argument("--out", type=Path, help="JSON file of the bins per split")
    args = ap.parse_args(argv)
    set_threads(1)
    ds = Dataset.open(args.data)
    preds, _, _ = components.dgml_predictors([args.checkpoint])
    src, notes = components.dgml_source(preds.get("dgml"), args.checkpoint, ds)
    if "dgml" not in src:
        raise SystemExit(f"error: {'; '.join(notes)}")
    source = _once_per_grasp(src["dgml"])
    res: dict[str, object] = {}
    rows = {}
    for split in (s for s in args.splits.split(",") if s):
        names = evenly_spaced(ds.split(split), args.max_sequences)
        rows[split] = window_rows(ds, names, source)
        res[split] = by_motion(rows[split])
        print(_table(split, res[split]))
        if args.gains:
            res[f"{split}_gains"] = _print_gains(split, gains(*gain_rows(ds, names, source)))
    if args.fit:
        res.update(_fitted(args, ds, source, rows))
    if args.out is not None:
        atomic_write_text(args.out, json.dumps(res, indent=1))
    return 0


def _once_per_grasp(source: Source) -> Source:
    """``source`` run once per grasp (by name): the bins, the gains and the fit read the same
    grasps' measurements, and DGML need not stream a grasp again for each of them."""
    seen: dict[str, list] = {}

    def once(seq):
        if seq.name not in seen:
            seen[seq.name] = list(source(seq))
        return seen[seq.name]
    return once


def _print_gains(split: str, rows: list[dict]) -> list[dict]:
    for r in rows:
        print(f"{split} {r['axis']}: attenuation {r['attenuation']:.3f}, gain {r['gain']:.3f}, "
              f"RMS error {r['rms_error']:.4g} -> {r['rms_error_with_gain']:.4g}")
    return rows


def _fitted(args, ds: Dataset, source: Source, rows: dict[str, np.ndarray]) -> dict:
    """``--fit``: the motion term on ``args.fit`` and each split's bins under it (printed)."""
    from dgml.data import evenly_spaced

    names = evenly_spaced(ds.split(args.fit), args.max_sequences)
    fit = fit_motion_term(*axis_rows(ds, names, source, regressor=args.regressor), widen_only=args.widen_only)
    res: dict[str, object] = {"motion_term_fit": {"split": args.fit, "sequences": len(names),
                                                  "regressor": args.regressor,
                                                  "widen_only": args.widen_only, "axes": fit}}
    for r in fit:
        print(f"motion term on {args.fit}, {r['axis']}: s^2 {r['s2']:.3f}, k {r['k']:.3f}; NEES of "
              f"the most-moving tenth {r['nees_top10_before']:.2f} -> {r['nees_top10_after']:.2f}")
    if args.regressor == "true":   # each split's windows under the fitted rotation term
        for split, r in rows.items():
            res[f"{split}_with_term"] = by_motion(with_term(r, fit[2]["s2"], fit[2]["k"]))
            print(_table(f"{split}, with the term", res[f"{split}_with_term"]))
    return res


if __name__ == "__main__":
    from eval.errors import reporting_errors

    raise SystemExit(reporting_errors("python -m eval.experiments.motion_error", main))
