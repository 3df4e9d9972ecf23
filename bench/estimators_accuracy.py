"""Accumulated error of each classical estimator per object on a simulated dataset.

The paper's metric (Anzai & Takahashi 2020, Sec. V): ``acc_trans = mean(|dx - dx'| + |dy - dy'|)``
mm and ``acc_rot = mean |dtheta - dtheta'|`` deg over all steps, here of the estimator's own
chained pose changes. Also reported: the share of healthy steps and the median normalised error
(NEES, chi-square with 3 dof when the covariances are right). Writes ``results.json``,
``config.json`` and ``errors.png`` into ``--out``; prints the JSON summary.

    python bench/estimators_accuracy.py /work/data/small --out out/estimators_small
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def evaluate(root: Path, kinds: list[str], names: list[str] | None) -> dict:
    from tqdm import tqdm

    from estimators.runner import build_classical, normalised_errors, run
    from eval.store import Dataset

    ds = Dataset.open(root)
    rows = []
    for name in tqdm(names or ds.names, desc="sequences"):
        seq = ds.load(name)
        for kind in kinds:
            est = build_classical(kind, seq.meta["sensor"])
            poses, ms = run(est, stamps=seq.stamps, camera=seq.camera, tactile=seq.tactile)
            err = np.abs(poses - seq.ground_truth)
            nees = normalised_errors(ms, seq.ground_truth)
            ok = np.array([m.extras.get("health_ok", 1.0) for m in ms])
            rows.append({"sequence": name, "object": seq.meta.get("object"), "motion": seq.meta.get("motion"),
                         "estimator": kind, "steps": seq.length,
                         "acc_trans_mm": float(np.mean(err[:, 0] + err[:, 1])),
                         "acc_rot_deg": float(np.rad2deg(np.mean(err[:, 2]))),
                         "healthy": float(ok.mean()),
                         "nees_median_healthy": float(np.median(nees[ok > 0])) if ok.any() else None})
    return {"dataset": str(root), "rows": rows, "per_object": _per_object(rows)}


def _per_object(rows: list[dict]) -> dict:
    out: dict = {}
    for r in rows:
        out.setdefault(r["estimator"], {}).setdefault(r["object"], []).append(r)
    return {k: {o: {"acc_trans_mm": float(np.mean([r["acc_trans_mm"] for r in v])),
                    "acc_rot_deg": float(np.mean([r["acc_rot_deg"] for r in v])),
                    "healthy": float(np.mean([r["healthy"] for r in v]))}
                for o, v in objs.items()} for k, objs in out.items()}


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per = summary["per_object"]
    objects = sorted({o for v in per.values() for o in v})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    width = 0.8 / max(len(per), 1)
    for i, (kind, objs) in enumerate(per.items()):
        x = np.arange(len(objects)) + i * width
        axes[0].bar(x, [objs.get(o, {}).get("acc_trans_mm", np.nan) for o in objects], width, label=kind)
        axes[1].bar(x, [objs.get(o, {}).get("acc_rot_deg", np.nan) for o in objects], width, label=kind)
    for ax, lab in zip(axes, ("acc_trans (mm)", "acc_rot (deg)")):
        ax.set_xticks(np.arange(len(objects)) + 0.4 - width / 2, objects, rotation=30, ha="right")
        ax.set_ylabel(lab)
        ax.set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--out", type=Path, default=Path("out/estimators_accuracy"))
    parser.add_argument("--estimators", default="optical_flow,tactile_slip,tactile_markers,tactile_icp")
    parser.add_argument("--sequences", default="", help="comma-separated names (default: all)")
    args = parser.parse_args()
    from eval.store import atomic_write_text

    kinds = [k for k in args.estimators.split(",") if k]
    names = [n for n in args.sequences.split(",") if n] or None
    summary = evaluate(args.dataset, kinds, names)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "config.json", json.dumps(vars(args), default=str, indent=1))
    atomic_write_text(args.out / "results.json", json.dumps(summary, indent=1))
    plot(summary, args.out / "errors.png")
    print(json.dumps(summary["per_object"], indent=1))


if __name__ == "__main__":
    main()
