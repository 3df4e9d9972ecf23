"""Int8 DGML step graphs (:mod:`dgml.quantize`) against the float graph in onnxruntime: speed
of the network and of the estimator's own step, and what int8 costs in accuracy.

    python bench/dgml_int8.py DATA [--calibration 15] [--eval 32] [--rounds 5] [--out FILE]

``DATA``: ``inhand simulate --preset paper``; its ``train`` split calibrates and ``eval_unknown``
is evaluated (``--calibration-split`` / ``--eval-split`` choose others). Graphs: ``float`` (the
estimator's default), ``int8`` (every convolution but each CNN's first, and the LSTM: what
``inhand export-onnx --int8-data`` writes), ``int8_float_lstm`` (the LSTM left float) and
``int8_first_conv_too`` (the first convolutions quantised as well). Calibration: the inputs the
estimator itself feeds the float graph over the calibration grasps
(:func:`eval.pipelines.quantize_dgml.record_feeds`).

``network``: the graph alone on one intra-op thread on recorded inputs, the graphs alternating
in ``--rounds`` rounds; per round the median ms per step and the ratio to the float graph of
the same round. ``estimator``: :meth:`DGMLEstimator.update` (``onnx_graph=``) per step over the
eval grasps, one estimator per graph reset for each grasp (as a stream's), the graphs
alternating over ``--estimator-rounds`` passes. Two models: the shipped
one and the paper preset with random weights (seed 0: the cost of a step does not depend on the
weights; no paper-preset model is trained, so its accuracy in int8 is not known).
``accuracy_shipped``: the shipped model alone (its chained windows), the paper error per grasp
(mm, deg), each int8 graph minus float with a 95 % bootstrap interval over grasps, and the NEES
and 95 % coverage of its window measurements (the checkpoint's gate covariance). Prints JSON;
``--out`` also writes it (atomically).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from common.atomic import emit_json


VARIANTS = {"int8": {}, "int8_float_lstm": {"lstm": False}, "int8_first_conv_too": {"keep_first": False}}


def graphs(model, feeds: list[dict], folder: str) -> dict[str, str]:
    """Paths of the float graph and of each of :data:`VARIANTS` (:func:`dgml.quantize.quantize_step`)."""
    from dgml.onnx_export import stored_graph
    from dgml.quantize import quantize_step

    paths = {"float": os.path.join(folder, "float.onnx")}
    Path(paths["float"]).write_bytes(stored_graph(model))
    for name, kw in VARIANTS.items():
        paths[name] = os.path.join(folder, f"{name}.onnx")
        Path(paths[name]).write_bytes(quantize_step(model, feeds, **kw))
    return paths


def speed(paths: dict, feeds: list[dict], rounds: int, steps: int = 200) -> dict:
    """The network alone: median ms per step per graph and round (alternating), and ratios to
    the float graph of the same round."""
    from dgml.onnx_export import session

    sessions = {k: session(p, threads=1) for k, p in paths.items()}
    feeds = feeds[:steps]
    med: dict[str, list[float]] = {k: [] for k in sessions}
    for _ in range(rounds):
        for k, s in sessions.items():
            for f in feeds[:20]:  # warm-up
                s.run(None, f)
            ts = []
            for f in feeds:
                t0 = time.thread_time()
                s.run(None, f)
                ts.append(time.thread_time() - t0)
            med[k].append(1e3 * float(np.median(ts)))
    return {k: _ratios(v, med["float"]) for k, v in med.items()}


def _ratios(ms: list[float], base: list[float]) -> dict:
    r = np.array(base) / np.array(ms)
    return {"round_cpu_median_ms": ms, "cpu_median_ms": float(np.median(ms)),
            "round_speedup_vs_float": r.tolist(), "speedup_vs_float": float(np.median(r))}


def in_estimator(make, paths: dict, sequences: list, rounds: int) -> tuple[dict, dict, dict]:
    """``DGMLEstimator.update`` per graph: one estimator per graph (``make(onnx_graph=path)``),
    reset for each grasp as a stream's is, the graphs alternating over ``rounds`` passes of
    ``sequences``: (median ms per step per round and graph; of the first pass, where the grasps
    have ground truth, the paper error (mm, deg) per graph and grasp and the normalised errors
    of every window measurement per graph)."""
    from estimators.runner import normalised_errors, run
    from eval.metrics import paper_accuracy

    med: dict[str, list[float]] = {k: [] for k in paths}
    errors: dict[str, list[tuple[float, float]]] = {k: [] for k in paths}
    nees: dict[str, list[float]] = {k: [] for k in paths}
    logs: dict[str, list[float]] = {k: [] for k in paths}
    ests = {k: make(onnx_graph=path) for k, path in paths.items()}
    for k, est in ests.items():
        est.update = _timed(est.update, logs[k])
    for r in range(rounds):
        for k, est in ests.items():
            logs[k].clear()
            for seq in sequences:
                poses, ms = run(est, stamps=seq.stamps, camera=seq.camera, tactile=seq.tactile)
                if r == 0 and seq.ground_truth is not None:
                    acc = paper_accuracy([(poses, np.asarray(seq.ground_truth)[:len(poses)])])
                    errors[k].append((acc.trans_mm, acc.rot_deg))
                    nees[k] += normalised_errors(ms, seq.ground_truth).tolist()
            med[k].append(1e3 * float(np.median(logs[k])))
    return {k: _ratios(v, med["float"]) for k, v in med.items()}, errors, nees


def _timed(fn, log: list[float]):
    def timed(**kw):
        t0 = time.thread_time()
        try:
            return fn(**kw)
        finally:
            log.append(time.thread_time() - t0)
    return timed


def paired(errors: dict[str, list[tuple[float, float]]], nees: dict[str, list[float]]) -> dict:
    """Per graph the mean paper error, each int8 graph minus float per grasp (95 % bootstrap
    interval over grasps, as ``bench/estimators_accuracy.py``'s), and the consistency of its
    window measurements with the checkpoint's gate covariance (mean NEES, 3 = consistent, and
    the share inside the 95 % ellipse)."""
    from eval.experiments.robustness_stats import mean_interval
    from eval.metrics import CHI2_95_3DOF

    base = np.array(errors["float"])
    out: dict = {"grasps": len(base)}
    for k, e in errors.items():
        e, q = np.array(e), np.array(nees[k])
        out[k] = {"trans_mm": float(e[:, 0].mean()), "rot_deg": float(e[:, 1].mean()),
                  "windows": len(q), "window_nees": float(q.mean()),
                  "window_coverage95": float(np.mean(q <= CHI2_95_3DOF))}
        if k != "float":
            for j, m in enumerate(("trans_mm", "rot_deg")):
                d = e[:, j] - base[:, j]
                out[k][f"{m}_diff"] = {"mean": float(d.mean()), "ci95": list(mean_interval(d))}
    return out


def main(argv: list[str] | None = None) -> None:
    from tqdm import tqdm

    from dgml import pretrained
    from dgml.checkpoint import load_model
    from dgml.model import ModelConfig, build_model
    from dgml.presets import get_preset
    from estimators.dgml import DGMLEstimator
    from eval.pipelines.quantize_dgml import record_feeds, spread_grasps
    from eval.store import Dataset

    args = _parse(argv)
    torch.set_num_threads(1)
    ds = Dataset.open(args.data)
    cal, evaluated = (spread_grasps(ds.split(s), n) for s, n in ((args.calibration_split, args.calibration),
                                                                 (args.eval_split, args.eval)))
    load0 = os.getloadavg()
    ckpt = pretrained.path("dgml")
    torch.manual_seed(0)
    paper = build_model(ModelConfig(preset=get_preset("paper"))).eval()
    models = {"shipped": (load_model(ckpt).eval(), lambda **kw: DGMLEstimator.from_checkpoint(ckpt, **kw)),
              "paper_random": (paper, lambda **kw: DGMLEstimator(model=paper, **kw))}
    models = {k: v for k, v in models.items() if k in args.models.split(",")}
    result: dict = {"network": {}, "estimator": {}}
    seqs = [ds.load(n) for n in evaluated]
    with tempfile.TemporaryDirectory() as tmp:
        for key, (model, make) in tqdm(models.items(), desc="models"):
            feeds = record_feeds(model, [ds.load(n) for n in cal], checkpoint=ckpt if key == "shipped" else None)
            os.makedirs(os.path.join(tmp, key))
            paths = graphs(model, feeds, os.path.join(tmp, key))
            result["network"][key] = speed(paths, feeds, args.rounds)
            result["estimator"][key], errors, nees = in_estimator(make, paths, seqs, args.estimator_rounds)
            if key == "shipped":   # random weights: their errors mean nothing
                result["accuracy_shipped"] = paired(errors, nees)
    raw = [str(a) for a in (sys.argv[1:] if argv is None else argv)]
    result["config"] = {"argv": " ".join("DATA" if a == str(args.data) else a for a in raw),
                        "data": "DATA", "calibration_split": args.calibration_split, "calibration_grasps": cal,
                        "eval_split": args.eval_split, "eval_grasps": len(evaluated), "rounds": args.rounds,
                        "estimator_rounds": args.estimator_rounds, "threads": "onnxruntime 1 intra-op",
                        "cpus": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(),
                        "load_average_before": list(load0), "load_average_after": list(os.getloadavg())}
    emit_json(result, args.out)


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--calibration", type=int, default=15, help="grasps (spread over the split) to calibrate on")
    ap.add_argument("--calibration-split", default="train")
    ap.add_argument("--eval", type=int, default=32, help="grasps (spread over the split) to evaluate")
    ap.add_argument("--eval-split", default="eval_unknown")
    ap.add_argument("--models", default="shipped,paper_random", help="comma-separated subset")
    ap.add_argument("--rounds", type=int, default=5, help="network-alone rounds")
    ap.add_argument("--estimator-rounds", type=int, default=2, help="passes over the eval grasps")
    ap.add_argument("--out", type=Path, default=None)
    return ap.parse_args(argv)


if __name__ == "__main__":
    main()
