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

Fixed-lag graphs also report ``smoother_at_step``: iSAM2's variables, factor slots and live
factors at steps 100, 1000, 3000 and the last. ``--stream keyframes`` also reports ``windows``: CPU median / p99 around steps 100, 3000 and the
last step (200 steps each where the grasp has them) and their ratios, and ``same_trajectory``:
the largest difference of the newest pose between ``graph_lag`` and ``graph_lag_before``.
``graph_lag_split`` / ``graph_lag_cholesky_split`` (``GraphLagSplit``) report ``backend``: the
CPU of the step's GTSAM calls apart from the rest (Python), the back-end's floor.

Compared in the same run (``*_plain``: the same tracker with ``gate_chi2=None``, i.e. without
the robust fusion step, so ``speedup[graph_lag_vs_graph_lag_plain_*]`` < 1 is its cost):
  graph_lag  FactorGraphTracker(lag=L) (QR, the default; ``graph_lag_cholesky`` beside it)
             vs  graph_full  FactorGraphTracker() (no marginalisation, the naive baseline: its
             cost grows with the chain; --baseline-steps N runs it on the first N steps only)
             and graph_lag_before  the same as graph_lag was before its cost was made flat
             (``GraphLagBefore``: iSAM2 leaves marginalised factors' slots empty, one joint
             marginal query per measurement projected by the robust step)
  ekf        EKFTracker(backend="numpy")  vs  ekf_filterpy  EKFTracker(backend="filterpy")

Usage: python bench/tracker_speed.py [--steps 10000] [--lag 30] [--baseline-steps N]
                                     [--stream simple|keyframes] [--keyframe-life 50,200]
                                     [--trackers graph_lag,graph_lag_before,ekf] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import gtsam
import numpy as np

from common.atomic import emit_json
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


class GraphLagBefore(FactorGraphTracker):
    """``FactorGraphTracker(lag=L)`` as it was before the flat-cost work, for ratios in the same
    run: iSAM2 parameters without ``findUnusedFactorSlots`` (its factor list grows by ~7 empty
    slots per step) and no per-step joint-marginal prefetch (one Bayes-tree query per
    projected measurement). Same estimates up to rounding."""

    def _new_smoother(self):
        params = gtsam.ISAM2Params()
        params.relinearizeSkip = self.relinearize_skip
        params.setFactorization(self.factorization)
        return gtsam.IncrementalFixedLagSmoother(float(self.lag), params)

    def _prefetch_joint(self) -> None:
        return None


class _Clocked:
    """A GTSAM object whose every method call adds its thread CPU time to ``clock[0]`` (ns);
    the ISAM2 that ``getISAM2`` returns is clocked too."""

    def __init__(self, obj, clock: list[int]) -> None:
        self._obj, self._clock = obj, clock

    def __getattr__(self, name: str):
        f = getattr(self._obj, name)
        if not callable(f):
            return f

        def timed(*args, **kwargs):
            c0 = time.thread_time_ns()
            out = f(*args, **kwargs)
            self._clock[0] += time.thread_time_ns() - c0
            return _Clocked(out, self._clock) if name == "getISAM2" else out
        return timed


class GraphLagSplit(FactorGraphTracker):
    """``FactorGraphTracker(lag=L)`` with its GTSAM calls clocked (update, joint and single
    marginals, estimates): the back-end's own share of a step, the floor under the tracker's
    cost that no Python-side work can lower. Its total is slightly above ``graph_lag``'s (one
    clock read per call), so it is reported apart."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.backend_ns = [0]

    def _new_smoother(self):
        return _Clocked(super()._new_smoother(), self.backend_ns)


def _stats(ns: np.ndarray) -> dict:
    return {"median": float(np.median(ns) / 1e6), "p99": float(np.percentile(ns, 99) / 1e6)}


def run(trackers: dict, steps: list[list[Measurement]], limits: dict[str, int]) -> dict:
    """Time every tracker in lock-step (step k of all, then step k + 1), so that load from other
    processes falls on all of them alike and the ratios stay fair. ``limits``: steps per tracker."""
    for tr in trackers.values():
        tr.start(prior=exact_start(), index=0)
    wall = {k: [] for k in trackers}
    cpu = {k: [] for k in trackers}
    poses = {k: [] for k in trackers}
    backend = {k: [] for k, tr in trackers.items() if hasattr(tr, "backend_ns")}
    sizes: dict[str, dict] = {}
    for k, ms in enumerate(steps):
        for name, tr in trackers.items():
            if k >= limits[name]:
                continue
            b0 = tr.backend_ns[0] if name in backend else 0
            w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            tr.advance(index=k + 1, stamp=float(k + 1))
            for m in ms:
                tr.add(measurement=m)
            pose, _ = tr.current()
            wall[name].append(time.perf_counter_ns() - w0)
            cpu[name].append(time.thread_time_ns() - c0)
            poses[name].append(pose)
            if name in backend:
                backend[name].append(tr.backend_ns[0] - b0)
            if k + 1 in (100, 1000, 3000, len(steps)) and getattr(tr, "lag", None):
                sizes.setdefault(name, {})[str(k + 1)] = _smoother_size(tr)
    out = {name: _summary(tr, np.array(cpu[name]), np.array(wall[name])) for name, tr in trackers.items()}
    for name, by_step in sizes.items():
        out[name]["smoother_at_step"] = by_step
    for name, ns in backend.items():
        out[name]["backend"] = _backend_share(np.array(ns), np.array(cpu[name]))
    if "ekf" in out and "windows" in out["ekf"]:
        _against_ekf(out)
    if "graph_lag" in poses and "graph_lag_before" in poses:
        a, b = np.array(poses["graph_lag"]), np.array(poses["graph_lag_before"])
        n = min(len(a), len(b))
        out["same_trajectory"] = {"graph_lag_vs_graph_lag_before_max_abs": np.abs(a[:n] - b[:n]).max(axis=0).tolist(),
                                  "units": "mm, mm, rad (newest pose after every step)"}
    return out


def _backend_share(ns: np.ndarray, total: np.ndarray) -> dict:
    """The GTSAM calls' CPU ms per step (median / p99) over the whole run and the last 200
    steps, beside the rest of the step (Python: robust step, bookkeeping)."""
    out = {}
    for label, sl in (("all", slice(None)), ("last_200", slice(-200, None))):
        out[f"gtsam_cpu_ms_{label}"] = _stats(ns[sl])
        out[f"python_cpu_ms_{label}"] = _stats(total[sl] - ns[sl])
    return out


def _smoother_size(tr) -> dict:
    """What a fixed-lag graph's iSAM2 holds (outside the timed part): variables, factor slots
    and the live factors among them."""
    isam = tr._sm.getISAM2()
    f = isam.getFactorsUnsafe()
    return {"variables": int(isam.getLinearizationPoint().size()), "factor_slots": int(f.size()),
            "live_factors": sum(1 for j in range(f.size()) if f.exists(j))}


def _against_ekf(out: dict) -> None:
    """Each graph window's median over the EKF's in the same steps (the EKF's cost is flat by
    construction, fixed clone slots): a load-drift control for the flat-cost ratios on a shared
    machine, where outside load changes over a 10 000-step run."""
    ekf = out["ekf"]["windows"]
    for name, res in out.items():
        win = res.get("windows")
        if name == "ekf" or win is None:
            continue
        rel = {k: win[k]["median"] / ekf[k]["median"] for k in win if k.startswith("cpu_ms_around_") and k in ekf}
        first = rel.get("cpu_ms_around_100")
        win["median_over_ekf"] = rel
        win.update({f"ratio_over_ekf_{k.rsplit('_', 1)[1]}_vs_100": v / first
                    for k, v in rel.items() if first and k != "cpu_ms_around_100"})


def _window(ns: np.ndarray, step: int) -> np.ndarray:
    """CPU times around ``step``: steps [step - 100, step + 100) clipped to [50, len)."""
    lo = max(50, min(step, len(ns)) - 100)
    return ns[lo:min(len(ns), lo + 200)]


def _summary(tr, ns: np.ndarray, wall: np.ndarray) -> dict:
    c = tr.health.counters()
    out = {"steps": len(wall), "wall_ms": _stats(wall), "cpu_ms": _stats(ns), "accepted": c.accepted,
           "rejected": c.rejected_outlier + c.rejected_stale + c.rejected_solver,
           "rejected_stale": c.rejected_stale, "rejected_outlier": c.rejected_outlier,
           "downweighted": c.downweighted, "disagreements": c.disagreements}
    if len(ns) >= 300:
        early, late = ns[50:150], ns[-100:]
        out["flat"] = {"cpu_median_ms_steps_50_150": float(np.median(early) / 1e6),
                       "cpu_median_ms_last_100": float(np.median(late) / 1e6),
                       "ratio_last_vs_100": float(np.median(late) / np.median(early))}
        marks = [s for s in (100, 3000) if s < len(ns) - 100] + [len(ns)]
        win = {f"cpu_ms_around_{s}": _stats(_window(ns, s)) for s in marks}
        base = win["cpu_ms_around_100"]["median"]
        win.update({f"ratio_median_{s}_vs_100": win[f"cpu_ms_around_{s}"]["median"] / base for s in marks[1:]})
        out["windows"] = win
    if hasattr(tr, "slots"):
        out["slots"] = tr.slots
    return out


def _goals(res: dict) -> dict:
    goals = {f"{name}_{clock}_p99<={goal}ms": res[name][f"{clock}_ms"]["p99"] <= goal
             for name, goal in (("graph_lag", 2.0), ("ekf", 0.1)) if name in res
             for clock in ("wall", "cpu")}
    for name in ("graph_lag", "ekf"):
        if name not in res:
            continue
        goals[f"{name}_stale==0"] = res[name]["rejected_stale"] == 0
        win = res[name].get("windows", {})
        last = max((k for k in win if k.startswith("cpu_ms_around_")), key=lambda k: int(k.rsplit("_", 1)[1]),
                   default=None)
        if last is not None:   # issue 13: p99 <= 2 ms at the last step, step 3000 within 20 % of step 100
            goals[f"{name}_cpu_p99_around_last<=2ms"] = win[last]["p99"] <= 2.0
        if "ratio_median_3000_vs_100" in win:
            goals[f"{name}_flat_3000_vs_100_within_20%"] = abs(win["ratio_median_3000_vs_100"] - 1.0) <= 0.2
    return goals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--span", type=int, default=10)
    ap.add_argument("--lag", type=int, default=30)
    ap.add_argument("--baseline-steps", type=int, default=None, help="default: all steps")
    ap.add_argument("--stream", choices=("simple", "keyframes"), default="simple")
    ap.add_argument("--keyframe-life", default="50,200", help="min,max steps a keyframe lives")
    ap.add_argument("--trackers", default=None, help="comma-separated subset (default: all)")
    ap.add_argument("--out", default=None, help="also write the JSON to this file (atomically)")
    args = ap.parse_args()
    life = tuple(int(v) for v in args.keyframe_life.split(","))
    data = grasp(args.steps, args.span) if args.stream == "simple" else keyframe_grasp(args.steps, life)
    slots = max(8, args.span + 2) if args.stream == "simple" else 24   # keyframes: the default
    trackers = {
        "graph_lag": FactorGraphTracker(lag=args.lag, keep_history=False),
        "graph_lag_before": GraphLagBefore(lag=args.lag, keep_history=False),
        "graph_lag_cholesky": FactorGraphTracker(lag=args.lag, keep_history=False, factorization="CHOLESKY"),
        "graph_lag_split": GraphLagSplit(lag=args.lag, keep_history=False),
        "graph_lag_cholesky_split": GraphLagSplit(lag=args.lag, keep_history=False, factorization="CHOLESKY"),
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
    load_before = os.getloadavg()
    res = run(trackers, data, limits)
    res["speedup"] = {f"{a}_vs_{b}_{clock}_{q}": res[b][f"{clock}_ms"][q] / res[a][f"{clock}_ms"][q]
                      for a, b in (("graph_lag", "graph_full"), ("graph_lag", "graph_lag_before"),
                                   ("ekf", "ekf_filterpy"),
                                   ("graph_lag", "graph_lag_plain"), ("ekf", "ekf_plain"))
                      if a in res and b in res
                      for clock in ("wall", "cpu") for q in ("median", "p99")}
    res["goals"] = _goals(res)
    res["config"] = {**vars(args), "python": platform.python_version(), "machine": platform.machine(),
                     "load_average_1_5_15_before": load_before, "load_average_1_5_15_after": os.getloadavg()}
    emit_json(res, args.out, indent=2)


if __name__ == "__main__":
    main()
