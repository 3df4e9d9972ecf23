"""Cost of the value checks every measurement pays: ``Measurement`` construction (the
covariance check, the angle wrap) and the tracker's per-measurement chain and scale terms
(``BaseTracker._chained``), against a baseline tree in the same run; prints JSON.

    python bench/types_speed.py --baseline-src BASE [--rounds 5] [--number 20000] [--out FILE]

``BASE``: a checkout of another commit (e.g. ``git worktree add BASE <commit>``). Each round
times both trees in fresh child processes, alternating their order (B N, N B, ...), so that load
drift falls on both; reported per case: the median over rounds of the per-call microseconds
(``time.perf_counter`` over ``--number`` calls), and ``ratio`` baseline / current.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from common.atomic import emit_json
from common.srctree import describe

_CHILD = r"""
import json, sys, timeit
import numpy as np
from fusion.types import Measurement
from fusion.trackers.base import exact_start
from fusion.trackers.graph import FactorGraphTracker

n = int(sys.argv[1])
mean, cov = np.array([1.0, 0.2, 0.01]), np.diag([1e-4, 1e-4, 1e-8]) + 1e-9
extras = {"chain_a_x": 1.2, "chain_a_y": 2.0, "chain_a_theta": 2.4, "chain_b_x": 0.3,
          "chain_b_y": 0.06, "chain_b_theta": 2.3, "shared_rho": 0.68, "scale_sigma": 0.0015}
tr = FactorGraphTracker()
tr.start(prior=exact_start(0.0), index=0)
tr.advance(index=1, stamp=1.0)
m = Measurement(mean=mean, covariance=cov, i0=0, i1=1, t0=0, t1=1, source="tactile_slip",
                extras=extras)
cases = {
    "measurement": lambda: Measurement(mean=mean, covariance=cov, i0=0, i1=1, t0=0, t1=1,
                                       source="tactile_slip"),
    "chained": lambda: tr._chained(m),
}
print(json.dumps({k: timeit.timeit(f, number=n) / n * 1e6 for k, f in cases.items()}))
"""


def _child(src: Path, number: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", _CHILD, str(number)], env=env, cwd=src,
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/types_speed.py", description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-src", type=Path, required=True)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--number", type=int, default=20000)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    here = Path(__file__).resolve().parents[1]
    runs: dict[str, list[dict]] = {"baseline": [], "current": []}
    for r in range(args.rounds):
        order = ("baseline", "current") if r % 2 == 0 else ("current", "baseline")
        for name in order:
            runs[name].append(_child(args.baseline_src if name == "baseline" else here, args.number))
    res = {name: {k: sorted(x[k] for x in rs)[len(rs) // 2] for k in rs[0]} for name, rs in runs.items()}
    res["ratio"] = {k: res["baseline"][k] / res["current"][k] for k in res["current"]}
    res["config"] = {"baseline_commit": describe(args.baseline_src), "current_commit": describe(here),
                     "rounds": args.rounds, "number": args.number, "load_average": os.getloadavg(),
                     "unit": "microseconds per call, median over rounds"}
    emit_json(res, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
