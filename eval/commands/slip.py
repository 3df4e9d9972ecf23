"""``inhand slip``: per-grasp slip scores of the default tracker (work in :mod:`eval.slip`)."""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path
from typing import Iterator, Optional

import typer

from eval.commands import options as opt


SHIPPED = "shipped"


def default_checkpoint(choice: str) -> Path | None:
    """The DGML model of ``--checkpoint``: ``"none"`` -> None (classical only); ``"shipped"``
    -> the shipped ``dgml/pretrained/dgml.pt`` (None, with a warning, when this build has no
    torch or no shipped file); anything else a checkpoint file or run directory.

    Why DGML by default: the shipped model, trained on simulated grasps only, transfers to
    real camera + GelSight frames (docs/slip.md), and the slip model's estimator-against-fused
    evidence needs at least one estimator that a slip does not blind."""
    from eval.commands.ros import _checkpoint_file

    if choice.strip().lower() == "none":
        return None
    if choice != SHIPPED:
        return _checkpoint_file(Path(choice))
    import importlib.util

    from dgml.pretrained import ROOT

    shipped = ROOT / "dgml.pt"
    if importlib.util.find_spec("torch") is None or not shipped.is_file():
        typer.echo(f"inhand: warning: no shipped DGML ({shipped}, torch) in this build: classical "
                   f"estimators only", err=True)
        return None
    return shipped


def _is_bag(path: Path) -> bool:
    return (path.is_file() and path.suffix == ".bag") or (path / "metadata.yaml").is_file()


@contextlib.contextmanager
def _dataset(data: Path, *, mapping: Path | None, camera_prefix: str | None,
             tactile_prefix: str | None, rate_hz: float | None, sensor: Path | None) -> Iterator[object]:
    """The dataset at ``data``: a store as it is; a bag or an image-folder tree imported into a
    temporary directory that is removed afterwards."""
    from eval.slip import SlipError
    from eval.store import Dataset

    if (data / "manifest.json").is_file():
        yield Dataset.open(data)
        return
    if not data.exists():
        raise SlipError(f"{data}: no such dataset, bag or image-folder tree")
    with tempfile.TemporaryDirectory(prefix="inhand-slip-") as tmp:
        out = Path(tmp) / "dataset"
        if _is_bag(data):
            from eval.importers.mapping import load_mapping
            from eval.importers.rosbag import import_bag

            for line in import_bag(data, out, load_mapping(mapping), overwrite=True, progress=False).warnings:
                typer.echo(f"inhand: warning: {line}", err=True)
        else:
            from eval.importers.folder import FolderOptions, import_folders, load_sensor_yaml

            options = FolderOptions(camera_prefix=camera_prefix, tactile_prefix=tactile_prefix,
                                    rate_hz=rate_hz, sensor=load_sensor_yaml(sensor) if sensor else None)
            import_folders(data, out, options, progress=False)
        yield Dataset.open(out)


def slip(
    data: Path = typer.Argument(..., help="a dataset directory, an image-folder tree (imported on the "
                                "fly, like import-folder) or a ROS bag (imported with --mapping)"),
    out: Path = typer.Option(..., help="results directory (slip.json, slip.csv), replaced whole"),
    checkpoint: str = typer.Option(SHIPPED, help="DGML checkpoint file or training run directory "
                                   "beside the classical estimators; 'shipped' (default): "
                                   "dgml/pretrained/dgml.pt; 'none': classical estimators only"),
    labels: Optional[Path] = typer.Option(None, help="CSV of name,slip (1 slipped, 0 stable): "
                                          "adds the AUC of the fused score and of each estimator"),
    tracker: opt.Tracker = opt.tracker_option(),
    mapping: Optional[Path] = typer.Option(None, help="bag mapping file (when DATA is a bag)"),
    camera_prefix: Optional[str] = typer.Option(None, help="image folders: start of the camera files' names"),
    tactile_prefix: Optional[str] = typer.Option(None, help="image folders: start of the tactile files' names"),
    rate_hz: Optional[float] = opt.rate_hz_option(None, "image folders: recording rate in Hz (default: "
                                                  "a video's own rate, else 30)"),
    sensor: Optional[Path] = typer.Option(None, help="image folders: YAML with camera/tactile sensor sections"),
    calibration: Optional[Path] = typer.Option(None, help="calibration JSON (inhand calibrate-estimators) "
                                               "for every sensor section (default: the shipped ones)"),
) -> None:
    """Per-grasp slip scores of the default tracker: slip probability, flag and evidence.

    OUT holds slip.json (per grasp: fused SlipState summary, decision score, the tracker's
    counters, each estimator's own motion and health; AUCs with --labels) and slip.csv.
    Details and measured numbers: docs/slip.md.

    The shipped DGML runs beside the classical estimators by default; --checkpoint none drops it.

    Example: inhand slip DATA --out OUT --labels labels.csv
    """
    import json

    from common.atomic import atomic_write_text, staged_dir
    from eval.slip import SlipError, read_labels, score_dataset, tracker_builder

    if tracker not in ("graph", "ekf"):
        raise typer.BadParameter(f"{tracker!r}: expected graph or ekf", param_hint="--tracker")
    ckpt = default_checkpoint(checkpoint)
    from eval.commands.ros import check_calibration

    check_calibration(calibration)
    truth = read_labels(labels) if labels is not None else None
    config = {"data": str(data), "checkpoint": None if ckpt is None else str(ckpt), "tracker": tracker,
              "labels": None if labels is None else str(labels),
              "calibration": None if calibration is None else str(calibration.resolve())}
    with _dataset(data, mapping=mapping, camera_prefix=camera_prefix, tactile_prefix=tactile_prefix,
                  rate_hz=rate_hz, sensor=sensor) as ds:
        if not len(ds.names):
            raise SlipError(f"{data}: no grasps to score")
        make = tracker_builder(checkpoint=ckpt, backend=tracker, calibration=calibration)
        report = score_dataset(ds, ds.names, make, labels=truth, config=config)
    with staged_dir(out, markers=("slip.json", "slip.csv"), inputs=(data,)) as tmp:
        atomic_write_text(tmp / "slip.json", json.dumps(report.to_dict(), indent=1))
        atomic_write_text(tmp / "slip.csv", report.csv())
    flagged = sum(g["flag"] for g in report.grasps.values())
    summary = "" if not report.auc else ", AUC " + ", ".join(
        f"{k} {'n/a' if v is None else f'{v:.2f}'}" for k, v in report.auc.items())
    typer.echo(f"{out}: {len(report.grasps)} grasp(s) scored, {flagged} flagged{summary}")
