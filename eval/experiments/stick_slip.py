"""Stick or slip against ground truth: the tracker's estimate with printed gel markers.

With a contact-bound estimator (the markers) ``InHandTracker`` outputs the slip-probability
mixture of a stick track (every estimator) and a slip track (no contact-bound one;
:mod:`fusion.hypotheses`). On real recordings nothing says which track is right; the simulator
does, and it moves its markers only with the gel's shear, never with an object that slides
across the gel (docs/sim_realism.md), as real markers do. This runs the factory's default
tracker (``inhand slip``'s configuration: the four classical estimators, DGML with a
checkpoint) over simulated grasps with markers and scores the three tracks' motion since
contact against the ground truth, per grasp and pooled.

    inhand simulate --preset small --seed 0 --markers --out DATA
    python -m eval.experiments.stick_slip --data DATA --checkpoint dgml/pretrained/dgml.pt \
        --out OUT [--tracker graph|ekf] [--split eval|all|NAME] [--max-sequences N] [--calibration FILE]

``OUT``: ``config.json`` (the resolved options), ``metrics.json`` (pooled and per grasp),
``stick_slip.md`` (the tables) and ``stick_slip.png`` (translation ATE per grasp).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from eval.errors import EvalError
from eval.metrics import pool_tracking, tracking_metrics

TRACKS = ("estimate", "stick", "slip")
MARKER = "metrics.json"


def tracks_of(states: Sequence[Any]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{track: (poses (T, 3), covariances (T, 3, 3))}`` of one grasp's ``TrackState`` list:
    the estimate (``change``) and, where the tracker mixed two, its stick and slip tracks (a
    state without hypotheses counts its estimate for both)."""
    def stack(pick: Callable[[Any], Any]) -> tuple[np.ndarray, np.ndarray]:
        est = [pick(s) for s in states]
        return np.array([e.pose for e in est]), np.array([e.covariance for e in est])

    return {"estimate": stack(lambda s: s.change),
            "stick": stack(lambda s: s.change if s.hypotheses is None else s.hypotheses.stick),
            "slip": stack(lambda s: s.change if s.hypotheses is None else s.hypotheses.slip)}


def grasp_row(states: Sequence[Any], truth: np.ndarray) -> dict[str, Any]:
    """Per track: ATE / RPE / ANEES / coverage of the motion since contact (``eval.metrics``),
    plus the grasp's largest slip probability and true distance moved (mm)."""
    ref = np.asarray(truth, np.float64)[: len(states)]
    row: dict[str, Any] = {k: tracking_metrics(p, c, ref) for k, (p, c) in tracks_of(states).items()}
    row["max_slip_probability"] = float(max(s.slip.probability for s in states))
    row["true_motion_mm"] = float(np.max(np.hypot(ref[:, 0], ref[:, 1])))
    return row


def pooled(rows: Mapping[str, Mapping[str, Any]], data: Mapping[str, tuple]) -> dict[str, dict[str, float]]:
    """Every track's metrics pooled over the grasps (``eval.metrics.pool_tracking``);
    ``data[name] = (tracks_of(...), truth)``."""
    return {k: pool_tracking((data[n][0][k][0], data[n][0][k][1], data[n][1]) for n in rows) for k in TRACKS}


def run(dataset: Any, names: Sequence[str], make_tracker: Callable[[Any], Any], *,
        progress: Callable[[Sequence[str]], Any] = lambda xs: xs) -> dict[str, Any]:
    """Track every named grasp with a fresh tracker; ``{"pooled": ..., "grasps": ...}``."""
    from eval.slip import track_states

    rows, data = {}, {}
    for name in progress(names):
        seq = dataset.load(name)
        if seq.ground_truth is None:
            raise EvalError(f"{dataset.root}: grasp {name!r} has no ground truth to score the tracks against")
        states = track_states(make_tracker(seq), seq)
        truth = np.asarray(seq.ground_truth, np.float64)[: len(states)]
        rows[name], data[name] = grasp_row(states, truth), (tracks_of(states), truth)
    return {"pooled": pooled(rows, data), "grasps": rows}


def report(result: Mapping[str, Any]) -> str:
    """The markdown tables of one run."""
    lines = ["| track | ATE mm | ATE deg | ANEES | coverage95 |", "|---|---|---|---|---|"]
    for k in TRACKS:
        m = result["pooled"][k]
        lines.append(f"| {k} | {m['ate_trans_mm']:.3f} | {m['ate_rot_deg']:.3f} | {m['anees']:.2f} | "
                     f"{m['coverage95']:.3f} |")
    lines += ["", "| grasp | moved mm | max p | " + " | ".join(f"{k} ATE mm / ANEES" for k in TRACKS) + " |",
              "|---|---|---|" + "---|" * len(TRACKS)]
    for name, g in result["grasps"].items():
        cells = " | ".join(f"{g[k]['ate_trans_mm']:.2f} / {g[k]['anees']:.1f}" for k in TRACKS)
        lines.append(f"| {name} | {g['true_motion_mm']:.1f} | {g['max_slip_probability']:.2f} | {cells} |")
    return "\n".join(lines) + "\n"


def plot(result: Mapping[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["grasps"])
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * len(names)), 3.8))
    for k, (track, colour) in enumerate(zip(TRACKS, ("C0", "C3", "C2"))):
        ax.bar(x + (k - 1) * 0.27, [result["grasps"][n][track]["ate_trans_mm"] for n in names], 0.27,
               label=track, color=colour)
    ax.set_xticks(x, names, rotation=75, fontsize=7)
    ax.set_ylabel("motion since contact, ATE (mm)")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _config(args: Any, ds: Any, ckpt: Path | None, calibration: Path | None, n: int) -> dict[str, Any]:
    """The resolved options of a run, with the digests of what it read (config.json)."""
    from estimators.learned_chain import checkpoint_digest
    from eval.store import sha256_file

    gen = ds.attrs.get("generator", {})
    return {"data": str(args.data), "checkpoint": args.checkpoint,
            "checkpoint_sha256": None if ckpt is None else checkpoint_digest(ckpt),
            "tracker": args.tracker, "split": args.split, "sequences": n,
            "calibration": None if calibration is None else {"file": calibration.name,
                                                              "sha256": sha256_file(calibration)},
            "simulated": None if not gen else {
                "preset": gen["config"].get("preset"), "seed": gen.get("seed"),
                "markers": gen["config"].get("tactile", {}).get("markers")}}


def main(argv: list[str] | None = None) -> int:
    """Known errors (a bad dataset, split, checkpoint or calibration, a grasp without ground
    truth, an OUT that is not a previous result) are one line on stderr and exit 1, with
    nothing written (the result is staged and swapped in whole)."""
    import argparse
    import sys

    from tqdm import tqdm

    from common.atomic import staged_dir
    from estimators.errors import EstimatorError
    from eval.commands.slip import SHIPPED, default_checkpoint
    from eval.slip import tracker_builder
    from eval.store import Dataset

    ap = argparse.ArgumentParser(prog="python -m eval.experiments.stick_slip")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--checkpoint", default=SHIPPED, help="shipped | none | FILE or run directory")
    ap.add_argument("--tracker", choices=("graph", "ekf"), default="graph")
    ap.add_argument("--split", default="eval", help="a split of the dataset, or 'all'")
    ap.add_argument("--max-sequences", type=int, default=None)
    ap.add_argument("--calibration", type=Path, default=None,
                    help="a calibration file (inhand calibrate-estimators) instead of the shipped default")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    try:
        ckpt = default_checkpoint(args.checkpoint)
        ds = Dataset.open(args.data)
        names = (ds.names if args.split == "all" else ds.split(args.split))[: args.max_sequences]
        calibration = None if args.calibration is None else args.calibration.resolve()
        build = tracker_builder(checkpoint=ckpt, backend=args.tracker, calibration=calibration)
        result = run(ds, names, lambda seq: build(seq)[0], progress=lambda xs: tqdm(xs, desc="stick/slip"))
        config = _config(args, ds, ckpt, calibration, len(names))
        with staged_dir(args.out, markers=(MARKER,)) as tmp:
            (tmp / "config.json").write_text(json.dumps(config, indent=1))
            (tmp / MARKER).write_text(json.dumps(result, indent=1))
            (tmp / "stick_slip.md").write_text(report(result))
            plot(result, tmp / "stick_slip.png")
    except (EvalError, EstimatorError, FileExistsError, OSError) as exc:
        print(f"stick_slip: {exc}", file=sys.stderr)
        return 1
    print(report(result).split("\n\n")[0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
