"""DGML training data from the sequence store, and the training run that reads it.

:func:`load_split` turns one split of a dataset into a :class:`dgml.data.FrameCache` (uint8
frames at the preset's input size, through :func:`dgml.data.prepare_frames`, the same resize as
every inference path); :func:`train` is ``inhand train``: resolve the run
(:func:`dgml.train.resolve_run`), the validation split, load both splits and
:func:`dgml.train.fit`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dgml.data import FrameCache, evenly_spaced, prepare_frames
from dgml.errors import DGMLError
from dgml.presets import Preset, get_preset
from eval.store import Dataset


def default_val_split(root: Path | str) -> str:
    """``eval_known`` where the dataset's manifest has that split (the simulator's presets),
    else ``eval``: validation picks the best epoch, so it stays off the unknown objects."""
    return "eval_known" if Dataset.open(root).manifest.get("splits", {}).get("eval_known") \
        else "eval"


def load_split(root: Path | str, split: str, preset: Preset, *,
               max_sequences: int | None = None) -> FrameCache:
    """Read ``split`` of the dataset at ``root`` into a :class:`FrameCache` at the preset's size.

    ``max_sequences`` keeps that many, evenly spaced over the split (deterministic)."""
    ds = Dataset.open(root)
    names = ds.split(split)
    if not names:
        raise DGMLError(f"{root}: split {split!r} is empty")
    names = evenly_spaced(names, max_sequences)
    cams, tacs, gts = [], [], []
    for name in names:
        w = ds.window(name, 0, ds.length(name), ("camera", "tactile", "ground_truth"))
        missing = {"camera", "tactile", "ground_truth"} - set(w)
        if missing:
            raise DGMLError(f"{root}/{name}: sequence lacks {sorted(missing)} "
                            "(DGML needs camera, tactile and ground truth)")
        cams.append(prepare_frames(w["camera"], preset.camera_hw, f"{root}/{name}/camera"))
        tacs.append(prepare_frames(w["tactile"], preset.tactile_hw, f"{root}/{name}/tactile"))
        gts.append(np.asarray(w["ground_truth"], dtype=np.float64))
    return FrameCache(tuple(names), tuple(cams), tuple(tacs), tuple(gts))


def train(cfg: Any, *, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the training run ``cfg`` (:class:`dgml.train.TrainConfig`) on its
    dataset ``cfg.data``; returns the metrics written to ``metrics.json``."""
    from dgml.train import fit, resolve_run

    cfg, ckpt = resolve_run(cfg, resume=resume)
    if cfg.val_split == "auto":
        cfg = cfg.model_copy(update={"val_split": default_val_split(cfg.data)})
    preset = get_preset(cfg.preset)
    train_cache = load_split(cfg.data, cfg.train_split, preset)
    val_cache = load_split(cfg.data, cfg.val_split, preset, max_sequences=cfg.val_max_sequences)
    return fit(cfg, train_cache=train_cache, val_cache=val_cache, ckpt=ckpt, progress=progress)
