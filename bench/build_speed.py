"""Cost of building the tracker per grasp, as ``inhand track`` does (``tracker_factory``: the
factory's InHandTracker with shipped DGML and the classical estimators), with DGML's step graph
reused across builds (``dgml.onnx_export.EXPORTS``, the default) against traced again at every
build (the behaviour before, the cache emptied first), alternating in one process; prints JSON.

    python bench/build_speed.py DATA [--builds 20] [--out FILE]

``DATA``: a dataset (``inhand simulate``); its first grasp's sensor section is used. Reported:
wall seconds of the first build (imports, the first trace) and the median / p90 of the rest per
mode, and ``ratio`` traced / reused of the medians.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from common.atomic import emit_json

ESTIMATORS = ["dgml", "optical_flow", "tactile_slip", "tactile_icp"]


def measure(data: Path, builds: int) -> dict:
    from dgml import pretrained
    from dgml.onnx_export import EXPORTS
    from eval.commands.ros import tracker_factory
    from eval.store import Dataset

    ds = Dataset.open(data)
    seq = ds.load(ds.names[0])
    make = tracker_factory(tracker="graph", checkpoint=pretrained.path("dgml"), estimators=ESTIMATORS)
    t0 = time.perf_counter()
    make(seq)
    first = time.perf_counter() - t0
    times: dict[str, list[float]] = {"reused": [], "traced": []}
    for k in range(2 * builds):
        mode = ("reused", "traced")[(k + k // 2) % 2]   # R T T R R T ...: drift falls on both
        if mode == "traced":
            EXPORTS._graphs.clear()
        t0 = time.perf_counter()
        make(seq)
        times[mode].append(time.perf_counter() - t0)
    out = {m: {"median_s": float(np.median(v)), "p90_s": float(np.percentile(v, 90)), "n": len(v)}
           for m, v in times.items()}
    out["first_build_s"] = first
    out["ratio"] = out["traced"]["median_s"] / out["reused"]["median_s"]
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--builds", type=int, default=20, help="builds per mode")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here (atomically)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    res = measure(args.data, args.builds)
    res["config"] = {"data": "DATA", "builds": args.builds, "python": platform.python_version(),
                     "machine": platform.machine()}
    emit_json(res, args.out, indent=2)


if __name__ == "__main__":
    main()
