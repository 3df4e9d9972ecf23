"""Importer commands: ``import-folder``."""

from __future__ import annotations

from pathlib import Path

import typer

from eval.commands import options as opt


def _size(text: str, option: str) -> tuple[int, int]:
    from eval.importers.folder import FolderImportError

    try:
        h, w = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise FolderImportError(f"{option}: expected HxW such as 80x120, got {text!r}") from None
    return h, w


def import_folder(
    source: Path = typer.Argument(..., help="A grasp folder of numbered frames or videos, or a tree "
                                  "with such folders below."),
    out: Path = typer.Argument(..., help="Dataset directory to create (manifest.json + sequences/)."),
    camera_prefix: str = typer.Option(None, help="Start of the camera files' names, e.g. external_img "
                                      "(leave out for a recording without a camera)."),
    tactile_prefix: str = typer.Option(None, help="Start of the tactile files' names, e.g. gelsight_img, "
                                       "or a video's name, e.g. camera_0 for camera_0.avi."),
    rate_hz: float = opt.rate_hz_option(None, "Recording rate: stamp = (frame number - first) / rate "
                                        "(default: a video's own frame rate, else 30 Hz)."),
    camera_size: str = typer.Option("240x320", help="Camera HxW box: frames are fitted inside it "
                                    "(source aspect kept; default: half VGA, see eval/importers/folder.py)."),
    tactile_size: str = typer.Option("240x320", help="Tactile HxW box, fitted like --camera-size."),
    fit: bool = typer.Option(True, "--fit/--exact", help="Keep the source aspect inside the box "
                             "(default) or resize to the box exactly."),
    tactile_channels: int = typer.Option(1, help="1 (grey) or 3 (RGB) tactile channels."),
    camera_mm_per_px: float = typer.Option(0.25, help="Without --sensor: mm per original camera pixel."),
    tactile_mm_per_px: float = typer.Option(0.0295, help="Without --sensor: mm per original tactile pixel."),
    sensor: Path = typer.Option(None, help="YAML with camera/tactile sections of meta['sensor']."),
    object_name: str = typer.Option("unknown", "--object", help="Object name for meta['object']."),
    overwrite: bool = typer.Option(False, help="Add to / replace sequences of an existing dataset."),
    health: bool = typer.Option(True, help="After the import, run each classical estimator once "
                                "per grasp and report its healthy share of steps."),
) -> None:
    """Import numbered image frames or videos (one folder per grasp) into a dataset.

    Example: inhand import-folder recordings DATA/real --camera-prefix external_img --tactile-prefix gelsight_img

    Tactile videos only (GelSight Mini, docs/importing.md): inhand import-folder gelsight_mini_slip DATA/mini --tactile-prefix camera_0 --tactile-mm-per-px 0.058
    """
    from eval.importers.folder import FolderOptions, import_folders, load_sensor_yaml

    options = FolderOptions(
        camera_prefix=camera_prefix, tactile_prefix=tactile_prefix, rate_hz=rate_hz,
        camera_size=_size(camera_size, "--camera-size"),
        tactile_size=_size(tactile_size, "--tactile-size"), tactile_channels=tactile_channels, fit=fit,
        camera_mm_per_px=camera_mm_per_px, tactile_mm_per_px=tactile_mm_per_px,
        object=object_name, sensor=load_sensor_yaml(sensor) if sensor else None)
    names = import_folders(source, out, options, overwrite=overwrite)
    typer.echo(f"{out}: imported {len(names)} sequence(s): {', '.join(names)}")
    if health:
        from eval.importers.health import grasp_health
        from eval.store import Dataset

        ds = Dataset.open(out)
        for name in names:
            for line in grasp_health(ds.load(name)).lines():
                typer.echo(f"inhand: {line}", err=line.startswith("warning"))
