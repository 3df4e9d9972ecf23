"""Each classical estimator on the 9 real grasps of ``gelsight_camera_slip``: in-hand motion,
health share and how well the motion separates slipping from stable grasps (AUC).

The grasps are loaded with the folder importer's ``load_grasp`` at a size that keeps the
recordings' 4:3 landscape aspect (``--size``, H x W, camera and tactile alike; tactile in
colour), with the importer's default mm per original pixel, no finger boxes. Labels come from
``object002_result.dat`` (third column: 1 stable, 0 slip). Prints JSON:

- ``grasps[name][estimator]``: ``max_mm`` (largest in-hand displacement of the chained
  pose), ``max_deg``, ``motion_mm`` (``max_mm`` plus rotation as arc length at
  ``--arm-mm``), ``healthy`` (share of measurements with ``health_ok`` and no health flag),
  ``flags`` (how often each health flag was raised), ``contact_fade`` (largest, tactile),
  ``min_std_mm`` / ``floor_mm`` (smallest claimed translation std and the estimator's floor,
  which on marker gels follows the grasp's marker spacing) and ``min_std_over_floor`` (>= 1);
- ``auc[estimator]``: ROC AUC of ``motion_mm`` for slip (1.0: every slipping grasp above every
  stable one; 0.5: chance).

    python bench/real_estimators.py ../shared/data/real/gelsight_camera_slip
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

KINDS = ("optical_flow", "tactile_slip", "tactile_markers", "tactile_icp")


def labels(root: Path) -> dict[str, int]:
    """Grasp folder name -> 1 slip / 0 stable, from ``object002_result.dat``."""
    out = {}
    for line in (root / "object002_result.dat").read_text().splitlines():
        cols = line.split()
        if len(cols) >= 7:
            out[f"object002_{cols[6]}"] = 1 - int(cols[2])
    return out


def load(root: Path, name: str, size: tuple[int, int]):
    from eval.importers.folder import FolderOptions, load_grasp

    opt = FolderOptions(camera_prefix="external_img", tactile_prefix="gelsight_img",
                        camera_size=size, tactile_size=size, tactile_channels=3, object="object002")
    return load_grasp(root / name, opt)


def measure(seq, kind: str, arm_mm: float) -> dict:
    from estimators.runner import build_classical, run

    est = build_classical(kind, seq.meta["sensor"])
    poses, ms = run(est, stamps=seq.stamps, camera=seq.camera, tactile=seq.tactile)
    healthy = [m.extras.get("health_ok", 1.0) > 0 and not m.health for m in ms]
    flags = Counter(f for m in ms for f in m.health)
    max_mm = float(np.linalg.norm(poses[:, :2], axis=1).max())
    max_rad = float(np.abs(poses[:, 2]).max())
    std = [float(np.sqrt(min(m.covariance[0, 0], m.covariance[1, 1]))) for m in ms]
    ratio = [s / m.extras["floor_mm"] for s, m in zip(std, ms)]
    return {"max_mm": max_mm, "max_deg": float(np.rad2deg(max_rad)),
            "motion_mm": max_mm + arm_mm * max_rad, "healthy": float(np.mean(healthy)),
            "flags": dict(flags), "steps": len(ms),
            "contact_fade": max((m.extras.get("contact_fade", 0.0) for m in ms), default=0.0),
            "min_std_mm": min(std), "floor_mm": float(getattr(est, "floor_mm", float("nan"))),
            "min_std_over_floor": min(ratio)}


def auc(scores: list[float], positive: list[int]) -> float:
    """ROC AUC: probability that a positive scores above a negative (ties count half)."""
    s, y = np.asarray(scores), np.asarray(positive, bool)
    pos, neg = s[y], s[~y]
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(wins / (len(pos) * len(neg)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="the gelsight_camera_slip folder")
    parser.add_argument("--size", default="120x160", help="H x W of camera and tactile frames")
    parser.add_argument("--estimators", default=",".join(KINDS))
    parser.add_argument("--arm-mm", type=float, default=5.0,
                        help="rotation counts as arc length at this radius")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    kinds = [k for k in args.estimators.split(",") if k]
    lab = labels(args.root)
    grasps = {}
    for name in sorted(lab):
        seq = load(args.root, name, size)
        grasps[name] = {"slip": lab[name], **{k: measure(seq, k, args.arm_mm) for k in kinds}}
    out = {"size": list(size), "grasps": grasps,
           "auc": {k: auc([g[k]["motion_mm"] for g in grasps.values()],
                          [g["slip"] for g in grasps.values()]) for k in kinds},
           "healthy_mean": {k: float(np.mean([g[k]["healthy"] for g in grasps.values()]))
                            for k in kinds}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
