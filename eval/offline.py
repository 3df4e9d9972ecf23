"""Offline tracking of recorded grasps (``inhand track``): run, export, plot, score.

A *step tracker* is anything with the step-by-step planner API of ``fusion.api.InHandTracker``:
``start(*, pre_grasp_pose, covariance, gripper_pose, stamp, camera, tactile)`` and
``step(*, camera, tactile, gripper_pose, stamp)``, each returning a track state that carries
the object's in-hand pose (gripper frame) and world pose (robot frame) with covariances.
:func:`track_sequence` streams one :class:`~eval.sequence.Sequence` through it;
:func:`write_grasp` writes TUM, CSV and a plot; :func:`grasp_metrics` scores the estimate
against the paper's ground truth (in-hand reference as in :mod:`eval.experiments.tracking`).
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from common.atomic import atomic_write_bytes
from eval.errors import EvalError
from eval.export import PoseTrack, write_csv, write_tum
from eval.sequence import Sequence
from eval.sources import Source, as_source
from fusion.frames import world_poses


class TrackError(EvalError):
    """Tracking cannot run (no tracker available, bad checkpoint, bad tracker output)."""


class StepTracker(Protocol):
    def start(self, *, pre_grasp_pose: np.ndarray, covariance: np.ndarray,
              gripper_pose: np.ndarray | None = None, stamp: float = 0.0,
              camera: np.ndarray | None = None, tactile: np.ndarray | None = None) -> Any: ...

    def step(self, *, camera: np.ndarray | None, tactile: np.ndarray | None,
             gripper_pose: np.ndarray | None, stamp: float) -> Any: ...


@dataclass(frozen=True)
class GraspTrack:
    """One tracked grasp: stamps (T,) s; poses (T, 3) mm/mm/rad; covariances (T, 3, 3).

    ``in_hand`` is the object pose in the gripper frame, ``world`` in the robot frame;
    ``extras`` holds per-step scalars (gate values, health flags as 0/1), (T,) each.
    """

    name: str
    stamps: np.ndarray
    in_hand: np.ndarray
    in_hand_cov: np.ndarray
    world: np.ndarray
    world_cov: np.ndarray
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)


def _estimate(state: Any, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(pose (3,), covariance (3, 3)) of ``kind`` ('in_hand' or 'world') from a track state.

    Accepts a ``PoseEstimate``-like attribute (``state.in_hand.pose``) or flat attributes
    (``state.in_hand_pose`` / ``state.in_hand_covariance``).
    """
    est = getattr(state, kind, None)
    if est is not None and hasattr(est, "pose"):
        pose, cov = est.pose, est.covariance
    else:
        pose = getattr(state, f"{kind}_pose", None)
        cov = getattr(state, f"{kind}_covariance", getattr(state, f"{kind}_cov", None))
    if pose is None or cov is None:
        raise TrackError(f"tracker state {type(state).__name__} has no {kind} pose and covariance")
    pose, cov = np.asarray(pose, np.float64), np.asarray(cov, np.float64)
    if pose.shape != (3,) or cov.shape != (3, 3):
        raise TrackError(f"tracker state {kind}: pose {pose.shape} / covariance {cov.shape}, "
                         f"expected (3,) / (3, 3)")
    return pose, cov


def _scalars(state: Any) -> dict[str, float]:
    """Gate values, the slip probability (and, with contact-bound estimators, the slip track's
    weight: :mod:`fusion.hypotheses`) and health flags of a state as floats (missing ones are
    left out)."""
    out: dict[str, float] = {}
    for key in ("alpha", "beta"):
        val = getattr(state, key, None)
        if val is None and isinstance(getattr(state, "gates", None), Mapping):
            val = state.gates.get(key)
        if val is not None and np.isscalar(val):
            out[key] = float(val)
    slip = getattr(state, "slip", None)
    if slip is not None and np.isscalar(getattr(slip, "probability", None)):
        out["slip_probability"] = float(slip.probability)
    hyp = getattr(state, "hypotheses", None)
    if hyp is not None and np.isscalar(getattr(hyp, "weight", None)):
        out["slip_track_weight"] = float(hyp.weight)   # with contact-bound estimators only
    health = getattr(state, "health", None)
    if isinstance(health, Mapping):
        out.update({f"health_{k}": float(bool(v)) for k, v in health.items() if np.isscalar(v)})
    elif isinstance(health, (set, frozenset, list, tuple)):
        out.update({f"health_{k}": 1.0 for k in health})
    return out


def track_sequence(tracker: StepTracker, seq: Sequence | Source, *,
                   progress: Callable[[], None] | None = None) -> GraspTrack:
    """Stream ``seq`` (a Sequence or an :class:`eval.sources.Source`) frame by frame through
    ``tracker`` (started at frame 0 with the pre-grasp prior); frames are not kept."""
    est: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"in_hand": [], "world": []}
    scalars: list[dict[str, float]] = []
    for fr in as_source(seq):
        if not scalars:
            state = tracker.start(pre_grasp_pose=np.asarray(seq.pregrasp_pose, np.float64),
                                  covariance=np.asarray(seq.pregrasp_cov, np.float64),
                                  gripper_pose=fr.gripper_pose, stamp=fr.stamp,
                                  camera=fr.camera, tactile=fr.tactile)
        else:
            state = tracker.step(camera=fr.camera, tactile=fr.tactile,
                                 gripper_pose=fr.gripper_pose, stamp=fr.stamp)
            if progress is not None:
                progress()
        for kind in est:  # what the result needs, not the whole state (memory per step)
            est[kind].append(_estimate(state, kind))
        scalars.append(_scalars(state))
    if len(scalars) != seq.length:
        raise TrackError(f"{seq.name}: the source gave {len(scalars)} frame(s), its header {seq.length}")
    keys = sorted({k for s in scalars for k in s})
    # a health flag absent at a step is 0 there; a gate value absent is unknown (NaN)
    extras = {k: np.array([s.get(k, 0.0 if k.startswith("health_") else np.nan) for s in scalars])
              for k in keys}
    return GraspTrack(seq.name, np.asarray(seq.stamps, np.float64),
                      np.stack([p for p, _ in est["in_hand"]]), np.stack([c for _, c in est["in_hand"]]),
                      np.stack([p for p, _ in est["world"]]), np.stack([c for _, c in est["world"]]),
                      extras)


def references(seq: Sequence) -> dict[str, np.ndarray] | None:
    """True in-hand and world object poses (T, 3) from the ground truth, or None without it."""
    if seq.ground_truth is None:
        return None
    from eval.experiments.tracking import reference_poses

    in_hand = reference_poses(seq)
    grippers = None if seq.gripper_poses is None else np.asarray(seq.gripper_poses, np.float64)
    g0 = np.zeros(3) if grippers is None else grippers[0]
    gen = seq.meta.get("generator", {}) if isinstance(seq.meta.get("generator"), dict) else {}
    pre = np.asarray(gen.get("pregrasp_true", seq.meta.get("pregrasp_true", seq.pregrasp_pose)), float)
    world = world_poses(np.asarray(seq.ground_truth, np.float64), gripper0=g0, pregrasp=pre,
                        grippers=grippers)
    return {"in_hand": in_hand, "world": world}


def grasp_metrics(track: GraspTrack, refs: Mapping[str, np.ndarray] | None) -> dict[str, Any]:
    """ATE / RPE / NEES of the in-hand and world estimates (``eval.metrics.tracking_metrics``)."""
    from eval.metrics import tracking_metrics

    out: dict[str, Any] = {"steps": int(len(track.stamps))}
    for key, val in track.extras.items():
        if np.isfinite(val).any():
            out[f"mean_{key}"] = float(np.nanmean(val))
    if refs is None:
        return out
    out["in_hand"] = tracking_metrics(track.in_hand, track.in_hand_cov, refs["in_hand"])
    out["world"] = tracking_metrics(track.world, track.world_cov, refs["world"])
    return out


def write_grasp(folder: Path, track: GraspTrack, refs: Mapping[str, np.ndarray] | None) -> list[Path]:
    """TUM + CSV per estimate (and TUM of the references), an .npz of the track, and a plot."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for kind in ("in_hand", "world"):
        pose, cov = getattr(track, kind), getattr(track, f"{kind}_cov")
        paths.append(write_tum(folder / f"{kind}.tum", track.stamps, pose))
        paths.append(write_csv(folder / f"{kind}.csv", track.stamps, pose, cov, extras=track.extras))
        if refs is not None:
            paths.append(write_tum(folder / f"{kind}_reference.tum", track.stamps, refs[kind]))
    buf = io.BytesIO()
    np.savez(buf, stamps=track.stamps, in_hand=track.in_hand, in_hand_cov=track.in_hand_cov,
             world=track.world, world_cov=track.world_cov,
             **{f"extra_{k}": v for k, v in track.extras.items()})
    atomic_write_bytes(folder / "track.npz", buf.getvalue())
    paths.append(folder / "track.npz")
    paths.append(plot_grasp(folder / "trajectory.png", track, refs))
    return paths


def load_grasp(folder: Path) -> GraspTrack:
    """Read a grasp written by :func:`write_grasp` (``track.npz``)."""
    path = Path(folder) / "track.npz"
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:  # a damaged .npz is not a zip
        raise TrackError(f"{path}: cannot read track ({exc})") from None
    missing = {"stamps", "in_hand", "in_hand_cov", "world", "world_cov"} - set(data)
    if missing:
        raise TrackError(f"{path}: missing array(s) {sorted(missing)}")
    extras = {k[6:]: v for k, v in data.items() if k.startswith("extra_")}
    return GraspTrack(Path(folder).name, data["stamps"], data["in_hand"], data["in_hand_cov"],
                      data["world"], data["world_cov"], extras)


def plot_grasp(path: Path, track: GraspTrack, refs: Mapping[str, np.ndarray] | None) -> Path:
    """In-hand x-y path, x/y/theta over time with 2-sigma bands, estimate vs reference (Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(15, 3.4))
    est, cov = track.in_hand, track.in_hand_cov
    t = track.stamps - track.stamps[0]
    axes[0].plot(est[:, 0], est[:, 1], label="estimate")
    if refs is not None:
        axes[0].plot(refs["in_hand"][:, 0], refs["in_hand"][:, 1], "k--", label="reference")
    axes[0].set(xlabel="x (mm)", ylabel="y (mm)", title=f"{track.name}: in-hand pose")
    axes[0].axis("equal")
    axes[0].legend(fontsize=7)
    for i, (ax, lab) in enumerate(zip(axes[1:], ("x (mm)", "y (mm)", "theta (deg)"))):
        scale = np.degrees(1.0) if i == 2 else 1.0
        sigma = 2.0 * np.sqrt(np.maximum(cov[:, i, i], 0.0)) * scale
        ax.plot(t, est[:, i] * scale)
        ax.fill_between(t, est[:, i] * scale - sigma, est[:, i] * scale + sigma, alpha=0.25)
        if refs is not None:
            ax.plot(t, refs["in_hand"][:, i] * scale, "k--")
        ax.set(xlabel="time (s)", ylabel=lab)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def ros_tracks(tracks: list[GraspTrack], *, offsets_ns: Mapping[str, int] | None = None,
               prefix: str = "/inhand") -> dict[str, PoseTrack]:
    """``topic -> PoseTrack`` for a pose bag: per grasp ``in_hand`` (gripper) and ``world``."""
    out = {}
    for tr in tracks:
        offset = float((offsets_ns or {}).get(tr.name, 0)) * 1e-9
        safe = "".join(c if c.isalnum() or c == "_" else "_" for c in tr.name)
        out[f"{prefix}/{safe}/in_hand"] = PoseTrack(tr.stamps + offset, tr.in_hand, tr.in_hand_cov, "gripper")
        out[f"{prefix}/{safe}/world"] = PoseTrack(tr.stamps + offset, tr.world, tr.world_cov, "world")
    return out


def describe_tracker(tracker: Any) -> dict[str, Any]:
    """Back-end class and settings and each estimator's typed config, as far as they expose them."""
    out: dict[str, Any] = {"class": type(tracker).__name__}
    backend = getattr(tracker, "tracker", None)
    if backend is not None:
        out["backend"] = {"class": type(backend).__name__,
                          "gate_chi2": getattr(backend, "gate_chi2", None),
                          "process_sigma": np.sqrt(np.diag(backend.q)).tolist() if hasattr(backend, "q") else None,
                          "pin_start": getattr(backend, "pin_start", None)}
    ests = []
    for est in getattr(tracker, "estimators", []):
        cfg = getattr(est, "config", None)
        ests.append({"name": getattr(est, "name", type(est).__name__), "class": type(est).__name__,
                     "config": cfg.model_dump(mode="json") if hasattr(cfg, "model_dump") else None})
    out["estimators"] = ests
    return out


def save_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON atomically (numpy arrays and scalars become lists and numbers)."""
    from eval.store import atomic_write_text

    def plain(o: Any) -> Any:
        return o.tolist() if hasattr(o, "tolist") else str(o)

    atomic_write_text(path, json.dumps(obj, indent=1, default=plain))


def _pose_bag_path(out: Path, bag_format: str) -> tuple[Path, int, str] | None:
    formats = {"ros1": (out / "poses.bag", 1, "sqlite3"), "ros2": (out / "poses", 2, "sqlite3"),
               "mcap": (out / "poses", 2, "mcap"), "none": None}
    if bag_format not in formats:
        raise TrackError(f"--bag-format {bag_format!r}: expected one of {', '.join(formats)}")
    return formats[bag_format]


def run_track(dataset: Any, names: list[str], make_tracker: Callable[[Sequence], StepTracker],
              out: Path, *, config: Mapping[str, Any], bag_format: str = "ros2",
              progress: bool = True) -> dict[str, Any]:
    """Track the named grasps (a fresh ``make_tracker(seq)`` each); write exports, plots,
    ``config.json`` and ``metrics.json`` (per grasp and pooled over all steps) to ``out``."""
    from tqdm import tqdm

    from eval.export import write_pose_bag
    from eval.metrics import pool_tracking

    bag = _pose_bag_path(out, bag_format)
    if not names:
        raise TrackError(f"{dataset.root}: no sequences to track")
    out.mkdir(parents=True, exist_ok=True)
    config = dict(config)
    metrics: dict[str, Any] = {"grasps": {}}
    tracks, rows = [], {"in_hand": [], "world": []}
    total = sum(dataset.length(n) for n in names)
    with tqdm(total=total, desc="track", unit="step", disable=not progress) as bar:
        for name in names:
            seq = dataset.load(name)
            tracker = make_tracker(seq)
            if "resolved" not in config:  # what the first grasp's tracker was built with
                config["resolved"] = describe_tracker(tracker)
                save_json(out / "config.json", config)
            track = track_sequence(tracker, seq, progress=lambda: bar.update(1))
            bar.update(1)
            refs = references(seq)
            write_grasp(out / "grasps" / name, track, refs)
            metrics["grasps"][name] = grasp_metrics(track, refs)
            tracks.append(track)
            for kind in rows if refs is not None else ():
                rows[kind].append((getattr(track, kind), getattr(track, f"{kind}_cov"), refs[kind]))
    if rows["in_hand"]:
        metrics["pooled"] = {k: pool_tracking(v) for k, v in rows.items()}
    if bag is not None:  # stamped in the recording's ROS time
        offsets = {n: int(dataset.meta(n).get("stamp_offset_ns", 0)) for n in names}
        write_pose_bag(bag[0], ros_tracks(tracks, offsets_ns=offsets), ros=bag[1], storage=bag[2])
    save_json(out / "metrics.json", metrics)
    return metrics


def reference_tracks(dataset: Any) -> tuple[list[GraspTrack], dict[str, int]]:
    """Ground-truth in-hand and world trajectories of every sequence (zero covariance)."""
    tracks, offsets = [], {}
    for name in dataset.names:
        seq = dataset.load(name)
        refs = references(seq)
        if refs is None:
            raise TrackError(f"{dataset.root}: sequence {name!r} has no ground truth to export")
        zeros = np.zeros((seq.length, 3, 3))
        tracks.append(GraspTrack(name, np.asarray(seq.stamps, np.float64), refs["in_hand"], zeros,
                                 refs["world"], zeros))
        offsets[name] = int(seq.meta.get("stamp_offset_ns", 0))
    return tracks, offsets


def export_tracks(source: Path, out: Path, *, formats: list[str], bag_format: str = "ros2") -> list[Path]:
    """Export a dataset's ground truth or a track run's estimates as TUM / CSV / a pose bag."""
    from eval.export import write_pose_bag

    source, out = Path(source), Path(out)
    bad = sorted(set(formats) - {"tum", "csv", "bag", "sensorbag"})
    if bad or not formats:
        raise TrackError(f"--formats: expected tum, csv, bag and/or sensorbag, got {bad or formats}")
    bag = _pose_bag_path(out, bag_format)
    written: list[Path] = []
    if (source / "manifest.json").is_file():
        from eval.store import Dataset

        ds = Dataset.open(source)
        if "sensorbag" in formats:
            written.append(_sensor_bag(ds, out, bag_format))
        tracks, offsets = reference_tracks(ds)
    elif (source / "grasps").is_dir():
        tracks = [load_grasp(d) for d in sorted((source / "grasps").iterdir()) if (d / "track.npz").is_file()]
        offsets = _offsets_of_run(source)
    else:
        raise TrackError(f"{source}: neither a dataset (manifest.json) nor a track run (grasps/)")
    for tr in tracks:
        for kind in ("in_hand", "world"):
            pose, cov = getattr(tr, kind), getattr(tr, f"{kind}_cov")
            if "tum" in formats:
                written.append(write_tum(out / tr.name / f"{kind}.tum", tr.stamps, pose))
            if "csv" in formats:
                written.append(write_csv(out / tr.name / f"{kind}.csv", tr.stamps, pose, cov, extras=tr.extras))
    if "bag" in formats and bag is not None and tracks:
        written.append(write_pose_bag(bag[0], ros_tracks(tracks, offsets_ns=offsets), ros=bag[1], storage=bag[2]))
    return written


def _sensor_bag(ds: Any, out: Path, bag_format: str) -> Path:
    """All sequences of ``ds`` in one sensor bag (grasps 1 s apart, gripper state, pre-grasp)."""
    from eval.export_sensors import write_dataset_bag

    target = _pose_bag_path(out, bag_format)
    if target is None:
        raise TrackError("--formats sensorbag needs --bag-format ros1, ros2 or mcap")
    path = target[0].with_name("sensors.bag" if target[1] == 1 else "sensors")
    return write_dataset_bag(path, (ds.load(n) for n in ds.names), ros=target[1], storage=target[2])


def _offsets_of_run(run: Path) -> dict[str, int]:
    """ROS time offsets of the grasps of a track run, from the dataset its config names."""
    try:
        config = json.loads((run / "config.json").read_text())
        if "stamp_offsets_ns" in config:  # a streamed bag: no dataset to read them from
            return {k: int(v) for k, v in config["stamp_offsets_ns"].items()}
        data = Path(config["data"])
        if not (data / "manifest.json").is_file():
            data = run / "imported"
        from eval.store import Dataset

        ds = Dataset.open(data)
        return {n: int(ds.meta(n).get("stamp_offset_ns", 0)) for n in ds.names}
    except (OSError, KeyError, ValueError, EvalError):
        return {}
