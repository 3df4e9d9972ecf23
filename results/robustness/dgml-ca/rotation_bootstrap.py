"""The fault matrix (eval.experiments.robustness) with the paired bootstrap over grasps of the
per-grasp *rotation* ATE as well (classical-only graph minus everything graph, deg; the matrix
itself bootstraps translation only), without the drift scenario:

    PYTHONPATH=. python results/robustness/dgml-ca/rotation_bootstrap.py --data DATA \
      --checkpoint dgml/pretrained/extensions/dgml-ca.pt --out OUT --max-sequences 32 \
      --scenarios tactile_noise

Writes OUT/robustness.{json,md} as the matrix does and OUT/rotation_bootstrap.json."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

from eval.experiments import robustness as rob
from eval.experiments.robustness_stats import paired_bootstrap
from eval.metrics import ate

EVERYTHING = "graph/dgml+optical_flow+tactile_slip+tactile_icp"
CLASSICAL = "graph/optical_flow+tactile_slip+tactile_icp"
KEPT: dict = {}


def _per_grasp(kept):
    KEPT.update(kept)
    return _orig(kept)


_orig = rob.per_grasp_ate
rob.per_grasp_ate = _per_grasp
rob.run_robustness = functools.partial(rob.run_robustness, drift_source="")

if __name__ == "__main__":
    rob.main(sys.argv[1:])
    out = Path(sys.argv[sys.argv.index("--out") + 1])
    res = {}
    for scen in sorted({s for _, s, _ in KEPT}):
        per = {k: {g: ate(t.poses, r).rot_rmse for (s, sc, g), (t, r) in KEPT.items()
                   if s == k and sc == scen} for k in (CLASSICAL, EVERYTHING)}
        b = paired_bootstrap(per[CLASSICAL], per[EVERYTHING])
        res[scen] = {k.replace("_mm", "_deg"): v for k, v in b.items()}
    (out / "rotation_bootstrap.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
