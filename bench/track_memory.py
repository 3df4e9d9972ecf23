"""Peak memory of ``inhand track --data BAG`` against the grasp length; prints JSON.

For each length in ``--steps`` a seeded synthetic grasp (15 Hz, the paper's frame sizes 80x120
camera and 160x120 tactile, noise images, a smooth gripper motion) is written as a ROS 1 bag;
then each mode runs in a fresh child process and its peak RSS (``ru_maxrss`` from ``wait4``)
is recorded (the bag is written by a child as well, so the parent stays small: Linux carries a
parent's peak RSS into its children's ``ru_maxrss``; ``parent_peak_rss_mb`` is that floor):

  stream  ``python -m eval.cli track --data BAG`` (eval.sources: frames from the bag straight
          into the tracker, no HDF5)
  import  the path ``track`` took before streaming, in one process: the bag imported into the
          store (``eval.importers.rosbag.import_bag``), then the store tracked (the baseline)
  source  the bag source alone (``eval.sources.bag.BagRecording``): every frame read and
          dropped, no tracker; separates the source's memory from the tracker's and the
          outputs' (which hold O(T) poses and covariances by design)

``growth_mb``: peak at the longest minus the shortest length, per mode; flat means the stream's
growth is small against the frames' size (``frames_mb``, what the import holds). Also checks
that the stream run leaves no HDF5 file in its output.

Usage: python -m bench.track_memory [--steps 300,3000] [--estimators optical_flow]
                                    [--tracker graph] [--modes stream,import,source] --work DIR
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MAPPING = ("camera_topic: /camera/image_raw\ntactile_topic: /tactile/image_raw\n"
           "pose_topic: /gripper/pose\nrate_hz: 15\n")


def synthetic_bag(path: Path, steps: int, seed: int = 0) -> Path:
    """A ``steps``-step grasp as a ROS 1 bag (``eval.export_sensors.write_sequence_bag``)."""
    from eval.export_sensors import write_sequence_bag
    from eval.sequence import Sequence
    from fusion.frames import pose_changes

    rng = np.random.default_rng(seed)
    t = np.arange(steps) / 15.0
    g = np.column_stack([300 + 2 * t, -40 + 5 * np.sin(0.3 * t), 0.2 + 0.01 * t])
    seq = Sequence("synthetic", t, camera=rng.integers(0, 256, (steps, 80, 120), dtype=np.uint8),
                   tactile=rng.integers(0, 256, (steps, 160, 120), dtype=np.uint8),
                   gripper_poses=g, ground_truth=pose_changes(g), pregrasp_pose=g[0])
    return write_sequence_bag(path, seq, ros=1)


def child_import(bag: Path, mapping: Path, out: Path, estimators: str, tracker: str) -> None:
    """The baseline: import into the store, then track the store (the pre-streaming path)."""
    from eval.commands.ros import tracker_factory
    from eval.importers.mapping import load_mapping
    from eval.importers.rosbag import import_bag
    from eval.offline import run_track
    from eval.store import Dataset

    make = tracker_factory(tracker=tracker, checkpoint=None, estimators=estimators.split(","))
    import_bag(bag, out / "imported", load_mapping(mapping), overwrite=True)
    ds = Dataset.open(out / "imported")
    run_track(ds, ds.names, make, out / "run", config={}, bag_format="none", progress=False)


def child_source(bag: Path, mapping: Path) -> None:
    """Every frame of every grasp from the bag source, nothing kept (a checksum is printed)."""
    from eval.importers.mapping import load_mapping
    from eval.sources.bag import BagRecording

    rec = BagRecording.open(bag, load_mapping(mapping))
    total = sum(int(fr.camera[0, 0]) + int(fr.tactile[0, 0]) for n in rec.names for fr in rec.load(n))
    print(total)


def measure(argv: list[str]) -> dict[str, float]:
    """Peak RSS (MiB) and wall time (s) of one child process."""
    import tempfile

    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as log:  # a file, not a pipe: a full pipe would block the child
        proc = subprocess.Popen([sys.executable, *argv], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        log.seek(max(0, log.seek(0, 2) - 2000))
        err = log.read().decode(errors="replace")
    if proc.returncode:
        raise SystemExit(f"child {' '.join(argv)} failed ({proc.returncode}): {err}")
    return {"peak_rss_mb": round(usage.ru_maxrss / 1024.0, 1), "wall_s": round(time.perf_counter() - t0, 1)}


def run_length(steps: int, work: Path, modes: list[str], estimators: str, tracker: str) -> list[dict]:
    # the bag is written by a child too: Linux carries a parent's peak RSS into a child's
    # ru_maxrss across fork / exec, so the parent must never hold the frames itself
    bag = work / f"grasp{steps}.bag"
    measure(["-m", "bench.track_memory", "--child-bag", str(bag), "--steps", str(steps), "--work", str(work)])
    mapping = work / "mapping.yaml"
    mapping.write_text(MAPPING)
    rows = []
    for mode in modes:
        out = work / f"{mode}{steps}"
        if mode == "stream":
            argv = ["-m", "eval.cli", "track", "--data", str(bag), "--mapping", str(mapping),
                    "--out", str(out), "--estimators", estimators, "--tracker", tracker,
                    "--bag-format", "none"]
        elif mode == "source":
            argv = ["-m", "bench.track_memory", "--child-source", str(bag), "--mapping", str(mapping),
                    "--work", str(out)]
        else:
            argv = ["-m", "bench.track_memory", "--child-import", str(bag), "--mapping", str(mapping),
                    "--work", str(out), "--estimators", estimators, "--tracker", tracker]
        row = {"steps": steps, "mode": mode, **measure(argv)}
        if mode == "stream":
            row["hdf5_files"] = len(list(out.rglob("*.h5")))
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", default="300,3000", help="comma list of grasp lengths")
    ap.add_argument("--modes", default="stream,import,source")
    ap.add_argument("--estimators", default="optical_flow")
    ap.add_argument("--tracker", default="graph")
    ap.add_argument("--work", type=Path, required=True, help="scratch directory for bags and runs")
    ap.add_argument("--mapping", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--child-import", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--child-source", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--child-bag", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_bag:
        synthetic_bag(args.child_bag, int(args.steps))
        return
    if args.child_source:
        child_source(args.child_source, args.mapping)
        return
    if args.child_import:
        child_import(args.child_import, args.mapping, args.work, args.estimators, args.tracker)
        return
    args.work.mkdir(parents=True, exist_ok=True)
    lengths = [int(s) for s in args.steps.split(",")]
    modes = args.modes.split(",")
    rows = [r for n in lengths for r in run_length(n, args.work, modes, args.estimators, args.tracker)]
    peak = {(r["mode"], r["steps"]): r["peak_rss_mb"] for r in rows}
    lo, hi = min(lengths), max(lengths)
    growth = {m: round(peak[(m, hi)] - peak[(m, lo)], 1) for m in modes}
    frames_mb = round((hi - lo) * (80 * 120 + 160 * 120) / 2**20, 1)
    import resource

    floor = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    print(json.dumps({"bench": "track_memory", "python": platform.python_version(),
                      "parent_peak_rss_mb": floor,  # a lower bound of every child's reading
                      "estimators": args.estimators, "tracker": args.tracker, "rows": rows,
                      "growth_mb": growth, "frames_mb_between_lengths": frames_mb,
                      "ratio_import_over_stream_at_longest":
                          round(peak[("import", hi)] / peak[("stream", hi)], 2)
                          if {"import", "stream"} <= set(modes) else None}, indent=1))


if __name__ == "__main__":
    main()
