"""Gate values and window NEES of a DGML checkpoint on corrupted eval_known grasps, blind steps
not inflated at all ({camera: 0, tactile: 0}): the evidence behind a per-modality blind inflation
(docs/robustness.md section 6; dgml-ca's setting in estimators/calibration/sim-learned.json):

    PYTHONPATH=. python results/robustness/dgml-ca/blind_setting.py dgml/pretrained/extensions/dgml-ca.pt DATA 16 OUT/gate_known.json
"""
import json, sys
import numpy as np
from dgml.data import evenly_spaced
from dgml.runtime import set_threads
from estimators.dgml import DGMLEstimator
from eval.corruptions import corrupt_sequence, parse
from eval.experiments.tracking import reference_poses, run_estimator
from eval.store import Dataset
from fusion import se2

ckpt, data, n, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
set_threads(1)
ds = Dataset.open(data)
names = evenly_spaced(ds.split("eval_known"), n)
conds = {"clean": None, "camera_uniform_noise": "camera:uniform_noise",
         "tactile_uniform_noise": "tactile:uniform_noise", "camera_blackout_mid": "camera:blackout(at=0.5)",
         "camera_gauss1500": "camera:gaussian_noise(variance=1500)"}
est = DGMLEstimator.from_checkpoint(ckpt, blind_inflation={"camera": 0.0, "tactile": 0.0})
res = {}
for c, spec in conds.items():
    nees, alpha, err2, var, blind, hs = [], [], [], [], [], []
    for name in names:
        seq = ds.load(name)
        if spec:
            seq = corrupt_sequence(seq, parse(spec), seed=0)
        ref = reference_poses(seq)
        for m in run_estimator(est, seq):
            e = se2.log(se2.between(se2.between(ref[m.i0], ref[m.i1]), m.mean))
            hs.append(m.health)
            nees.append(float(e @ np.linalg.solve(m.covariance, e)))
            alpha.append(m.extras["alpha"]); err2.append(e ** 2); var.append(np.diag(m.covariance))
            blind.append(any(f.startswith(("camera_", "tactile_")) and ("noise" in f or "blackout" in f) for f in m.health))
    res[c] = {"windows": len(nees), "nees_mean": float(np.mean(nees)), "nees_median": float(np.median(nees)),
              "coverage95": float(np.mean(np.array(nees) <= 7.8147)), "alpha_mean": float(np.mean(alpha)),
              "rms_err": np.sqrt(np.mean(err2, 0)).tolist(), "claimed_std": np.sqrt(np.mean(var, 0)).tolist(),
              "blind_flagged_share": float(np.mean(blind)),
              "flagged": {"n": int(np.sum(blind)), "nees_mean": float(np.mean(np.array(nees)[np.array(blind)])) if any(blind) else None,
                          "alpha_mean": float(np.mean(np.array(alpha)[np.array(blind)])) if any(blind) else None,
                          "coverage95": float(np.mean(np.array(nees)[np.array(blind)] <= 7.8147)) if any(blind) else None,
                          "rms_err": np.sqrt(np.mean(np.array(err2)[np.array(blind)], 0)).tolist() if any(blind) else None},
              "health": sorted({f for h in hs for f in h})}
    print(c, json.dumps(res[c]), flush=True)
json.dump(res, open(out, "w"), indent=1)
