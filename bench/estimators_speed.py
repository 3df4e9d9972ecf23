"""Per-step latency of the classical estimators at the default image sizes, with baselines.

Frames: a simulated sequence (``--dataset``, e.g. ``inhand simulate --preset small``; camera 80x120,
tactile 160x120) or, without one, a seeded textured image shifted and rotated step by step.
Each estimator is timed per ``update`` in process CPU time with OpenCV on one thread (the
machine is shared, so wall time would measure the queue) (median and 90th percentile over ``--steps`` steps after
a warm-up), beside a naive full-frame method measured in the same run on the same frames:

* optical_flow vs dense Farneback flow over the whole frame + a rigid fit to all vectors;
* tactile_slip vs full-resolution ECC from identity (no pyramid, no prediction);
* tactile_icp vs KISS-ICP on the full dense cloud (every pixel, no relief selection).

``ratio`` = baseline / estimator (above 1: the estimator is faster). Goals: flow and slip at
most 3 ms a step, ICP at most 25 ms. Prints JSON.

    python bench/estimators_speed.py --steps 60
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

GOALS_MS = {"optical_flow": 3.0, "tactile_slip": 3.0, "tactile_markers": None, "tactile_icp": 25.0}


def synthetic(n: int, seed: int = 0):
    """(stamps, camera (n, 80, 120), tactile (n, 160, 120), sensor) of a drifting texture."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (400, 400)).astype(np.float32), (0, 0), 4)
    tex = (tex - tex.mean()) / tex.std()

    def frame(t, h, w):
        m = cv2.getRotationMatrix2D((200, 200), 0.3 * t, 1.0)
        m[:, 2] += (0.4 * t, 0.2 * t)
        img = cv2.warpAffine(tex, m, (400, 400))[200 - h // 2:200 + h // 2, 200 - w // 2:200 + w // 2]
        return np.clip(128 + 40 * img, 0, 255).astype(np.uint8)

    s_cam, s_tac = 0.3, 0.1
    sensor = {"camera": {"height": 80, "width": 120, "hand_from_image": [[s_cam, 0, -18], [0, s_cam, -12]],
                         "finger_rects": []},
              "tactile": {"height": 160, "width": 120, "channels": 1, "mm_per_px": s_tac,
                          "hand_from_image": [[s_tac, 0, -6], [0, s_tac, -8]], "markers": False}}
    cam = np.stack([frame(t, 80, 120) for t in range(n)])
    tac = np.stack([frame(t, 160, 120) for t in range(n)])
    return np.arange(n) / 15.0, cam, tac, sensor


def load(dataset: Path | None, name: str, n: int):
    from eval.store import Dataset

    if dataset is None or not (dataset / "manifest.json").is_file():
        return synthetic(n) + ("synthetic",)
    ds = Dataset.open(dataset)
    name = name if name in ds.names else ds.names[0]
    seq = ds.load(name)
    return (seq.stamps[:n], seq.camera[:n], seq.tactile[:n], seq.meta["sensor"], f"{dataset}:{name}")


def clock() -> float:
    """CPU seconds of this process: on a machine shared with other jobs, wall time measures
    the queue; with OpenCV on one thread, CPU time is the step's own latency."""
    return time.process_time()


def time_estimator(est, stamps, frames, field, warmup: int = 3) -> np.ndarray:
    from fusion.protocols import Frame

    est.reset(first_frame=Frame(0, float(stamps[0]), **{field: frames[0]}))
    out = []
    for t in range(1, len(frames)):
        frame = Frame(t, float(stamps[t]), **{field: frames[t]})
        t0 = clock()
        est.update(frame=frame)
        out.append(clock() - t0)
    return np.asarray(out[warmup:]) * 1e3


def baseline_flow(frames) -> np.ndarray:
    import cv2

    from estimators.geometry import fit_rigid

    v, u = np.mgrid[0:frames.shape[1], 0:frames.shape[2]]
    p = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    out = []
    for a, b in zip(frames[:-1], frames[1:]):
        t0 = clock()
        flow = cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, 15, 3, 5, 1.2, 0)
        fit_rigid(p, p + flow.reshape(-1, 2))
        out.append(clock() - t0)
    return np.asarray(out[3:]) * 1e3


def baseline_ecc(frames) -> np.ndarray:
    import cv2

    out, crit = [], (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-5)
    for a, b in zip(frames[:-1], frames[1:]):
        a32, b32 = a.astype(np.float32), b.astype(np.float32)
        t0 = clock()
        try:
            cv2.findTransformECC(a32, b32, np.eye(2, 3, dtype=np.float32), cv2.MOTION_EUCLIDEAN, crit, None, 1)
        except cv2.error:
            pass
        out.append(clock() - t0)
    return np.asarray(out[3:]) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=None,
                        help="a simulated dataset (none: a seeded image)")
    parser.add_argument("--sequence", default="tape_a_combined_00")
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()
    import cv2

    from estimators.runner import build_classical

    cv2.setNumThreads(1)  # per-step latency of one stream on one core
    wall0 = time.perf_counter()
    stamps, cam, tac, sensor, source = load(args.dataset, args.sequence, args.steps + 1)
    dense_icp = {"grid_step_px": 1, "map_step_px": 1, "relief_percentile": 0.0, "search_rotation": 0.0}
    runs = {
        "optical_flow": (build_classical("optical_flow", sensor), cam, "camera", lambda: baseline_flow(cam)),
        "tactile_slip": (build_classical("tactile_slip", sensor), tac, "tactile", lambda: baseline_ecc(tac)),
        "tactile_icp": (build_classical("tactile_icp", sensor), tac, "tactile",
                        lambda: time_estimator(build_classical("tactile_icp", sensor, dense_icp), stamps, tac, "tactile")),
    }
    result = {"source": source, "steps": int(len(stamps) - 1), "clock": "process CPU time, cv2 on 1 thread",
              "load_average_1min": float(__import__("os").getloadavg()[0]), "estimators": {}}
    for name, (est, frames, field, baseline) in runs.items():
        ours, base = time_estimator(est, stamps, frames, field), baseline()
        goal = GOALS_MS.get(name)
        result["estimators"][name] = {
            "median_ms": float(np.median(ours)), "p90_ms": float(np.percentile(ours, 90)),
            "baseline_median_ms": float(np.median(base)),
            "ratio": float(np.median(base) / np.median(ours)), "goal_ms": goal,
            "meets_goal": None if goal is None else bool(np.median(ours) <= goal)}
    result["wall_s"] = time.perf_counter() - wall0
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
