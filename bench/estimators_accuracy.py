"""Accumulated error of each classical estimator per object on a simulated dataset.

The paper's metric (Anzai & Takahashi 2020, Sec. V): ``acc_trans = mean(|dx - dx'| + |dy - dy'|)``
mm and ``acc_rot = mean |dtheta - dtheta'|`` deg over all steps, here of the estimator's own
chained pose changes. Also reported: the share of healthy steps and the median normalised error
(NEES, chi-square with 3 dof when the covariances are right). Writes ``results.json``,
``config.json`` and ``errors.png`` into ``--out``; prints the JSON summary.

    python bench/estimators_accuracy.py DATA --out out/estimators_small

``--against FIELD=VALUE`` (e.g. ``direct_basin_px=0``; repeated: one variant with all of them)
runs every estimator whose config has those fields a second time with them set, on the same
grasps in the same process, and adds ``paired``: per estimator, the mean per-grasp difference (variant minus default) of the paper
error with a 95 % bootstrap interval over grasps (2000 resamples, seed 0), the grasps whose
error moved, and the ratio of thread time per step (variant / default).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def evaluate(root: Path, kinds: list[str], names: list[str] | None,
             against: dict | None = None) -> dict:
    from tqdm import tqdm

    from estimators.runner import build_classical, normalised_errors, run
    from eval.store import Dataset

    ds = Dataset.open(root)
    rows = []
    for name in tqdm(names or ds.names, desc="sequences"):
        seq = ds.load(name)
        for kind, over in _variants(kinds, against):
            est = build_classical(kind, seq.meta["sensor"], over)
            start = time.thread_time()
            poses, ms = run(est, stamps=seq.stamps, camera=seq.camera, tactile=seq.tactile)
            seconds = time.thread_time() - start
            err = np.abs(poses - seq.ground_truth)
            nees = normalised_errors(ms, seq.ground_truth)
            ok = np.array([m.extras.get("health_ok", 1.0) for m in ms])
            rows.append({"sequence": name, "object": seq.meta.get("object"), "motion": seq.meta.get("motion"),
                         "estimator": kind, "variant": bool(over), "steps": seq.length,
                         "ms_per_step": 1e3 * seconds / max(seq.length - 1, 1),
                         "acc_trans_mm": float(np.mean(err[:, 0] + err[:, 1])),
                         "acc_rot_deg": float(np.rad2deg(np.mean(err[:, 2]))),
                         "healthy": float(ok.mean()),
                         "nees_median_healthy": float(np.median(nees[ok > 0])) if ok.any() else None})
    base = [r for r in rows if not r["variant"]]
    out = {"dataset": str(root), "rows": rows, "per_object": _per_object(base)}
    if against:
        out["paired"] = {"against": against, **paired(rows)}
    return out


def _variants(kinds: list[str], against: dict | None) -> list[tuple[str, dict]]:
    """(kind, overrides) to run: each kind as configured, then with ``against`` where its
    config has those fields."""
    from estimators.runner import config_fields

    out = [(k, {}) for k in kinds]
    if against:
        out += [(k, dict(against)) for k in kinds if set(against) <= config_fields(k)]
        if len(out) == len(kinds):
            raise SystemExit(f"--against: no estimator of {','.join(kinds)} has the config "
                             f"field {', '.join(against)}")
    return out


def paired(rows: list[dict]) -> dict:
    """Per estimator: variant minus default, per grasp, of the paper error (mean and 95 %
    bootstrap interval over grasps, as the fault matrix's), grasps moved, thread-time ratio
    variant / default."""
    from eval.experiments.robustness_stats import mean_interval

    out = {}
    for kind in sorted({r["estimator"] for r in rows if r["variant"]}):
        a = {r["sequence"]: r for r in rows if r["estimator"] == kind and not r["variant"]}
        b = {r["sequence"]: r for r in rows if r["estimator"] == kind and r["variant"]}
        names = sorted(a)
        res: dict = {"grasps": len(names), "ms_per_step_ratio": float(
            sum(b[n]["ms_per_step"] for n in names) / sum(a[n]["ms_per_step"] for n in names))}
        for key in ("acc_trans_mm", "acc_rot_deg"):
            d = np.array([b[n][key] - a[n][key] for n in names])
            res[key] = {"default": float(np.mean([a[n][key] for n in names])),
                        "variant": float(np.mean([b[n][key] for n in names])),
                        "mean_diff": float(d.mean()),
                        "ci95": list(mean_interval(d)),
                        "moved": int(np.sum(np.abs(d) > 1e-9))}
        out[kind] = res
    return out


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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--out", type=Path, default=Path("out/estimators_accuracy"))
    parser.add_argument("--estimators", default="optical_flow,tactile_slip,tactile_markers,tactile_icp")
    parser.add_argument("--sequences", default="", help="comma-separated names (default: all)")
    parser.add_argument("--against", action="append", default=[],
                        help="FIELD=VALUE: also run with this config field set (repeat: all of them in one variant)")
    args = parser.parse_args(argv)
    from eval.store import atomic_write_text

    kinds = [k for k in args.estimators.split(",") if k]
    names = [n for n in args.sequences.split(",") if n] or None
    summary = evaluate(args.dataset, kinds, names, _against(args.against))
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "config.json", json.dumps(vars(args), default=str, indent=1))
    atomic_write_text(args.out / "results.json", json.dumps(summary, indent=1))
    plot(summary, args.out / "errors.png")
    print(json.dumps(summary["per_object"], indent=1))


def _against(texts: list[str]) -> dict | None:
    """``FIELD=VALUE`` items as one {FIELD: VALUE} (VALUE read as JSON where it parses, else a
    string); None without any."""
    out: dict = {}
    for text in texts:
        field, sep, value = text.partition("=")
        if not sep or not field:
            raise SystemExit(f"--against: expected FIELD=VALUE, got {text!r}")
        try:
            out[field] = json.loads(value)
        except json.JSONDecodeError:
            out[field] = value
    return out or None


if __name__ == "__main__":
    main()
