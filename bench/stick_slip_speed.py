"""What the slip track costs: ``InHandTracker.step`` with and without a contact-bound estimator.

With an estimator whose ``contact_bound`` is True (printed gel markers) the tracker runs a second
back-end without it and mixes the two (:mod:`fusion.hypotheses`). Here two synthetic estimators
(a precise gel-marker-like one and a wide camera-like one, both constant-time, so that only the
fusion is timed) feed the same stream twice per round: once with the first declared
contact-bound (``stick_slip``), once not (``single``), rounds alternating so that outside load
falls on both alike. Reported per back-end: CPU and wall ms per ``step`` (median / p99) and the
ratio ``stick_slip / single``. Prints JSON.

Usage: python bench/stick_slip_speed.py [--steps 1000] [--rounds 3] [--backends graph,ekf] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from common.atomic import atomic_write_text
from fusion import InHandTracker
from fusion.protocols import Frame
from fusion.types import Measurement


class Synthetic:
    """``rate`` mm a step along x with sd ``sd``; ``contact_bound`` as given."""

    inputs = frozenset({"tactile"})

    def __init__(self, name: str, *, rate: float, sd: float, contact_bound: bool) -> None:
        self.name, self.rate, self.sd, self.contact_bound = name, rate, sd, contact_bound
        self.cov = np.diag([sd**2, sd**2, 1e-4])

    def reset(self, *, first_frame: Frame) -> None:
        self.last = first_frame

    def update(self, *, frame: Frame) -> Measurement:
        m = Measurement(mean=[self.rate, 0.0, 0.0], covariance=self.cov, i0=self.last.index,
                        i1=frame.index, t0=self.last.stamp, t1=frame.stamp, source=self.name)
        self.last = frame
        return m


def one_run(backend: str, steps: int, bound: bool) -> dict:
    tr = InHandTracker(backend=backend, estimators=[
        Synthetic("gel_markers", rate=0.0, sd=0.03, contact_bound=bound),
        Synthetic("camera_like", rate=0.05, sd=0.3, contact_bound=False)])
    tac = np.zeros((4, 4), np.uint8)
    tr.start(pre_grasp_pose=np.zeros(3), covariance=np.eye(3), tactile=tac)
    cpu, wall = [], []
    for t in range(1, steps + 1):
        c0, w0 = time.thread_time(), time.perf_counter()
        tr.step(tactile=tac, stamp=t / 15.0)
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - w0)
    return {"cpu_ms": _stats(cpu), "wall_ms": _stats(wall)}


def _stats(seconds: list[float]) -> dict[str, float]:
    return {"median": float(np.median(seconds) * 1e3), "p99": float(np.percentile(seconds, 99) * 1e3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench/stick_slip_speed.py")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--backends", default="graph,ekf")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    runs: dict = {}
    for _ in range(args.rounds):
        for backend in args.backends.split(","):
            for case, bound in (("single", False), ("stick_slip", True)):
                runs.setdefault(backend, {}).setdefault(case, []).append(one_run(backend, args.steps, bound))
    ratio = {b: {k: float(np.median([r["cpu_ms"][k] for r in v["stick_slip"]])
                          / np.median([r["cpu_ms"][k] for r in v["single"]])) for k in ("median", "p99")}
             for b, v in runs.items()}
    res = {"bench": "stick_slip_speed", "steps": args.steps, "rounds": args.rounds,
           "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine()},
           "runs": runs, "cpu_ratio_stick_slip_over_single": ratio}
    text = json.dumps(res, indent=1)
    if args.out:
        atomic_write_text(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
