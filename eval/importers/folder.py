"""Import "numbered frames in folders" recordings into the sequence store.

Layout: one folder per grasp anywhere below the given root (a tree of objects and grasps is
walked; hidden folders and symbolic links are not followed), each holding image files
``<stream prefix><frame number>.<png|jpg|jpeg|bmp|tif|tiff>``; the frame number is shared by
the streams (e.g. ``external_img..._00003285.jpg`` and ``gelsight_img..._00003285.jpg``), or a
stream as one video file ``<stream name>.<avi|mp4|...>`` (:mod:`eval.importers.video`; frame
``k`` is number ``k``). A stream is chosen by the start of its name (``camera_prefix``,
``tactile_prefix``); a stream named exactly the prefix wins over longer ones (``camera_0``
picks ``camera_0.avi`` beside ``camera_0_frame0000.png``). Frames are sorted by number; stamps
are ``(number - first) / rate_hz``, where ``rate_hz`` None (the default) means the videos'
frame rate from their container (all videos of a grasp must agree) and 30 Hz for images.
Camera frames become grey, tactile frames keep one or three channels.

Either stream may be absent (give only its prefix): a tactile-only recording such as the
GelSight Mini videos of two fingers imports one finger as ``tactile`` and no camera; the
sequence then has ``camera`` None and no ``camera`` sensor section, and the camera estimators
report ``no camera`` in the health pass and are left out of tracking (they contribute nothing).

Names: a grasp folder's path relative to the root, its parts joined by ``__`` and made safe
(``obj/grasp 1`` -> ``obj__grasp_1``; the root itself keeps its own name); where two paths
would give the same name, each gets the first 8 hex digits of the sha1 of its relative path,
so names never clash.

Sizes: ``camera_size`` / ``tactile_size`` are boxes (H, W). With ``fit`` (the default) the
frame is resized to the largest size of the *source's* aspect ratio inside the box (a 480x640
gel image in a 240x320 box becomes 240x320; in a 160x120 box 90x120), never squashed and never
enlarged; ``fit=False`` resizes to the box exactly. Defaults: 240x320 for both streams, half a
VGA frame: at the paper's 80x120 the real box of ``gelsight_camera_slip`` left the camera
estimator 1-5 corners (below its minimum, "lost" on every step) and the gel image was squashed
3x / 5.3x per axis; 240x320 keeps 2x2 source pixels per pixel and the gel's markers several
pixels wide. The DGML estimator resizes to its own preset's input size itself.

The sensor geometry (``meta["sensor"]``) comes from a YAML file of the working schema or,
without one, from ``mm_per_px`` values per *original* pixel, centred on the image, with the
scale per axis (``mm_per_px_xy``; equal up to rounding when fitted).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Mapping

import numpy as np

from eval.errors import EvalError

if TYPE_CHECKING:
    from eval.importers.video import VideoSource

_FRAME = re.compile(r"^(?P<prefix>.*?)(?P<num>\d+)\.(?P<ext>png|jpe?g|bmp|tiff?)$", re.IGNORECASE)


class FolderImportError(EvalError):
    """A folder, file or option of the folder importer is malformed (the message names it)."""


@dataclass(frozen=True)
class FolderOptions:
    """What the importer needs besides the folders (sizes are (H, W) after resizing)."""

    camera_prefix: str | None = None
    tactile_prefix: str | None = None
    rate_hz: float | None = None
    camera_size: tuple[int, int] = (240, 320)
    tactile_size: tuple[int, int] = (240, 320)
    fit: bool = True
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


#: frame rate of numbered images when ``rate_hz`` is not given
IMAGE_RATE_HZ = 30.0


def find_stream(folder: Path, prefix: str) -> "dict[int, Path] | VideoSource":
    """The one stream in ``folder`` whose name starts with ``prefix``: numbered images (frame
    number -> file) or a video; a stream named exactly ``prefix`` wins over longer names."""
    from eval.importers.video import is_video, probe

    images: dict[str, dict[int, Path]] = {}
    videos: dict[str, Path] = {}
    for path in sorted(Path(folder).iterdir()):
        m = _FRAME.match(path.name)
        if m and m["prefix"].startswith(prefix):
            images.setdefault(m["prefix"], {})[int(m["num"])] = path
        elif is_video(path.name) and path.stem.startswith(prefix) and path.is_file():
            videos[path.stem] = path
    names = sorted(set(images) | set(videos))
    if prefix in videos:
        return probe(videos[prefix])
    if prefix in images:
        return images[prefix]
    if not names:
        raise FolderImportError(f"{folder}: no image files named '{prefix}<number>.<png|jpg|...>' "
                                f"and no video named '{prefix}*.<avi|mp4|...>'")
    if len(names) > 1:
        raise FolderImportError(f"{folder}: prefix {prefix!r} is ambiguous, it matches streams "
                                f"{names}; give a longer prefix")
    return probe(videos[names[0]]) if names[0] in videos else images[names[0]]


def grasp_folders(root: Path, prefixes: list[str]) -> list[Path]:
    """Every folder at or below ``root`` that holds frames of the first stream, sorted by
    relative path (hidden folders and symbolic links are skipped: nothing outside is read)."""
    import os

    root = Path(root)
    if not root.is_dir():
        raise FolderImportError(f"{root}: not a directory")

    from eval.importers.video import is_video

    def holds(folder: Path, files: list[str]) -> bool:
        return any((_FRAME.match(f) or is_video(f)) and f.startswith(prefixes[0]) for f in files)

    found = []
    for here, dirs, files in os.walk(root, followlinks=False):
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and not os.path.islink(os.path.join(here, d)))
        if holds(Path(here), files):
            found.append(Path(here))
    if not found:
        raise FolderImportError(f"{root}: neither it nor a folder below holds image or video files "
                                f"starting with {prefixes[0]!r}")
    return sorted(found, key=lambda p: p.relative_to(root).parts)


def grasp_names(root: Path, folders: list[Path]) -> list[str]:
    """Unique safe sequence names from the folders' paths relative to ``root`` (see module)."""
    import hashlib
    from collections import Counter

    from eval.paths import sanitise

    rels = [f.relative_to(root).parts or (Path(root).resolve().name,) for f in folders]
    names = [sanitise("__".join(parts)) for parts in rels]
    counts = Counter(names)
    names = [f"{n[:119]}-{hashlib.sha1('/'.join(parts).encode()).hexdigest()[:8]}" if counts[n] > 1 else n
             for n, parts in zip(names, rels)]
    if len(set(names)) != len(names):  # two relative paths with the same sha1 prefix
        raise FolderImportError(f"{root}: grasp folders give clashing names {names}")
    return names


def fitted_size(src_hw: tuple[int, int], box_hw: tuple[int, int], *, fit: bool = True) -> tuple[int, int]:
    """(H, W) of a ``src_hw`` frame resized into ``box_hw``: the largest size of the source's
    aspect ratio inside the box with ``fit`` (never larger than the source), the box itself without."""
    if not fit:
        return int(box_hw[0]), int(box_hw[1])
    # never enlarged: upsampling adds memory, not detail
    scale = min(1.0, box_hw[0] / src_hw[0], box_hw[1] / src_hw[1])
    return max(1, int(round(src_hw[0] * scale))), max(1, int(round(src_hw[1] * scale)))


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


def centred_affine_xy(size_hw: tuple[int, int], sx: float, sy: float) -> list[list[float]]:
    """:func:`centred_affine` with a scale per axis (mm per pixel along u and v)."""
    h, w = size_hw
    return [[sx, 0.0, -sx * (w - 1) / 2], [0.0, sy, -sy * (h - 1) / 2]]


def sensor_meta(options: FolderOptions, camera_hw: tuple[int, int] | None,
                tactile_hw: tuple[int, int] | None) -> dict[str, Any]:
    """``meta["sensor"]``: the given YAML dict, else geometry from ``mm_per_px`` per original
    pixel scaled per axis to the resized images (``*_hw``: original (H, W))."""
    if options.sensor is not None:
        return {k: dict(v) for k, v in options.sensor.items()}
    sensor: dict[str, Any] = {}
    if camera_hw is not None:
        h, w = fitted_size(camera_hw, options.camera_size, fit=options.fit)
        sx, sy = (options.camera_mm_per_px * camera_hw[1] / w, options.camera_mm_per_px * camera_hw[0] / h)
        sensor["camera"] = {"height": h, "width": w, "fx": float(w), "fy": float(w) * sx / sy,
                            "cx": (w - 1) / 2, "cy": (h - 1) / 2, "plane_distance_mm": float(w * sx),
                            "hand_from_image": centred_affine_xy((h, w), sx, sy), "finger_rects": [],
                            "mm_per_px_xy": [sx, sy]}
    if tactile_hw is not None:
        h, w = fitted_size(tactile_hw, options.tactile_size, fit=options.fit)
        sx, sy = (options.tactile_mm_per_px * tactile_hw[1] / w, options.tactile_mm_per_px * tactile_hw[0] / h)
        sensor["tactile"] = {"height": h, "width": w, "channels": options.tactile_channels,
                             "mm_per_px": sx, "mm_per_px_xy": [sx, sy],
                             "hand_from_image": centred_affine_xy((h, w), sx, sy), "markers": True}
    return sensor


def _out_size(options: FolderOptions, key: str, src_hw: tuple[int, int],
              box_hw: tuple[int, int]) -> tuple[int, int]:
    """The size a stream is resized to: a sensor YAML's ``height`` x ``width`` (its calibration
    is at that resolution), else the source fitted into the box."""
    sec = (options.sensor or {}).get(key, {})
    if "height" in sec and "width" in sec:
        return int(sec["height"]), int(sec["width"])
    return fitted_size(src_hw, box_hw, fit=options.fit)


def _stream(images: Iterator[np.ndarray], count: int, size_hw: tuple[int, int], channels: int,
            where: str) -> np.ndarray:
    """(T, H, W[, 3]) frames from ``count`` (H, W[, 3]) uint8 ``images``, each resized as it is
    read (memory: the output, not the sources); ``where`` names the source in errors."""
    from common.preprocess import resize, to_gray

    from eval.bounds import check

    check("max_frame_bytes", float(size_hw[0]) * size_hw[1] * 3, field="resized frame")
    check("max_stream_bytes", float(size_hw[0]) * size_hw[1] * (3 if channels == 3 else 1) * count,
          field=f"{where}: {count} frames at {size_hw[0]}x{size_hw[1]}")
    out = []
    for img in images:
        img = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=-1)
        img = resize(img[None], size_hw)[0]
        out.append(to_gray(img) if channels == 1 else img)
    return np.stack(out)


def _images(files: list[Path]) -> Iterator[np.ndarray]:
    """The images of ``files``, each of the first one's shape (else an error naming the file)."""
    first = None
    for path in files:
        img = read_image(path)
        first = img.shape if first is None else first
        if img.shape != first:
            raise FolderImportError(f"{path}: frame of shape {img.shape}, the stream's first frame "
                                    f"({files[0].name}) has {first}")
        yield img


def _numbers(source: "dict[int, Path] | VideoSource") -> set[int]:
    return set(source) if isinstance(source, dict) else set(range(source.frames))


def _read(source: "dict[int, Path] | VideoSource", numbers: list[int], size: tuple[int, int],
          options: FolderOptions, key: str, channels: int) -> tuple[np.ndarray, tuple[int, int]]:
    """One stream's frames ``numbers`` resized (see :func:`_out_size`) and its original (H, W)."""
    from eval.importers.video import frames

    if isinstance(source, dict):
        files = [source[n] for n in numbers]
        orig = read_image(files[0]).shape[:2]
        images, where = _images(files), str(files[0].parent)
    else:
        keep = set(numbers)
        orig = (source.height, source.width)
        images = (img for k, img in enumerate(frames(source)) if k in keep)
        where = str(source.path)
    return _stream(images, len(numbers), _out_size(options, key, orig, size), channels, where), orig


def load_grasp(folder: Path, options: FolderOptions, *, name: str | None = None):
    """One grasp folder -> ``Sequence`` of the frames all its streams share."""
    from eval.importers.video import grasp_rate
    from eval.sequence import Sequence

    prefixes = {k: p for k, p in (("camera", options.camera_prefix),
                                   ("tactile", options.tactile_prefix)) if p}
    if not prefixes:
        raise FolderImportError("give at least one of camera_prefix / tactile_prefix")
    streams = {k: find_stream(folder, p) for k, p in prefixes.items()}
    have = {k: _numbers(s) for k, s in streams.items()}
    numbers = sorted(set.intersection(*have.values()))
    for key, s in have.items():
        missing = sorted(set().union(*have.values()) - s)
        if missing:
            raise FolderImportError(f"{folder}: stream {key} ({prefixes[key]!r}) lacks frame(s) "
                                    f"{missing[:5]}")
    if len(numbers) < 2:
        raise FolderImportError(f"{folder}: needs at least 2 frames, found {len(numbers)}")
    rate = grasp_rate(folder, streams.values(), options.rate_hz, default=IMAGE_RATE_HZ)
    arrays: dict[str, np.ndarray] = {}
    orig: dict[str, tuple[int, int]] = {}
    for key, size, ch in (("camera", options.camera_size, 1),
                          ("tactile", options.tactile_size, options.tactile_channels)):
        if key in streams:
            arrays[key], orig[key] = _read(streams[key], numbers, size, options, key, ch)
    videos = {k: s.path.name for k, s in streams.items() if not isinstance(s, dict)}
    meta = {"object": options.object, "known": False, "motion": "unknown", "source": "folder",
            "generator": {"folder": str(folder), "prefixes": prefixes, "first_frame": numbers[0],
                          **({"videos": videos} if videos else {})},
            "rate_hz": rate, "sensor": sensor_meta(options, orig.get("camera"), orig.get("tactile"))}
    stamps = (np.asarray(numbers, np.float64) - numbers[0]) / rate
    return Sequence(name=name or Path(folder).name, stamps=stamps, meta=meta, **arrays)


def import_folders(root: Path, out: Path, options: FolderOptions, *, overwrite: bool = False,
                   progress: bool = True) -> list[str]:
    """Import every grasp folder under ``root`` into the dataset at ``out``; their names."""
    from tqdm import tqdm

    if options.tactile_channels not in (1, 3):
        raise FolderImportError(f"tactile_channels: expected 1 or 3, got {options.tactile_channels}")
    if options.rate_hz is not None and not options.rate_hz > 0:
        raise FolderImportError(f"rate_hz: must be positive, got {options.rate_hz}")
    for field in ("camera_mm_per_px", "tactile_mm_per_px"):  # a scale of 0 divided by zero
        if not 0 < getattr(options, field) < float("inf"):
            raise FolderImportError(f"{field}: must be a positive number, got {getattr(options, field)}")
    from eval.bounds import check

    if options.rate_hz is not None:
        check("max_rate_hz", options.rate_hz, field="rate_hz")
    for field, size in (("camera_size", options.camera_size), ("tactile_size", options.tactile_size)):
        if min(size) < 1:
            raise FolderImportError(f"{field}: expected positive HxW, got {size}")
        check("max_image_side", max(size), field=field)
    first = options.camera_prefix or options.tactile_prefix
    if not first:
        raise FolderImportError("give at least one of camera_prefix / tactile_prefix")
    folders = grasp_folders(root, [first])
    names = grasp_names(Path(root), folders)
    seqs = [load_grasp(f, options, name=n)
            for f, n in tqdm(list(zip(folders, names)), desc="import", disable=not progress)]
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
