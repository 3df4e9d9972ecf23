"""Real-robot commands: ``import-bag`` (ROS 1 / ROS 2 bags), ``export`` and ``track``.

Thin typer wrappers: the work is in :mod:`eval.importers.rosbag`, :mod:`eval.export` and
:mod:`eval.tracking`; heavy imports (rosbags, cv2, gtsam, torch) happen inside the commands.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from eval.commands import options as opt


def import_bag(
    bag: Path = typer.Argument(..., help="ROS 1 .bag file or ROS 2 bag directory (sqlite3 or mcap)"),
    out: Path = opt.out_option("output dataset directory (created atomically)"),
    camera_topic: Optional[str] = typer.Option(None, help="sensor_msgs/Image or CompressedImage"),
    tactile_topic: Optional[str] = typer.Option(None, help="sensor_msgs/Image or CompressedImage"),
    pose_topic: Optional[str] = typer.Option(None, help="PoseStamped (or similar) topic, or /tf"),
    pose_frame: Optional[str] = typer.Option(None, help="parent:child frames of a TF chain"),
    rate: Optional[float] = typer.Option(None, "--rate-hz", "--rate",
                                         help="target rate in Hz (default 15, the paper's)"),
    mapping: Optional[Path] = typer.Option(None, help="YAML mapping file with any of these settings"),
    grasp_topic: Optional[str] = typer.Option(None, help="gripper state: Bool, JointState or Float"),
    grasps: Optional[str] = typer.Option(None, help="grasps as t0:t1,t0:t1 (s from the bag start)"),
    tolerance: Optional[float] = typer.Option(None, help="sync tolerance in seconds (default 0.02)"),
    overwrite: bool = typer.Option(False, help="replace an existing output directory"),
) -> None:
    """Import a ROS bag: synchronise, resample, split into grasps, write the sequence store.

    Example: inhand import-bag recording.bag --out DATA/robot --mapping robot.yaml
    """
    from eval.importers.mapping import load_mapping, parse_grasps
    from eval.importers.rosbag import import_bag as run_import

    cfg = load_mapping(mapping, camera_topic=camera_topic, tactile_topic=tactile_topic,
                       pose_topic=pose_topic, pose_frame=pose_frame, rate_hz=rate,
                       grasp_topic=grasp_topic, sync_tolerance_s=tolerance,
                       grasps=parse_grasps(grasps) if grasps else None)
    report = run_import(bag, out, cfg, overwrite=overwrite, progress=True)
    for line in report.warnings:
        typer.echo(f"inhand: warning: {line}", err=True)
    typer.echo(f"{out}: {len(report.sequences)} grasp(s), {sum(report.lengths)} steps at "
               f"{cfg.rate_hz:g} Hz, {report.dropped} step(s) dropped")


def _checkpoint_file(path: Path | None) -> Path | None:
    """A checkpoint file, or a training run directory's checkpoint (the one resolver,
    :func:`dgml.checkpoint.resolve_checkpoint`: calibrated.pt, else best.pt, else last.pt)."""
    if path is None:
        return None
    from dgml.checkpoint import resolve_checkpoint

    return resolve_checkpoint(path)


def check_calibration(calibration: Path | None) -> None:
    """Read ``--calibration`` once, before any grasp: a missing or malformed file is one line."""
    if calibration is not None:
        from estimators.calibration import load_models

        load_models(str(Path(calibration).resolve()))


def tracker_factory(*, tracker: str | opt.Tracker, checkpoint: Path | None, estimators: list[str],
                    calibration: Path | None = None, pin_start: bool | None = None,
                    dgml_graph: Path | None = None):
    """``seq -> fusion.api.InHandTracker`` with fresh estimators per grasp, built by the one
    factory (:func:`estimators.factory.build`) from a typed :class:`InHandConfig`; names are
    checked here, before any grasp is read. ``calibration``: a calibration file
    (``inhand calibrate-estimators``) every sensor section uses instead of its shipped default;
    ``pin_start``: the graph's loop closures to the contact step as unary factors
    (:class:`fusion.trackers.FactorGraphTracker`; None: the graph's default, on);
    ``dgml_graph``: a stored step graph of the checkpoint for DGML (the int8 one of
    ``inhand export-onnx --int8-data``)."""
    from estimators.calibration import sensor_with_default
    from estimators.factory import ESTIMATORS, EstimatorConfig, InHandConfig, TrackerConfig, build
    from eval.offline import TrackError

    if tracker not in list(opt.Tracker):  # the CLI's choice check; here for callers in Python
        raise TrackError(f"--tracker {tracker!r}: expected graph or ekf")
    tracker = opt.Tracker(tracker).value
    if pin_start is not None and tracker != "graph":
        flag = "--pin-start" if pin_start else "--no-pin-start"
        raise TrackError(f"{flag}: applies to --tracker graph, not {tracker}")
    if not estimators:
        raise TrackError(f"--estimators: give at least one of {', '.join(ESTIMATORS)}")
    for name in estimators:
        if name not in ESTIMATORS:
            raise TrackError(f"--estimators: unknown estimator {name!r} ({', '.join(ESTIMATORS)})")
    if "dgml" in estimators and checkpoint is None:
        raise TrackError("--estimators dgml needs --checkpoint (a .pt file or a training run directory)")
    dgml = {"checkpoint": str(checkpoint)}
    if dgml_graph is not None:
        if "dgml" not in estimators:
            raise TrackError(f"--dgml-graph {dgml_graph}: needs --estimators with dgml")
        if not Path(dgml_graph).is_file():
            raise TrackError(f"--dgml-graph {dgml_graph}: no such file (inhand export-onnx writes one)")
        dgml["onnx_graph"] = str(dgml_graph)
    settings = {} if pin_start is None else {"pin_start": pin_start}
    cfg = InHandConfig(tracker=TrackerConfig(backend=tracker, **settings), estimators=[
        EstimatorConfig(name=n, params=dgml if n == "dgml" else {}) for n in estimators])
    # each section's shipped calibration made explicit (sim.json on simulated grasps), as
    # `inhand eval` and the experiments build them: one way to build
    check_calibration(calibration)
    return lambda seq: build(cfg, sensor=sensor_with_default(seq.meta, calibration=calibration))


def _resolved_pin_start(tracker: str, pin_start: bool | None) -> bool | None:
    """What the graph runs with (its default when not given); None for other back-ends."""
    from estimators.factory import TrackerConfig

    if tracker != "graph":
        return None
    return TrackerConfig().pin_start if pin_start is None else pin_start


def track(
    data: Optional[Path] = opt.input_argument("dataset directory, or a ROS bag (ROS 1 .bag, ROS 2 "
                                              "sqlite3 or mcap directory), streamed with --mapping"),
    out: Path = opt.out_option(),
    checkpoint: Optional[Path] = opt.checkpoint_option(),
    tracker: opt.Tracker = opt.tracker_option(),
    estimators: str = typer.Option("dgml", help="comma list: dgml, optical_flow, tactile_slip, tactile_markers, tactile_icp"),
    split: Optional[str] = typer.Option(None, help="track only this split of the dataset"),
    mapping: Optional[Path] = typer.Option(None, help="bag mapping file (when DATA is a bag)"),
    bag_format: opt.BagFormat = opt.bag_format_option(),
    data_flag: Optional[Path] = opt.deprecated_input_flag(),
    calibration: Optional[Path] = typer.Option(None, help="calibration JSON (inhand calibrate-estimators) "
                                               "for every sensor section (default: the shipped ones)"),
    pin_start: Optional[bool] = typer.Option(None, "--pin-start/--no-pin-start", help="graph: loop closures "
                                             "to the contact step as unary factors (default: on; cheaper on "
                                             "long grasps, same estimates; docs/speed.md)"),
    dgml_graph: Optional[Path] = typer.Option(None, help="DGML step graph of the checkpoint for onnxruntime "
                                              "(the int8 one of inhand export-onnx --int8-data; docs/speed.md)"),
) -> None:
    """Track recorded grasps offline: TUM/CSV/bag exports, a plot per grasp, config and metrics.

    A bag is streamed frame by frame into the tracker (no HDF5 copy; eval.sources).

    Example: inhand track DATA/robot.bag --mapping robot.yaml --out OUT --estimators tactile_slip
    """
    from common.atomic import staged_dir
    from eval.offline import run_track
    from eval.sources import open_recording

    ckpt = _checkpoint_file(checkpoint)
    make = tracker_factory(tracker=tracker, checkpoint=ckpt,
                           estimators=[e.strip() for e in estimators.split(",") if e.strip()],
                           calibration=calibration, pin_start=pin_start, dgml_graph=dgml_graph)
    tracker, bag_format = tracker.value, bag_format.value
    if bag_format != "none":
        opt.require_extra("rosbags", extra="ros", why=f"--bag-format {bag_format} (or give --bag-format none)")
    config = {"data": str(data), "checkpoint": None if ckpt is None else str(ckpt), "tracker": tracker,
              "estimators": estimators, "split": split, "bag_format": bag_format,
              "pin_start": _resolved_pin_start(tracker, pin_start),
              "calibration": None if calibration is None else str(calibration.resolve()),
              "dgml_graph": None if dgml_graph is None else str(dgml_graph.resolve())}
    recording = open_recording(data, mapping=mapping, progress=True)  # before anything is written
    for line in recording.notes:
        typer.echo(f"inhand: warning: {line}", err=True)
    names = recording.split(split) if split else recording.names
    if getattr(recording, "mapping", None) is not None:  # a bag: what `export RUN` needs later
        config["mapping"] = recording.mapping.model_dump(mode="json")
        config["stamp_offsets_ns"] = {n: int(recording.meta(n).get("stamp_offset_ns", 0)) for n in names}
    with staged_dir(out, markers=("config.json", "metrics.json"), inputs=(data,)) as tmp:  # swapped whole
        metrics = run_track(recording, names, make, tmp, config=config, bag_format=bag_format)
    pooled = metrics.get("pooled", {}).get("in_hand")
    summary = (f", in-hand ATE {pooled['ate_trans_mm']:.3f} mm / {pooled['ate_rot_deg']:.3f} deg"
               if pooled else "")
    typer.echo(f"{out}: {len(names)} grasp(s) tracked{summary}")


def export(
    source: Path = typer.Argument(..., help="a dataset directory (ground truth) or a track results directory"),
    out: Path = opt.out_option("output directory"),
    formats: str = typer.Option("tum,csv,bag", help="comma list of tum, csv, bag (poses), "
                                "sensorbag (a dataset's frames, gripper poses and state as a bag)"),
    bag_format: opt.BagFormat = opt.bag_format_option("bag format of bag / sensorbag (not none)"),
) -> None:
    """Export trajectories as TUM files (evo), CSV with covariances and a pose bag.

    Example: inhand export OUT --out OUT/exports --formats tum,csv
    """
    import json

    from common.atomic import staged_dir
    from eval.offline import export_tracks
    from eval.store import atomic_write_text

    fmts = [f.strip() for f in formats.split(",") if f.strip()]
    if {"bag", "sensorbag"} & set(fmts):
        opt.require_extra("rosbags", extra="ros", why="--formats bag / sensorbag")
    with staged_dir(out, markers=("poses", "poses.bag", "sensors", "sensors.bag", "export.json"),
                    inputs=(source,)) as tmp:
        written = export_tracks(source, tmp, formats=fmts, bag_format=bag_format.value)
        atomic_write_text(tmp / "export.json", json.dumps({"source": str(source), "formats": fmts}))
    typer.echo(f"{out}: {len(written)} file(s) written")
