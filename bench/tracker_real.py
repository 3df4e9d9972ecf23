"""Tracker cost on the measurement streams the shipped estimators produce on long grasps; JSON.

``bench/tracker_speed.py`` times the trackers on synthetic streams. This bench feeds them what
a planner's tracker actually receives: DGML's windows (with its learned chain and motion term),
optical flow's, tactile slip's and tactile ICP's keyframe measurements (loop closures to the
contact frame included), computed once per grasp by the sources of the fault matrix
(:mod:`eval.experiments.components`, one thread), then streamed step by step through each
tracker in lock-step (step k of all, in an order rotated every step, then k + 1), timing
``advance`` + the step's measurements + ``estimate`` (thread CPU time), as
``eval.experiments.tracker_adapters`` runs them.

    python bench/tracker_real.py --data LONG [--grasps a,b] [--trackers graph,graph_lag,ekf] \
        [--lag 30] [--baseline-src BASE [--rounds 2 | --lockstep]] \
        [--out results/speed/tracker_real_long.json]

Trackers: ``graph`` (the factory default: iSAM2, no lag, ``pin_start`` on since it became the
default), ``graph_lag`` (fixed lag ``--lag``), ``graph_pinned`` (``pin_start=True``: loop
closures to the exact start as unary factors; a baseline tree from before the default changed
runs it as ``graph``'s counterpart), ``graph_unpinned`` (``pin_start=False``) and ``ekf`` (the
factory's EKF), each from ``estimators.factory.build_tracker``. Per tracker and grasp: CPU
median / p90 / p99 / max, windows of 200 steps around step 100, the middle and the end with the
end-over-100 median ratio, stale drops, the in-hand ATE of the online estimates, the ANEES and
95 % coverage of their motion since contact, and what the slowest 1 % of steps have in common
(a measurement reaching back more than ``--far`` steps; a DGML window).

With ``--baseline-src BASE`` (a source tree, e.g. ``git worktree add BASE <commit>``) the same
stream is also timed on BASE's trackers: every timing then runs in a fresh interpreter per side
and round (BASE first on its import path for the baseline), the sides alternating (new, base,
base, new, ...) so that load drift falls on both; a step's CPU time is its median over
``--rounds``. Per tracker, ``baseline`` holds BASE's figures, ``ratio_median`` / ``ratio_p99``
(baseline over new) and ``max_pose_diff`` (largest |difference| of the online estimates, mm /
mm / rad). Children of two trees swing by about 15 % between runs on a shared machine (the same
EKF code read 1.13-1.32x in one run and 0.88-1.10x in the next), so ``--lockstep`` times both
trees in this one process instead: BASE's ``fusion`` is imported beside this tree's
(:func:`common.srctree.import_beside`), every tracker of both sides advanced step by step in
rotated order, BASE's trackers built with the same settings less those their constructor lacks
(``baseline_settings_dropped``); ``--rounds`` does not apply.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from common.atomic import emit_json
from common.srctree import child_env, describe, import_beside

EVERY = ("dgml", "optical_flow", "tactile_slip", "tactile_icp")
TRACKERS = ("graph", "graph_lag", "graph_pinned", "graph_unpinned", "ekf")


def sources(data, checkpoint: Path) -> dict:
    """The fault matrix's four sources (DGML with its learned chain term)."""
    from eval.experiments import components
    from eval.experiments.robustness import with_learned_chain

    classical, _ = components.classical_sources()
    preds, _, _ = components.dgml_predictors([checkpoint])
    dgml, _ = components.dgml_source(preds.get("dgml"), checkpoint, data)
    return with_learned_chain({**dgml, **classical}, checkpoint=checkpoint)


def time_trackers(configs: dict, by_end: dict, stamps: np.ndarray) -> dict:
    """Per tracker: (T-1,) CPU ms per step, (T, 3) in-hand changes, (T, 3, 3), health counters."""
    from estimators.factory import build_tracker
    from fusion.trackers.base import exact_start

    return time_built({k: (build_tracker(c), exact_start, by_end) for k, c in configs.items()}, stamps)


def time_built(built: dict, stamps: np.ndarray) -> dict:
    """:func:`time_trackers` on ``{name: (tracker, exact_start, by_end)}``: each tracker with
    its own tree's start and measurement values, all advanced step by step in lock-step."""
    n = len(stamps)
    out = {k: {"cpu": [], "dp": np.zeros((n, 3)), "cov": np.zeros((n, 3, 3))} for k in built}
    for k, (tr, start, _) in built.items():
        tr.start(prior=start(float(stamps[0])), index=0)
        e = tr.estimate(index=0)
        out[k]["dp"][0], out[k]["cov"][0] = e.pose, e.covariance
    names = list(built)
    for t in range(1, n):
        for k in names[t % len(names):] + names[:t % len(names)]:   # rotated: no tracker always first
            tr, _, ms = built[k]
            c = time.thread_time_ns()
            tr.advance(index=t, stamp=float(stamps[t]))
            for m in ms.get(t, ()):
                tr.add(measurement=m)
            e = tr.estimate(index=t)
            out[k]["cpu"].append((time.thread_time_ns() - c) / 1e6)
            out[k]["dp"][t], out[k]["cov"][t] = e.pose, e.covariance
    for k, (tr, _, _) in built.items():
        out[k]["counters"] = tr.health.counters()
    return out


def tracker_configs(names: list[str], lag: int) -> dict:
    from estimators.factory import TrackerConfig

    every = {"graph": TrackerConfig(), "graph_lag": TrackerConfig(lag=lag),
             "graph_pinned": TrackerConfig(pin_start=True),
             "graph_unpinned": TrackerConfig(pin_start=False), "ekf": TrackerConfig(backend="ekf")}
    return {k: every[k] for k in names}


def in_child(payload: Path, *, src: Path | None) -> dict:
    """:func:`time_trackers` on ``payload``'s stream in a fresh interpreter (``src`` first on its
    import path: the trackers it builds are that tree's)."""
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", str(payload)],
                         capture_output=True, text=True, env=child_env(src), check=False)
    if out.returncode != 0:
        raise RuntimeError(f"tracker_real worker (src {src}) failed:\n{out.stderr[-4000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    return {k: {"cpu": np.asarray(r["cpu"]), "dp": np.asarray(r["dp"]), "cov": np.asarray(r["cov"]),
                "counters": SimpleNamespace(**r["counters"])} for k, r in res.items()}


def worker(payload: Path) -> None:
    """The child's side of :func:`in_child`: one JSON line on stdout."""
    import dataclasses

    from dgml.runtime import set_threads

    set_threads(1)
    with open(payload, "rb") as fh:
        job = pickle.load(fh)   # written by this bench's parent a moment ago
    res = time_trackers(tracker_configs(job["trackers"], job["lag"]), job["by_end"], job["stamps"])
    print(json.dumps({k: {"cpu": r["cpu"], "dp": r["dp"].tolist(), "cov": r["cov"].tolist(),
                          "counters": dataclasses.asdict(r["counters"])} for k, r in res.items()}))


def against_baseline(by_end: dict, stamps: np.ndarray, args) -> tuple[dict, dict]:
    """``(new, base)`` results of :func:`time_trackers`, each timed ``--rounds`` times in
    children, alternating sides; a step's CPU time is its median over the rounds."""
    runs: dict[str, list] = {"new": [], "base": []}
    with tempfile.TemporaryDirectory() as tmp:
        payload = Path(tmp) / "stream.pkl"
        with open(payload, "wb") as fh:
            pickle.dump({"by_end": by_end, "stamps": stamps, "trackers": args.trackers.split(","),
                         "lag": args.lag}, fh)
        for r in range(args.rounds):
            for side in (("new", "base") if r % 2 == 0 else ("base", "new")):
                runs[side].append(in_child(payload, src=args.baseline_src if side == "base" else None))
    return tuple({k: {**rs[0][k], "cpu": np.median([r[k]["cpu"] for r in rs], axis=0)} for k in rs[0]}
                 for rs in (runs["new"], runs["base"]))


BASE_MODULES = ("fusion.types", "fusion.trackers", "fusion.trackers.base")


def lockstep(by_end: dict, stamps: np.ndarray, args, mods: dict) -> tuple[dict, dict, dict]:
    """``(new, base, dropped)``: this tree's trackers and BASE's (``mods``: its
    :data:`BASE_MODULES` imported beside this tree's once, :func:`common.srctree.import_beside`)
    timed in one lock-step loop, step by step in rotated order, so that the machine's drift
    falls on both alike; BASE's trackers are the classes of the same name, with the same
    settings less those their constructor lacks (``dropped``, per tracker)."""
    import dataclasses
    import inspect

    from estimators.factory import build_tracker, tracker_settings
    from fusion.trackers.base import exact_start

    theirs = {t: [mods["fusion.types"].Measurement(**{f.name: getattr(m, f.name) for f in dataclasses.fields(m)})
                  for m in ms] for t, ms in by_end.items()}
    built, dropped = {}, {}
    for k, cfg in tracker_configs(args.trackers.split(","), args.lag).items():
        want, new = tracker_settings(cfg), build_tracker(cfg)
        cls = getattr(mods["fusion.trackers"], type(new).__name__)
        params = inspect.signature(cls).parameters
        dropped[k] = sorted(set(want) - set(params))
        built[f"new/{k}"] = (new, exact_start, by_end)
        built[f"base/{k}"] = (cls(**{a: v for a, v in want.items() if a in params}),
                              mods["fusion.trackers.base"].exact_start, theirs)
    res = time_built(built, stamps)
    side = lambda s: {k.split("/", 1)[1]: r for k, r in res.items() if k.startswith(s + "/")}  # noqa: E731
    return side("new"), side("base"), dropped


def compared(new: dict, base: dict, summaries: dict, by_end: dict, seq, far: int) -> dict:
    """Per tracker: BASE's summary, the baseline-over-new CPU ratios and the estimates' difference."""
    out = {}
    for k, b in base.items():
        sb = summary(b, by_end, seq, far)
        out[k] = {**sb, "ratio_median": sb["cpu_ms"]["median"] / summaries[k]["cpu_ms"]["median"],
                  "ratio_p99": sb["cpu_ms"]["p99"] / summaries[k]["cpu_ms"]["p99"],
                  "max_pose_diff": np.abs(new[k]["dp"] - b["dp"]).max(axis=0).tolist()}
    return out


def _stats(ms: np.ndarray) -> dict:
    return {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90)),
            "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


def summary(res: dict, by_end: dict, seq, far: int) -> dict:
    """One tracker's figures on one grasp (module docstring)."""
    from eval.experiments.tracker_adapters import compose_prior
    from eval.experiments.tracking import prior_of, reference_poses
    from eval.experiments.robustness_stats import motion_since_contact
    from eval.metrics import ate, consistency, nees

    cpu = np.asarray(res["cpu"])
    n = len(cpu)
    wins = {f"around_{s}": _stats(cpu[max(0, min(s, n) - 100):max(0, min(s, n) - 100) + 200])
            for s in (100, n // 2, n)}
    slow = cpu >= np.percentile(cpu, 99)
    steps = np.arange(1, n + 1)
    reach = np.array([max([t - m.i0 for m in by_end.get(t, ())] or [0]) for t in steps])
    window = np.array([any(m.source == "dgml" for m in by_end.get(t, ())) for t in steps])
    poses, _ = compose_prior(res["dp"], res["cov"], prior_of(seq))
    ref = reference_poses(seq)
    err = ate(poses, ref)
    since = consistency(nees(res["dp"][1:], res["cov"][1:], motion_since_contact(ref)[1:]))
    c = res["counters"]
    return {"cpu_ms": _stats(cpu), "windows": wins,
            "ratio_median_end_vs_100": wins[f"around_{n}"]["median"] / wins["around_100"]["median"],
            "slowest_1pct": {f"share_reaching_back_over_{far}": float(np.mean(reach[slow] > far)),
                             "share_all_steps_reaching_back": float(np.mean(reach > far)),
                             "share_dgml_window": float(np.mean(window[slow])),
                             "share_all_steps_dgml_window": float(np.mean(window))},
            "cpu_median_ms_dgml_window_steps": float(np.median(cpu[window])) if window.any() else None,
            "cpu_median_ms_other_steps": float(np.median(cpu[~window])),
            "rejected_stale": c.rejected_stale, "rejected_outlier": c.rejected_outlier,
            "accepted": c.accepted, "ate_trans_mm": float(err.trans_rmse), "ate_rot_deg": float(err.rot_rmse),
            "since_contact_anees": since["anees"], "since_contact_coverage95": since["coverage95"]}


def goals(grasps: dict) -> dict:
    """Issue 13's long-grasp goals per tracker, over every grasp: p99 <= 2 ms around the last
    step, median flat (end vs step 100 within 20 %), 0 stale."""
    out = {}
    for g in grasps.values():
        for k, r in g["trackers"].items():
            last = r["windows"][max(r["windows"], key=lambda w: int(w.rsplit("_", 1)[1]))]
            for goal, ok in ((f"{k}_cpu_p99_around_last<=2ms", last["p99"] <= 2.0),
                             (f"{k}_flat_end_vs_100_within_20%", abs(r["ratio_median_end_vs_100"] - 1) <= 0.2),
                             (f"{k}_stale==0", r["rejected_stale"] == 0)):
                out[goal] = out.get(goal, True) and bool(ok)
    return out


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="long grasps (inhand simulate --preset long; required)")
    ap.add_argument("--grasps", default=None, help="comma-separated (default: every grasp)")
    ap.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped DGML")
    ap.add_argument("--trackers", default="graph,graph_lag,ekf")
    ap.add_argument("--lag", type=int, default=30)
    ap.add_argument("--far", type=int, default=150, help="steps: a measurement reaching further back")
    ap.add_argument("--baseline-src", type=Path, default=None,
                    help="a source tree whose trackers are timed on the same stream (module docstring)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds per side with --baseline-src")
    ap.add_argument("--lockstep", action="store_true",
                    help="with --baseline-src: both trees' trackers in this process, in lock-step")
    ap.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.worker is not None:
        return args
    if args.data is None:
        ap.error("--data: required (a folder of long grasps, inhand simulate --preset long)")
    if args.baseline_src is not None and not (args.baseline_src / "fusion" / "trackers").is_dir():
        ap.error(f"--baseline-src: {args.baseline_src} holds no fusion/trackers (expected a source tree)")
    if args.lockstep and args.baseline_src is None:
        ap.error("--lockstep: needs --baseline-src")
    if args.rounds < 1:
        ap.error(f"--rounds: expected >= 1, got {args.rounds}")
    unknown = sorted(set(args.trackers.split(",")) - set(TRACKERS))
    if unknown:
        ap.error(f"--trackers: unknown {unknown}; expected a comma-separated subset of {list(TRACKERS)}")
    return args


def main(argv=None) -> None:
    args = parse(argv)
    if args.worker is not None:
        worker(args.worker)
        return
    from tqdm import tqdm

    from dgml import pretrained
    from dgml.runtime import set_threads
    from eval.errors import DatasetError
    from eval.store import Dataset

    set_threads(1)
    try:
        ds = Dataset.open(args.data)
    except DatasetError as exc:
        raise SystemExit(f"error: --data: {exc}") from None
    names = args.grasps.split(",") if args.grasps else list(ds.names)
    missing = [n for n in names if n not in ds.names]
    if missing:
        raise SystemExit(f"error: --grasps: {args.data} has no grasp {missing} (it has {list(ds.names)})")
    ckpt = args.checkpoint or pretrained.path("dgml")
    configs = tracker_configs(args.trackers.split(","), args.lag)
    srcs, load = sources(ds, ckpt), os.getloadavg()
    base_mods = import_beside(args.baseline_src, "fusion", BASE_MODULES) if args.lockstep else {}
    grasps = {}
    for name in tqdm(names, desc="grasps"):
        seq = ds.load(name)
        per = {k: srcs[k](seq) for k in EVERY}
        by_end: dict[int, list] = {}
        for m in sorted((m for k in EVERY for m in per[k]), key=lambda m: (m.i1, m.i0, m.source)):
            by_end.setdefault(m.i1, []).append(m)
        stamps = np.asarray(seq.stamps)
        dropped = None
        if args.baseline_src is None:
            res, base = time_trackers(configs, by_end, stamps), None
        elif args.lockstep:
            res, base, dropped = lockstep(by_end, stamps, args, base_mods)
        else:
            res, base = against_baseline(by_end, stamps, args)
        trackers = {k: summary(r, by_end, seq, args.far) for k, r in res.items()}
        grasps[name] = {"steps": len(seq.stamps), "measurements": sum(len(v) for v in by_end.values()),
                        "trackers": trackers}
        if base is not None:
            grasps[name]["baseline"] = compared(res, base, trackers, by_end, seq, args.far)
        if dropped and any(dropped.values()):
            grasps[name]["baseline_settings_dropped"] = dropped
    out = {"grasps": grasps, "goals": goals(grasps),
           "config": {**{k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k != "worker"},
                      "baseline_commit": describe(args.baseline_src),
                      "checkpoint": str(ckpt), "python": platform.python_version(),
                      "load_average_1_5_15_before": load, "load_average_1_5_15_after": os.getloadavg()}}
    emit_json(out, args.out, indent=2)


if __name__ == "__main__":
    main()
