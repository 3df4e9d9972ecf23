"""The whole streaming step as a planner pays for it: DGML + optical flow + tactile slip + tactile
ICP through ``fusion.api.InHandTracker.step`` (built by ``estimators.factory.build``, graph
back-end), per component and in total, against the sequential pipeline of before in the same run.

    python bench/pipeline_speed.py --data DATA --long-data LONG [--presets shipped,paper] \
        [--long-steps 3000] [--out results/speed/pipeline_speed.json]

``DATA``: a dataset of ~150-step grasps (``inhand simulate --preset paper``); ``LONG``: long grasps
(``inhand simulate --preset long``). One textured (``--textured``, default tape_a) and one flat
object (``--flat``, default box_a) from each. Presets: ``shipped`` (``dgml/pretrained/dgml.pt``)
and ``paper`` (the paper's network with **random weights**, seed 0: its cost does not depend on
the weights; no paper-preset model is shipped).

Pipelines, each grasp run in a fresh process (glibc allocator settings are process-wide):
``baseline``, the sequential loop as before this bench (DGML on the fused TorchScript step,
glibc's default allocator, tactile ICP on KISS-ICP every step; with ``--baseline-src BASE``, a
checkout of the commit before the speed work, that commit's code, so shared code changes count
in the ratio too); ``new_icp``, estimators in worker threads (``InHandConfig.parallel``, no
deadline: same output), onnxruntime DGML on one intra-op thread with the allocator tuned
(``dgml.fast.tune_allocator``), ICP still on KISS-ICP; ``new``, ``new_icp`` with the direct
tactile registration (:mod:`estimators.tactile_direct`, KISS-ICP as fallback); ``new_seq``, the
factory's default as built today (sequential, onnxruntime DGML, direct tactile path), on which
the goals are judged (``DEFAULT``); ``base_seq``, ``new_seq``'s configuration on the
``--baseline-src`` tree, so that ``same_trajectory`` (largest difference of the fused pose change
over every step, new_seq vs base_seq) shows what the code changes did to the output.
``--pipelines`` picks some (baseline and one other at least).

Accuracy: where the grasp has ground truth, each run reports the paper's error of its fused
pose changes (``accuracy``: mean |dx| + |dy| mm, mean |dtheta| deg, ``eval.metrics``).

One core per stream (OpenCV and torch on one thread). ``cpu_ms`` of the whole step is
``time.process_time`` (all threads), of a component ``time.thread_time`` in its thread;
``wall_ms`` beside them (it includes the queue: the load average is recorded);
``minflt_per_step``: minor page faults per step. ``ratio``: baseline / new of median and p99
(``ratio_seq``: against new_seq, ``ratio_tactile``: new_icp / new, ``ratio_base_seq``: base_seq /
new_seq). ``--rounds N`` alternates the pipelines N times per grasp (B N, N B, ...), each run a
process, and pools the steps, so load drift falls on both; ``round_cpu_median_ms`` per run.
``flat``: median step CPU over the last 150 steps / the first 150.
Prints JSON; ``--out FILE`` also writes it (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from common.srctree import child_env, describe

PIPELINES = ("baseline", "new_icp", "new", "new_seq", "base_seq")
DEFAULT = "new_seq"  # the factory default: the goals are judged on it where it runs
PRESETS = ("shipped", "paper")
COMPONENTS = ("dgml", "optical_flow", "tactile_slip", "tactile_icp", "tracker")
GOALS = {"total_cpu_median_ms": 8.0, "total_cpu_p99_ms": 15.0, "speedup": 2.0,
         "paper_dgml_cpu_median_ms": 4.0}


# -- one grasp in one process --------------------------------------------------------------------
def _dgml_params(preset: str, pipeline: str) -> tuple[dict, dict | None]:
    """(estimator params, registry override) for DGML at ``preset`` in ``pipeline``."""
    params = {"fast": True} if pipeline == "baseline" else {}
    if preset == "shipped":
        from dgml import pretrained

        return {"checkpoint": str(pretrained.path("dgml")), **params}, None
    import torch

    from dgml.model import ModelConfig, build_model
    from dgml.presets import get_preset
    from estimators.dgml import DGMLEstimator

    torch.manual_seed(0)  # random weights: the cost of a step does not depend on them
    model = build_model(ModelConfig(preset=get_preset(preset)))
    return params, {"dgml": lambda sensor, p: DGMLEstimator(model=model, **p)}


def build_pipeline(preset: str, pipeline: str, sensor: dict, only: list[str] | None = None):
    """The factory's InHandTracker with all four estimators (or ``only`` these) for ``pipeline``."""
    from estimators.factory import build

    params, registry = _dgml_params(preset, pipeline)
    tactile = {"registration": "icp"} if pipeline in ("baseline", "new_icp") else {}
    ests = [{"name": "dgml", "params": params}, {"name": "optical_flow"},
            {"name": "tactile_slip"}, {"name": "tactile_icp", "params": tactile}]
    cfg = {"estimators": [e for e in ests if not only or e["name"] in only],
           "parallel": pipeline in ("new_icp", "new")}  # new_seq, base_seq: the factory default
    return build(cfg, sensor=sensor, registry=registry)


class _Timed:
    """Per-call thread CPU and wall seconds of ``fn``, appended to ``log`` (``[cpu], [wall]``);
    ``depth`` (shared by the timers of one log) keeps nested calls from counting twice."""

    def __init__(self, fn, log, depth):
        self.fn, self.log, self.depth = fn, log, depth

    def __call__(self, *args, **kwargs):
        self.depth[0] += 1
        c, w = time.thread_time(), time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.depth[0] -= 1
            if self.depth[0] == 0:
                self.log[0].append(time.thread_time() - c)
                self.log[1].append(time.perf_counter() - w)


def instrument(tracker) -> dict[str, tuple[list, list]]:
    """Wrap each estimator's ``update`` and the back-end's calls with timers (per component)."""
    logs = {}
    for e in tracker.estimators:
        logs[e.name] = ([], [])
        e.update = _Timed(e.update, logs[e.name], [0])
    logs["tracker"], depth = ([], []), [0]
    for attr in ("advance", "add", "estimate"):
        setattr(tracker.tracker, attr, _Timed(getattr(tracker.tracker, attr), logs["tracker"], depth))
    return logs


def run_grasp(spec: dict) -> dict:
    """Stream one grasp (``spec``: data, name, steps, preset, pipeline); raw per-step seconds."""
    import cv2
    import torch

    from estimators.calibration import sensor_with_default
    from eval.store import Dataset

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    seq = Dataset.open(spec["data"]).load(spec["name"])
    n = min(len(seq.stamps), spec["steps"] + 1)
    # the sensor a planner's loop builds from (README): sim.json on simulated grasps
    tr = build_pipeline(spec["preset"], spec["pipeline"], sensor_with_default(seq.meta), spec.get("only"))
    logs = instrument(tr)
    tr.start(pre_grasp_pose=seq.pregrasp_pose, covariance=seq.pregrasp_cov,
             camera=seq.camera[0], tactile=seq.tactile[0], stamp=float(seq.stamps[0]))
    for v in logs.values():  # reset() is not a step
        v[0].clear(), v[1].clear()
    cpu, wall, tracker_cpu, poses = [], [], [], [np.zeros(3)]
    flt0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for t in range(1, n):
        k = len(logs["tracker"][0])
        c, w = time.process_time(), time.perf_counter()
        state = tr.step(camera=seq.camera[t], tactile=seq.tactile[t], stamp=float(seq.stamps[t]),
                        gripper_pose=seq.gripper_poses[t])
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
        tracker_cpu.append([sum(x[k:]) for x in logs["tracker"]])
        poses.append(np.asarray(state.change.pose, np.float64))
    flt = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - flt0
    comp = {k: v for k, v in logs.items() if k != "tracker"}
    comp["tracker"] = tuple(list(x) for x in zip(*tracker_cpu))  # per step, not per call
    return {"cpu": cpu, "wall": wall, "components": comp, "minflt": flt,
            "counters": state.counters.to_dict(), "final_pose": state.change.pose.tolist(),
            "poses": np.asarray(poses).tolist(), "accuracy": _accuracy(seq, np.asarray(poses))}


def _accuracy(seq, poses: np.ndarray) -> dict | None:
    """The paper's error (mm, deg) of the (T, 3) fused pose changes, None without ground truth."""
    if seq.ground_truth is None:
        return None
    from eval.metrics import paper_accuracy

    acc = paper_accuracy([(poses, np.asarray(seq.ground_truth)[:len(poses)])])
    return {"acc_trans_mm": float(acc.trans_mm), "acc_rot_deg": float(acc.rot_deg)}


# -- statistics and the driver ---------------------------------------------------------------------
def stats(seconds) -> dict:
    ms = np.asarray(seconds, np.float64) * 1e3
    return {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90)),
            "p99": float(np.percentile(ms, 99)), "max": float(np.max(ms))}


def summarise(raw: dict) -> dict:
    cpu = np.asarray(raw["cpu"])
    k = min(150, len(cpu))
    return {"steps": len(cpu),
            "total": {"cpu_ms": stats(cpu), "wall_ms": stats(raw["wall"])},
            "components": {name: {"cpu_ms": stats(c), "wall_ms": stats(w)}
                           for name, (c, w) in raw["components"].items()},
            "minflt_per_step": raw["minflt"] / max(len(cpu), 1),
            "flat_last_vs_first_150": float(np.median(cpu[-k:]) / np.median(cpu[:k])),
            "counters": raw["counters"], "final_pose": raw["final_pose"],
            "accuracy": raw.get("accuracy")}


def pooled(raws: list[dict]) -> dict:
    """Rounds of one pipeline as one sample (steps concatenated); ``flat`` from round 1."""
    first = summarise(raws[0])
    merged = {"cpu": [x for r in raws for x in r["cpu"]], "wall": [x for r in raws for x in r["wall"]],
              "components": {k: tuple([x for r in raws for x in r["components"][k][i]] for i in (0, 1))
                             for k in raws[0]["components"]},
              "minflt": sum(r["minflt"] for r in raws) / len(raws),
              "counters": raws[-1]["counters"], "final_pose": raws[-1]["final_pose"],
              "accuracy": raws[-1].get("accuracy")}
    out = summarise(merged)
    out.update(steps=first["steps"], rounds=len(raws), minflt_per_step=first["minflt_per_step"],
               flat_last_vs_first_150=first["flat_last_vs_first_150"],
               round_cpu_median_ms=[1e3 * float(np.median(r["cpu"])) for r in raws])  # per process
    return out


def in_child(spec: dict, *, src: Path | None = None) -> dict:
    """:func:`run_grasp` in a fresh interpreter with this one's import path (``src`` first: the
    source tree whose packages the child imports, e.g. the code before the speed work)."""
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker",
                          json.dumps(spec)], capture_output=True, text=True, env=child_env(src), check=False)
    if out.returncode != 0:
        raise RuntimeError(f"pipeline_speed worker {spec} failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def trajectories(raws: dict) -> dict:
    """``same_trajectory``: the largest |difference| of the fused pose change over every step and
    round, new_seq vs base_seq (mm, mm, rad), and whether it stays below 1e-3 mm / rad."""
    if DEFAULT not in raws or "base_seq" not in raws:
        return {}
    diff = max((np.abs(np.asarray(a["poses"]) - np.asarray(b["poses"])).max(axis=0)
                for a, b in zip(raws[DEFAULT], raws["base_seq"])), key=lambda d: float(d.max()))
    return {"max_pose_diff_base_seq": diff.tolist(), "same_trajectory": bool(np.all(diff < 1e-3))}


def pick(data: Path, obj: str) -> str:
    """The first grasp of ``obj`` in ``data`` (a combined motion where there is one)."""
    from eval.store import Dataset

    names = [n for n in Dataset.open(data).names if n.startswith(f"{obj}_")]
    if not names:
        raise SystemExit(f"{data}: no grasp of object {obj!r}")
    return next((n for n in names if "combined" in n), names[0])


def ratios(base: dict, new: dict) -> dict:
    out = {f"total_{c}_{q}": base["total"][f"{c}_ms"][q] / new["total"][f"{c}_ms"][q]
           for c in ("cpu", "wall") for q in ("median", "p99")}
    for name in base["components"]:
        b, n = base["components"][name]["cpu_ms"], new["components"][name]["cpu_ms"]
        out[f"{name}_cpu_median"] = b["median"] / n["median"]
    return out


def compare(runs: dict) -> dict:
    """Ratios baseline / new (``ratio``) and new_icp / new (``ratio_tactile``: the direct tactile
    path alone), base_seq / new_seq (``ratio_base_seq``, and per round of the alternation
    ``round_ratio_base_seq``); ``same_final_pose``: baseline and new_icp agree (threads and
    onnxruntime change no result); ``final_pose_diff``: new vs baseline (mm / rad)."""
    out = {}
    if "baseline" in runs and DEFAULT in runs:
        out["ratio_seq"] = ratios(runs["baseline"], runs[DEFAULT])
        out["final_pose_diff_seq"] = (np.asarray(runs[DEFAULT]["final_pose"])
                                      - np.asarray(runs["baseline"]["final_pose"])).tolist()
    if "base_seq" in runs and DEFAULT in runs:  # the code change alone; per round: its spread
        out["ratio_base_seq"] = ratios(runs["base_seq"], runs[DEFAULT])
        out["round_ratio_base_seq"] = [b / n for b, n in zip(runs["base_seq"].get("round_cpu_median_ms", []),
                                                             runs[DEFAULT].get("round_cpu_median_ms", []))]
    if "new" in runs and DEFAULT in runs:  # threads change no result
        out["same_final_pose_seq"] = bool(np.allclose(runs["new"]["final_pose"],
                                                      runs[DEFAULT]["final_pose"], atol=1e-6))
    if "baseline" in runs and "new" in runs:
        out["ratio"] = ratios(runs["baseline"], runs["new"])
        out["final_pose_diff"] = (np.asarray(runs["new"]["final_pose"])
                                  - np.asarray(runs["baseline"]["final_pose"])).tolist()
    if "new_icp" in runs and "new" in runs:
        out["ratio_tactile"] = ratios(runs["new_icp"], runs["new"])
    if "baseline" in runs and "new_icp" in runs:
        out["same_final_pose"] = bool(np.allclose(runs["baseline"]["final_pose"],
                                                  runs["new_icp"]["final_pose"], atol=1e-3))
    return out


def cases(args) -> list[tuple[str, dict]]:
    out = []
    for preset in args.presets:
        for length, data, steps in (("short", args.data, args.short_steps),
                                    ("long", args.long_data, args.long_steps)):
            if data is None:
                continue
            for kind, obj in (("textured", args.textured), ("flat", args.flat)):
                out.append((f"{preset}/{length}/{kind}", {"data": str(data), "name": pick(data, obj),
                                                          "steps": steps, "preset": preset,
                                                          "only": args.only}))
    return out


def goals(res: dict) -> dict:
    """The issue's targets on the default pipeline (``new_seq`` where it ran, else ``new``)."""
    g = {}
    for key, case in res.items():
        name = DEFAULT if DEFAULT in case else "new"
        ratio = case["ratio_seq"] if name == DEFAULT else case["ratio"]
        new = case[name]["total"]["cpu_ms"]
        whole = len(case[name]["components"]) == len(COMPONENTS)  # not --only
        key = f"{key} ({name})"
        if key.startswith("shipped/") and whole:
            med, p99, sp = (GOALS[k] for k in ("total_cpu_median_ms", "total_cpu_p99_ms", "speedup"))
            g[f"{key}: cpu median <= {med} ms"] = new["median"] <= med
            g[f"{key}: cpu p99 <= {p99} ms"] = new["p99"] <= p99
            g[f"{key}: cpu median >= {sp}x baseline"] = ratio["total_cpu_median"] >= sp
        if key.startswith("paper/"):
            d = case[name]["components"].get("dgml", {}).get("cpu_ms", {}).get("median", np.inf)
            lim = GOALS["paper_dgml_cpu_median_ms"]
            g[f"{key}: dgml cpu median <= {lim} ms"] = d <= lim
    return g


def markdown(res: dict) -> str:
    """Tables of a result (``--markdown FILE``): per case, CPU median / p99 (wall median / p99)
    per component and in total, baseline vs the default pipeline (``new_seq`` where it ran, else
    ``new``), and the median ratio."""
    lines = []
    for key, case in res["cases"].items():
        name = DEFAULT if DEFAULT in case else "new"
        b, n = case["baseline"], case[name]
        lines += [f"**{key}** ({case['grasp']}, {n['steps']} steps; minor faults per step "
                  f"{b['minflt_per_step']:.0f} -> {n['minflt_per_step']:.0f})", "",
                  f"| part | baseline CPU med / p99 ms | {name} CPU med / p99 ms | CPU ratio | "
                  f"baseline wall med / p99 ms | {name} wall med / p99 ms | wall ratio |",
                  "|---|---|---|---|---|---|---|"]
        rows = [(c, b["components"][c], n["components"][c]) for c in b["components"]]
        for name, x, y in rows + [("**total**", b["total"], n["total"])]:
            cells = []
            for clock in ("cpu_ms", "wall_ms"):
                cells += [f"{x[clock]['median']:.2f} / {x[clock]['p99']:.2f}",
                          f"{y[clock]['median']:.2f} / {y[clock]['p99']:.2f}",
                          f"{x[clock]['median'] / y[clock]['median']:.2f}x"]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="short grasps (inhand simulate --preset paper)")
    ap.add_argument("--long-data", type=Path, default=None, help="long grasps (none: skipped)")
    ap.add_argument("--textured", default="tape_a")
    ap.add_argument("--flat", default="box_a")
    ap.add_argument("--presets", type=lambda s: s.split(","), default=list(PRESETS))
    ap.add_argument("--short-steps", type=int, default=150)
    ap.add_argument("--long-steps", type=int, default=3000)
    ap.add_argument("--only", type=lambda s: s.split(","), default=None,
                    help="a subset of the estimators (e.g. dgml: its own path and page faults)")
    ap.add_argument("--pipelines", type=lambda s: s.split(","), default=list(PIPELINES[:4]),
                    help=f"baseline and some of {', '.join(PIPELINES[1:])}")
    ap.add_argument("--rounds", type=int, default=1,
                    help="runs of each pipeline per grasp, in alternating order, pooled")
    ap.add_argument("--baseline-src", type=Path, default=None,
                    help="a source tree (repository root) the baseline pipeline imports its "
                         "packages from, e.g. a checkout of the commit before the speed work "
                         "(default: this one's, so the baseline shares every code change)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--markdown", type=Path, default=None, help="print tables of a result file")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    bad = set(args.presets) - set(PRESETS)
    if bad:
        ap.error(f"--presets: unknown {sorted(bad)}; expected some of {PRESETS}")
    if set(args.pipelines) - set(PIPELINES) or "baseline" not in args.pipelines \
            or len(set(args.pipelines)) < 2:
        ap.error(f"--pipelines: expected baseline and some of {PIPELINES[1:]}, got {args.pipelines}")
    if "base_seq" in args.pipelines and args.baseline_src is None:
        ap.error("--pipelines base_seq needs --baseline-src (the tree it runs)")
    return args


def main(argv=None) -> None:
    args = parse(argv)
    if args.markdown:
        print(markdown(json.loads(args.markdown.read_text())))
        return
    if args.worker:
        print(json.dumps(run_grasp(json.loads(args.worker))))
        return
    if args.data is None:
        raise SystemExit("pipeline_speed: --data DATA is required (a dataset of short grasps)")
    load0, wall0, res = os.getloadavg(), time.perf_counter(), {}
    for key, spec in cases(args):
        raws = {p: [] for p in args.pipelines}
        for r in range(args.rounds):  # alternate the order: load drift falls on both alike
            for p in args.pipelines[::1 if r % 2 == 0 else -1]:
                src = args.baseline_src if p in ("baseline", "base_seq") else None
                raws[p].append(in_child({**spec, "pipeline": p}, src=src))
        runs = {p: pooled(raws[p]) for p in args.pipelines}
        res[key] = {"grasp": spec["name"], **runs, **compare(runs), **trajectories(raws)}
    out = {"cases": res, "goals": goals(res),
           "config": {"argv": sys.argv[1:] if argv is None else list(argv), "data": str(args.data),
                      "long_data": None if args.long_data is None else str(args.long_data),
                      "baseline_src": describe(args.baseline_src),
                      "threads": "OpenCV 1, torch 1, onnxruntime 1 intra-op",
                      "paper_preset_weights": "random (seed 0)",
                      "load_average_before": list(load0), "load_average_after": list(os.getloadavg()),
                      "cpus": os.cpu_count(), "python": platform.python_version(),
                      "wall_s": time.perf_counter() - wall0}}
    from common.atomic import emit_json   # here: a worker may run on a --baseline-src tree without it

    emit_json(out, args.out)


if __name__ == "__main__":
    main()
