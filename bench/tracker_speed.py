"""Per-update latency of the trackers over a long synthetic grasp; prints JSON.

One "update" = what a planner pays per step: ``advance`` + every measurement of the step +
reading the newest estimate (``current``, which resolves the step's robust fusion). Streams:
``--stream simple``: an odometry measurement every step and a keyframe measurement spanning
``--span`` steps every third step. ``--stream keyframes``: odometry every step, a 20-step
sliding window (DGML-like) and three keyframe estimators whose keyframes live
``--keyframe-life`` steps (default 50-200, drawn per keyframe): keyframes older than the lag.
Reported per tracker: ``rejected_stale`` (measurements dropped; the goal is 0) and
``flat``: median per-step CPU time around step 100 vs over the last 100 steps (ratio). Latencies are wall-clock and
thread CPU time (the latter is blind to the scheduler preempting us on a shared machine); the
trackers run in lock-step so that outside load falls on all of them alike.

Compared in the same run (``*_plain``: the same tracker with ``gate_chi2=None``, i.e. without
the robust fusion step, so ``speedup[graph_lag_vs_graph_lag_plain_*]`` < 1 is its cost):
  graph_lag  FactorGraphTracker(lag=L) (QR, the default; ``graph_lag_cholesky`` beside it)
             vs  graph_full  FactorGraphTracker() (no marginalisation, the naive baseline: its
             cost grows with the chain; --baseline-steps N runs it on the first N steps only)
  ekf        EKFTracker(backend="numpy")  vs  ekf_filterpy  EKFTracker(backend="filterpy")

Usage: python bench/tracker_speed.py [--steps 10000] [--lag 30] [--baseline-steps N]
                                     [--stream simple|keyframes] [--keyframe-life 50,200]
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


def keyframe_grasp(steps: int, life: tuple[int, int], seed: int = 0) -> list[list[Measurement]]:
    """Odometry + a sliding 20-step window + three keyframe estimators (keyframe lives drawn
    in ``life``), grouped by step 1..steps, along a random smooth in-hand motion."""
    rng = np.random.default_rng(seed)
    d = np.column_stack([rng.normal(0.2, 0.05, steps), rng.normal(0.0, 0.05, steps),
                         rng.normal(0.0, 0.002, steps)])
    truth = se2.cumulative_compose(d)
    cov = np.diag([0.01, 0.01, 1e-6])
    kf = {f"keyframe{k}": (0, int(rng.integers(life[0], life[1] + 1))) for k in range(3)}
    out = []
    for t in range(1, steps + 1):
        noise = rng.multivariate_normal(np.zeros(3), cov, size=5)
        w0 = max(0, t - 19)
        step = [Measurement(mean=se2.compose(d[t - 1], noise[0]), covariance=cov, i0=t - 1, i1=t,
                            t0=t - 1.0, t1=float(t), source="odometry"),
                Measurement(mean=se2.compose(se2.between(truth[w0], truth[t]), noise[1]), covariance=4 * cov,
                            i0=w0, i1=t, t0=float(w0), t1=float(t), source="window")]
        for j, (name, (k, span)) in enumerate(kf.items()):
            step.append(Measurement(mean=se2.compose(se2.between(truth[k], truth[t]), noise[2 + j]),
                                    covariance=2 * cov, i0=k, i1=t, t0=float(k), t1=float(t), source=name))
            if t - k >= span:   # renew: the current frame becomes the keyframe
                kf[name] = (t, int(rng.integers(life[0], life[1] + 1)))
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
        ns = np.array(cpu[name])
        early, late = ns[50:150], ns[-100:]
        out[name] = {"steps": len(wall[name]), "wall_ms": _stats(np.array(wall[name])),
                     "cpu_ms": _stats(ns), "accepted": c.accepted,
                     "rejected": c.rejected_outlier + c.rejected_stale + c.rejected_solver,
                     "rejected_stale": c.rejected_stale, "rejected_outlier": c.rejected_outlier,
                     "downweighted": c.downweighted, "disagreements": c.disagreements}
        if len(ns) >= 300:
            out[name]["flat"] = {"cpu_median_ms_steps_50_150": float(np.median(early) / 1e6),
                                 "cpu_median_ms_last_100": float(np.median(late) / 1e6),
                                 "ratio_last_vs_100": float(np.median(late) / np.median(early))}
        if hasattr(tr, "slots"):
            out[name]["slots"] = tr.slots
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--span", type=int, default=10)
    ap.add_argument("--lag", type=int, default=30)
    ap.add_argument("--baseline-steps", type=int, default=None, help="default: all steps")
    ap.add_argument("--stream", choices=("simple", "keyframes"), default="simple")
    ap.add_argument("--keyframe-life", default="50,200", help="min,max steps a keyframe lives")
    ap.add_argument("--trackers", default=None, help="comma-separated subset (default: all)")
    args = ap.parse_args()
    life = tuple(int(v) for v in args.keyframe_life.split(","))
    data = grasp(args.steps, args.span) if args.stream == "simple" else keyframe_grasp(args.steps, life)
    slots = max(8, args.span + 2) if args.stream == "simple" else 24   # keyframes: the default
    trackers = {
        "graph_lag": FactorGraphTracker(lag=args.lag, keep_history=False),
        "graph_lag_cholesky": FactorGraphTracker(lag=args.lag, keep_history=False, factorization="CHOLESKY"),
        "graph_full": FactorGraphTracker(keep_history=False),
        "ekf": EKFTracker(backend="numpy", slots=slots),
        "ekf_filterpy": EKFTracker(backend="filterpy", slots=slots),
        # the same without robust fusion (gate_chi2=None: every measurement fused as it comes)
        "graph_lag_plain": FactorGraphTracker(lag=args.lag, keep_history=False, gate_chi2=None),
        "ekf_plain": EKFTracker(backend="numpy", slots=slots, gate_chi2=None),
    }
    if args.trackers:
        trackers = {k: trackers[k] for k in args.trackers.split(",")}
    limits = {k: args.steps for k in trackers}
    limits["graph_full"] = args.baseline_steps or args.steps
    res = run(trackers, data, limits)
    res["speedup"] = {f"{a}_vs_{b}_{clock}_{q}": res[b][f"{clock}_ms"][q] / res[a][f"{clock}_ms"][q]
                      for a, b in (("graph_lag", "graph_full"), ("ekf", "ekf_filterpy"),
                                   ("graph_lag", "graph_lag_plain"), ("ekf", "ekf_plain"))
                      if a in res and b in res
                      for clock in ("wall", "cpu") for q in ("median", "p99")}
    res["goals"] = {f"{name}_{clock}_p99<={goal}ms": res[name][f"{clock}_ms"]["p99"] <= goal
                    for name, goal in (("graph_lag", 2.0), ("ekf", 0.1)) if name in res
                    for clock in ("wall", "cpu")}
    res["goals"].update({f"{name}_stale==0": res[name]["rejected_stale"] == 0
                         for name in ("graph_lag", "ekf") if name in res})
    res["config"] = {**vars(args), "python": platform.python_version(), "machine": platform.machine()}
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
