"""Import "numbered frames in folders" recordings into the sequence store.

Layout: one folder per grasp (or a parent folder of such folders), each holding image files
``<stream prefix><frame number>.<png|jpg|jpeg|bmp|tif|tiff>``; the frame number is shared by
the streams (e.g. ``external_img..._00003285.jpg`` and ``gelsight_img..._00003285.jpg``). A
stream is chosen by the start of its prefix (``camera_prefix``, ``tactile_prefix``). Frames are
sorted by number; stamps are ``(number - first) / rate_hz``. Camera frames become grey and are
resized to the camera size, tactile frames to the tactile size (one or three channels). The
sensor geometry (``meta["sensor"]``) comes from a YAML file of the working schema or, without
one, from ``mm_per_px`` values per *original* pixel, centred on the image.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from eval.errors import EvalError

_FRAME = re.compile(r"^(?P<prefix>.*?)(?P<num>\d+)\.(?P<ext>png|jpe?g|bmp|tiff?)$", re.IGNORECASE)


class FolderImportError(EvalError):
    """A folder, file or option of the folder importer is malformed (the message names it)."""


@dataclass(frozen=True)
class FolderOptions:
    """What the importer needs besides the folders (sizes are (H, W) after resizing)."""

    camera_prefix: str | None = None
    tactile_prefix: str | None = None
    rate_hz: float = 30.0
    camera_size: tuple[int, int] = (80, 120)
    tactile_size: tuple[int, int] = (160, 120)
    tactile_channels: int = 1
    camera_mm_per_px: float = 0.25
    tactile_mm_per_px: float = 0.0295
    object: str = "unknown"
    sensor: Mapping[str, Any] | None = None


def scan(folder: Path, prefix: str) -> dict[int, Path]:
    """Frame number -> file of the one stream in ``folder`` whose prefix starts with ``prefix``."""
    found: dict[str, dict[int, Path]] = {}
    for path in sorted(Path(folder).iterdir()):
        m = _FRAME.match(path.name)
        if m and m["prefix"].startswith(prefix):
            found.setdefault(m["prefix"], {})[int(m["num"])] = path
    if not found:
        raise FolderImportError(f"{folder}: no image files named '{prefix}<number>.<png|jpg|...>'")
    if len(found) > 1:
        raise FolderImportError(f"{folder}: prefix {prefix!r} is ambiguous, it matches streams "
                                f"{sorted(found)}; give a longer prefix")
    return next(iter(found.values()))


def grasp_folders(root: Path, prefixes: list[str]) -> list[Path]:
    """``root`` itself when it holds frames of the first stream, else its sub-folders that do."""
    root = Path(root)
    if not root.is_dir():
        raise FolderImportError(f"{root}: not a directory")

    def holds(folder: Path) -> bool:
        return any(_FRAME.match(p.name) and p.name.startswith(prefixes[0]) for p in folder.iterdir())

    if holds(root):
        return [root]
    subs = [d for d in sorted(root.iterdir()) if d.is_dir() and holds(d)]
    if not subs:
        raise FolderImportError(f"{root}: neither it nor a sub-folder holds files starting with "
                                f"{prefixes[0]!r}")
    return subs


def read_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB (or (H, W) for grey files) of an image file."""
    import cv2

    from eval.bounds import check_image_file

    check_image_file(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FolderImportError(f"{path}: not a readable image")
    if img.dtype != np.uint8:
        img = (img / max(float(img.max()), 1.0) * 255).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return img


def centred_affine(size_hw: tuple[int, int], mm_per_px: float) -> list[list[float]]:
    """``hand (x, y) = s * (u - cx, v - cy)``: image axes along hand axes, origin at the centre."""
    h, w = size_hw
    return [[mm_per_px, 0.0, -mm_per_px * (w - 1) / 2], [0.0, mm_per_px, -mm_per_px * (h - 1) / 2]]


def sensor_meta(options: FolderOptions, camera_hw: tuple[int, int] | None,
                tactile_hw: tuple[int, int] | None) -> dict[str, Any]:
    """``meta["sensor"]``: the given YAML dict, else geometry from ``mm_per_px`` per original
    pixel scaled to the resized images (``*_hw``: original (H, W))."""
    if options.sensor is not None:
        return {k: dict(v) for k, v in options.sensor.items()}
    sensor: dict[str, Any] = {}
    if camera_hw is not None:
        h, w = options.camera_size
        s = options.camera_mm_per_px * camera_hw[1] / w
        sensor["camera"] = {"height": h, "width": w, "fx": float(w), "fy": float(w),
                            "cx": (w - 1) / 2, "cy": (h - 1) / 2, "plane_distance_mm": float(w * s),
                            "hand_from_image": centred_affine((h, w), s), "finger_rects": []}
    if tactile_hw is not None:
        h, w = options.tactile_size
        s = options.tactile_mm_per_px * tactile_hw[1] / w
        sensor["tactile"] = {"height": h, "width": w, "channels": options.tactile_channels,
                             "mm_per_px": s, "hand_from_image": centred_affine((h, w), s),
                             "markers": True}
    return sensor


def _stream(files: list[Path], size_hw: tuple[int, int], channels: int) -> np.ndarray:
    from estimators.preprocess import resize, to_gray

    frames = np.stack([read_image(p) for p in files])
    if frames.ndim == 3:
        frames = np.repeat(frames[..., None], 3, axis=-1)
    frames = resize(frames, size_hw)
    return to_gray(frames) if channels == 1 else frames


def load_grasp(folder: Path, options: FolderOptions):
    """One grasp folder -> (``Sequence``, original sizes); frames all streams share."""
    from eval.sequence import Sequence

    prefixes = {k: p for k, p in (("camera", options.camera_prefix),
                                   ("tactile", options.tactile_prefix)) if p}
    if not prefixes:
        raise FolderImportError("give at least one of camera_prefix / tactile_prefix")
    streams = {k: scan(folder, p) for k, p in prefixes.items()}
    numbers = sorted(set.intersection(*(set(s) for s in streams.values())))
    for key, s in streams.items():
        missing = sorted(set().union(*(set(o) for o in streams.values())) - set(s))
        if missing:
            raise FolderImportError(f"{folder}: stream {key} ({prefixes[key]!r}) lacks frame(s) "
                                    f"{missing[:5]}")
    if len(numbers) < 2:
        raise FolderImportError(f"{folder}: needs at least 2 frames, found {len(numbers)}")
    arrays: dict[str, np.ndarray] = {}
    orig: dict[str, tuple[int, int]] = {}
    for key, size, ch in (("camera", options.camera_size, 1),
                          ("tactile", options.tactile_size, options.tactile_channels)):
        if key in streams:
            files = [streams[key][n] for n in numbers]
            orig[key] = read_image(files[0]).shape[:2]
            arrays[key] = _stream(files, size, ch)
    stamps = (np.asarray(numbers, np.float64) - numbers[0]) / options.rate_hz
    meta = {"object": options.object, "known": False, "motion": "unknown", "source": "folder",
            "generator": {"folder": str(folder), "prefixes": prefixes, "first_frame": numbers[0]},
            "rate_hz": options.rate_hz,
            "sensor": sensor_meta(options, orig.get("camera"), orig.get("tactile"))}
    return Sequence(name=Path(folder).name, stamps=stamps, meta=meta, **arrays)


def import_folders(root: Path, out: Path, options: FolderOptions, *, overwrite: bool = False,
                   progress: bool = True) -> list[str]:
    """Import every grasp folder under ``root`` into the dataset at ``out``; their names."""
    from tqdm import tqdm

    from eval.store import Dataset

    if options.tactile_channels not in (1, 3):
        raise FolderImportError(f"tactile_channels: expected 1 or 3, got {options.tactile_channels}")
    if not options.rate_hz > 0:
        raise FolderImportError(f"rate_hz: must be positive, got {options.rate_hz}")
    from eval.bounds import check

    check("max_rate_hz", options.rate_hz, field="rate_hz")
    for field, size in (("camera_size", options.camera_size), ("tactile_size", options.tactile_size)):
        if min(size) < 1:
            raise FolderImportError(f"{field}: expected positive HxW, got {size}")
        check("max_image_side", max(size), field=field)
    first = options.camera_prefix or options.tactile_prefix
    if not first:
        raise FolderImportError("give at least one of camera_prefix / tactile_prefix")
    folders = grasp_folders(root, [first])
    seqs = [load_grasp(f, options) for f in tqdm(folders, desc="import", disable=not progress)]
    write_staged(out, seqs, attrs={"source": "folder", "root": str(root)}, overwrite=overwrite)
    return [s.name for s in seqs]


def write_staged(out: Path, seqs: list, *, attrs: dict[str, Any], overwrite: bool) -> None:
    """Write ``seqs`` as a dataset at ``out`` built in a temporary sibling and swapped in whole
    (with ``overwrite``, on top of a linked copy of the existing dataset): a kill or a full
    disk leaves the previous dataset as it was."""
    from common.atomic import clean_stale, staged_dir
    from eval.store import MANIFEST, Dataset, link_dataset

    out = Path(out)
    clean_stale(out)
    exists = (out / MANIFEST).is_file()
    if exists and not overwrite:
        raise FolderImportError(f"{out}: a dataset already exists here (give --overwrite to add to it)")
    with staged_dir(out, markers=(MANIFEST,),
                    keep=(lambda tmp: link_dataset(out, tmp)) if exists else None) as tmp:
        ds = Dataset.create(tmp, attrs=attrs, exist_ok=True)
        for seq in seqs:  # everything read before the first write: a bad folder leaves nothing
            ds.add(seq)


def load_sensor_yaml(path: Path) -> dict[str, Any]:
    """A YAML file with ``camera`` and/or ``tactile`` sections of the sensor schema."""
    from eval.bounds import load_yaml

    data = load_yaml(path, what="sensor YAML")
    if not isinstance(data, dict) or not set(data) <= {"camera", "tactile"} or not data:
        raise FolderImportError(f"{path}: expected a mapping with 'camera' and/or 'tactile' "
                                f"sections, got {type(data).__name__}")
    for key, sec in data.items():
        if not isinstance(sec, dict) or "hand_from_image" not in sec:
            raise FolderImportError(f"{path}: field {key}.hand_from_image missing (2x3 affine)")
    return data
