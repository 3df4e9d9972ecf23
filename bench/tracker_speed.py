"""Per-update latency of the trackers over a long synthetic grasp; prints JSON.

One "update" = what a planner pays per step: ``advance`` + every measurement of the step +
reading the newest estimate (``current``). The grasp has an odometry measurement every step and
a keyframe measurement spanning ``--span`` steps every third step. Latencies are wall-clock and
thread CPU time (the latter is blind to the scheduler preempting us on a shared machine); the
trackers run in lock-step so that outside load falls on all of them alike.

Compared in the same run:
  isam2_lag  FactorGraphTracker(lag=L) (QR, the default; ``isam2_lag_cholesky`` beside it)
             vs  isam2_full  FactorGraphTracker() (no marginalisation, the naive baseline: its
             cost grows with the chain; --baseline-steps N runs it on the first N steps only)
  ekf        EKFTracker(backend="numpy")  vs  ekf_filterpy  EKFTracker(backend="filterpy")

Usage: python bench/tracker_speed.py [--steps 10000] [--lag 30] [--baseline-steps N]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from fusion import se2
from fusion.trackers import EKFTracker, FactorGraphTracker, exact_start
from fusion.types import Measurement


def grasp(steps: int, span: int, seed: int = 0) -> list[list[Measurement]]:
    """Measurements grouped by step (index 1..steps) along a random smooth in-hand motion."""
    rng = np.random.default_rng(seed)
    d = np.column_stack([rng.normal(0.2, 0.05, steps), rng.normal(0.0, 0.05, steps),
                         rng.normal(0.0, 0.002, steps)])
    truth = se2.cumulative_compose(d)
    cov = np.diag([0.01, 0.01, 1e-5])
    out = []
    for t in range(1, steps + 1):
        noise = rng.multivariate_normal(np.zeros(3), cov, size=2)
        step = [Measurement(mean=se2.compose(d[t - 1], noise[0]), covariance=cov, i0=t - 1, i1=t,
                            t0=t - 1.0, t1=float(t), source="odometry")]
        if t > span and t % 3 == 0:
            z = se2.compose(se2.between(truth[t - span], truth[t]), noise[1])
            step.append(Measurement(mean=z, covariance=cov * span, i0=t - span, i1=t,
                                    t0=float(t - span), t1=float(t), source="keyframe"))
        out.append(step)
    return out


def _stats(ns: np.ndarray) -> dict:
    return {"median": float(np.median(ns) / 1e6), "p99": float(np.percentile(ns, 99) / 1e6)}


def run(trackers: dict, steps: list[list[Measurement]], limits: dict[str, int]) -> dict:
    """Time every tracker in lock-step (step k of all, then step k + 1), so that load from other
    processes falls on all of them alike and the ratios stay fair. ``limits``: steps per tracker."""
    for tr in trackers.values():
        tr.start(prior=exact_start(), index=0)
    wall = {k: [] for k in trackers}
    cpu = {k: [] for k in trackers}
    for k, ms in enumerate(steps):
        for name, tr in trackers.items():
            if k >= limits[name]:
                continue
            w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            tr.advance(index=k + 1, stamp=float(k + 1))
            for m in ms:
                tr.add(measurement=m)
            tr.current()
            wall[name].append(time.perf_counter_ns() - w0)
            cpu[name].append(time.thread_time_ns() - c0)
    out = {}
    for name, tr in trackers.items():
        c = tr.health.counters()
        out[name] = {"steps": len(wall[name]), "wall_ms": _stats(np.array(wall[name])),
                     "cpu_ms": _stats(np.array(cpu[name])), "accepted": c.accepted,
                     "rejected": c.rejected_outlier + c.rejected_stale + c.rejected_solver}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--span", type=int, default=10)
    ap.add_argument("--lag", type=int, default=30)
    ap.add_argument("--baseline-steps", type=int, default=None, help="default: all steps")
    args = ap.parse_args()
    data = grasp(args.steps, args.span)
    slots = max(8, args.span + 2)
    trackers = {
        "isam2_lag": FactorGraphTracker(lag=args.lag, keep_history=False),
        "isam2_lag_cholesky": FactorGraphTracker(lag=args.lag, keep_history=False, factorization="CHOLESKY"),
        "isam2_full": FactorGraphTracker(keep_history=False),
        "ekf": EKFTracker(backend="numpy", slots=slots),
        "ekf_filterpy": EKFTracker(backend="filterpy", slots=slots),
    }
    limits = {k: args.steps for k in trackers}
    limits["isam2_full"] = args.baseline_steps or args.steps
    res = run(trackers, data, limits)
    res["speedup"] = {f"{a}_vs_{b}_{clock}_{q}": res[b][f"{clock}_ms"][q] / res[a][f"{clock}_ms"][q]
                      for a, b in (("isam2_lag", "isam2_full"), ("ekf", "ekf_filterpy"))
                      for clock in ("wall", "cpu") for q in ("median", "p99")}
    res["goals"] = {f"{name}_{clock}_p99<={goal}ms": res[name][f"{clock}_ms"]["p99"] <= goal
                    for name, goal in (("isam2_lag", 2.0), ("ekf", 0.1)) for clock in ("wall", "cpu")}
    res["config"] = {**vars(args), "python": platform.python_version(), "machine": platform.machine()}
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
