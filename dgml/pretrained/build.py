"""Recipes of the shipped DGML checkpoints and the packing of one checkpoint.

The pipeline that reads data (simulate, train, calibrate, pack) is
:mod:`eval.pipelines.pretrained`; this module holds what it runs on checkpoints alone.

``python -m eval.pipelines.pretrained pack --runs runs --out dgml/pretrained [--data DIR]``: for every
recipe name with a run directory ``RUNS/NAME``, take ``calibrated.pt`` (else ``best.pt``, else
``last.pt``); when it has no gate covariance model, calibrate it first on ``--data`` (default:
the dataset the run trained on; ``--no-calibrate`` skips this) with
:func:`eval.pipelines.calibrate.calibrate` on ``eval_known`` into a temp folder (the run is not touched);
then write a packed copy: floating tensors of >= 256 elements in float16, the optimiser and RNG
states dropped (a packed file cannot resume training), everything else (model config,
normalisation, history, training config, gate covariance, calibration report) kept. The packed
file is re-loaded with ``weights_only=True`` and its outputs compared with the source's over a
few streamed steps (``max_abs_output_error`` in ``MANIFEST.json``); a file over ``--max-mb``
(default 5) is an error.

``python -m eval.pipelines.pretrained make --work DIR`` is the whole pipeline: simulate the paper data
(``inhand simulate --preset paper --seed 0 --workers 2``) unless ``--data`` is given, train every
recipe with the settings of the shipped runs (:data:`RECIPES`, first stage ``runs/m-NAME``,
time-bounded like the shipped runs), then for the shipped four and ``dgml-md`` the fine-tuning stage
(:data:`FINETUNE`, :data:`FINETUNES`: ``runs/ft-NAME`` from the runs it starts from, 30 epochs;
``--exact`` drops its time bound and trains the extensions' shipped epochs from
``MANIFEST.json``), calibrate, pack (``ft-NAME``, else ``m-NAME``).
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import torch

from dgml.checkpoint import (atomic_write_bytes, load_checkpoint, model_from_checkpoint,
                             resolve_checkpoint)
from dgml.errors import DGMLError
from dgml.pretrained import VARIANTS

#: Settings of the training runs of 2026-12-13 (read from their runs/*/config.json). The shipped
#: set is ``motion`` (run directories ``runs/m-NAME``, preset ``quarter-motion``, 46 min each, six
#: runs in parallel on the shared 2-core CPU); ``faithful`` is the paper-faithful ``quarter`` set
#: (``runs/faithful-NAME``, stopped after 10 epochs without beating the zero-motion predictor).
#: Command: ``inhand train --data DATA --preset P --epochs 500 --max-minutes M --threads 1
#: --no-progress --variant V --out runs/PREFIX-NAME [--modality-dropout 0.2 | --mode paper
#: --windows-per-epoch 16]``.
COMMON: dict[str, Any] = dict(preset="quarter-motion", mode="windowed", window=20, seq_len=150,
                              epochs=500, windows_per_epoch=256, batch_size=8, lr=1e-3, seed=0,
                              threads=1, max_minutes=46.0, modality_dropout=0.0, gate_norm=False,
                              train_split="train", val_split="eval", val_max_sequences=16,
                              lr_schedule="constant", lr_min=1e-5, init_from=(),
                              corrupt_augment=0.0, corrupt_holdout="uniform_noise",
                              gate_supervision=0.0)
RECIPES: dict[str, dict[str, Any]] = {
    "dgml": dict(variant="dgml"),
    "image": dict(variant="image"),
    "tactile": dict(variant="tactile"),
    "nogate": dict(variant="nogate"),
    "dgml-md": dict(variant="dgml", modality_dropout=0.2),
    "dgml-paper": dict(variant="dgml", mode="paper", windows_per_epoch=16),
    # the gate that reacts (issue 15): corruption augmentation (dgml.augment, uniform noise held
    # out for testing) and the gate's teaching signal; fine-tuning stage only (FINETUNES)
    "dgml-ca": dict(variant="dgml", corrupt_augment=0.5, corrupt_holdout="uniform_noise",
                    gate_supervision=0.5),
}
#: recipe set -> (run directory prefix, overrides of COMMON)
SETS: dict[str, tuple[str, dict[str, Any]]] = {
    "motion": ("m-", {}),
    "faithful": ("faithful-", dict(preset="quarter", max_minutes=72.0)),
}
#: Second stage, the shipped four and dgml-md (session of 2026-12-13, 23:17-): each fine-tuned
#: from the runs FINETUNES names (image, tactile, w/o gate: their own first-stage
#: ``runs/m-NAME/last.pt``) with a cosine learning rate 5e-4 -> 1e-5 over 30 epochs, best epoch
#: picked on 32 eval_known grasps (no unknown object seen), into ``runs/ft-NAME``. FINETUNES lists each one's init sources (run directory, file), in order
#: (see :func:`dgml.train._initialise`; later sources win).
FINETUNE: dict[str, Any] = dict(lr=5e-4, lr_schedule="cosine", lr_min=1e-5, epochs=30,
                                max_minutes=40.0, val_split="eval_known", val_max_sequences=32)
FINETUNE_PREFIX = "ft-"
FINETUNES: dict[str, tuple[tuple[str, str], ...]] = {
    "image": (("m-image", "last.pt"),),
    "tactile": (("m-tactile", "last.pt"),),
    "nogate": (("m-nogate", "last.pt"),),
    # DGML starts from the two unimodal encoders: tactile CNN from the first-stage tactile run,
    # image CNN, LSTM (tactile columns zero) and output layer from the fine-tuned image run
    "dgml": (("m-tactile", "last.pt"), ("ft-image", "best.pt")),
    # the modality-dropout extension: the shipped DGML fine-tuned with --modality-dropout 0.2
    "dgml-md": (("ft-dgml", "best.pt"),),
    # corruption augmentation + gate supervision, from the shipped DGML (the shipped run was
    # started from its packed copy dgml/pretrained/dgml.pt; 40 epochs, 40 min bound)
    "dgml-ca": (("ft-dgml", "best.pt"),),
}
#: per-recipe changes of FINETUNE
FINETUNE_EXTRA: dict[str, dict[str, Any]] = {"dgml-ca": dict(epochs=40)}
#: recipes whose gate covariance is fitted on clean plus corrupted copies of the calibration
#: grasps (eval.experiments.gate_check.corrupted_copies), so a failing modality's error is seen
CALIBRATE_CORRUPTED = ("dgml-ca",)
HALF_MIN_NUMEL = 256


def recipe(name: str, recipe_set: str = "motion") -> dict[str, Any]:
    """Full training options of recipe ``name`` (``TrainConfig`` fields except data/out)."""
    if name not in RECIPES:
        raise DGMLError(f"recipe {name!r}: expected one of {sorted(RECIPES)}")
    if recipe_set not in SETS:
        raise DGMLError(f"recipe set {recipe_set!r}: expected one of {sorted(SETS)}")
    return {**COMMON, **SETS[recipe_set][1], **RECIPES[name]}


def finetune_recipe(name: str, runs: Path) -> dict[str, Any]:
    """Options of the second stage of ``name``: its first-stage options with FINETUNE on top
    and ``init_from`` the FINETUNES sources under ``runs``."""
    if name not in FINETUNES:
        raise DGMLError(f"recipe {name!r}: no fine-tuning stage (have {sorted(FINETUNES)})")
    return {**recipe(name), **FINETUNE, **FINETUNE_EXTRA.get(name, {}),
            "init_from": tuple(str(runs / d / f) for d, f in FINETUNES[name])}


def run_dir(runs: Path, name: str, prefix: str) -> Path:
    """The first ``runs/PREFIXNAME`` that exists for the comma-separated prefixes, else
    ``runs/NAME``."""
    for p in (x for x in prefix.split(",") if x):
        if (runs / f"{p}{name}").is_dir():
            return runs / f"{p}{name}"
    return runs / name


def _half(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.half() if v.is_floating_point() and v.numel() >= HALF_MIN_NUMEL else v
            for k, v in sd.items()}


def _output_error(a: torch.nn.Module, b: torch.nn.Module, steps: int = 5) -> float:
    """Max abs difference of the streamed outputs (pose mm/rad, alpha) of two models."""
    g = torch.Generator().manual_seed(0)
    p = a.config.preset
    sa, sb, worst = a.initial_state(1), b.initial_state(1), 0.0
    prev = (None, None)
    for _ in range(steps):
        cam = torch.randint(0, 256, (1, *p.camera_hw), generator=g, dtype=torch.uint8)
        tac = torch.randint(0, 256, (1, *p.tactile_hw), generator=g, dtype=torch.uint8)
        c, t = (cam if a.uses_camera else None), (tac if a.uses_tactile else None)
        pc, pt = (x if y is not None else None for x, y in zip(prev, (c, t)))
        with torch.no_grad():
            ya, aa, _, sa = a.step(c, t, sa, pc, pt)
            yb, ab, _, sb = b.step(c, t, sb, pc, pt)
        prev = (cam, tac)
        worst = max(worst, float((ya - yb).abs().max()), float((aa - ab).abs().max()))
    return worst


def pack_checkpoint(src: Path | str, dest: Path | str, *, max_mb: float = 5.0) -> dict[str, Any]:
    """Write the packed (half-precision, inference-only) copy of ``src`` to ``dest``."""
    ckpt = load_checkpoint(src)
    packed = {k: v for k, v in ckpt.items() if k not in ("optimizer", "rng", "format", "version")}
    packed["state_dict"] = _half(ckpt["state_dict"])
    packed["packed"] = {"source": str(src), "dtype": "float16", "min_numel": HALF_MIN_NUMEL}
    buf = io.BytesIO()
    from dgml.checkpoint import FORMAT, VERSION, plain

    torch.save(plain({"format": FORMAT, "version": VERSION, **packed}), buf)
    size_mb = len(buf.getvalue()) / 2**20
    if size_mb > max_mb:
        raise DGMLError(f"{dest}: packed checkpoint is {size_mb:.2f} MB, over --max-mb {max_mb}")
    atomic_write_bytes(dest, buf.getvalue())
    err = _output_error(model_from_checkpoint(ckpt, where=str(src)),
                        model_from_checkpoint(load_checkpoint(dest), where=str(dest)))
    hist = ckpt.get("history") or []
    best = min(hist, key=lambda h: h["val_loss"]) if hist else {}
    return {"file": str(dest), "source": str(src), "size_mb": round(size_mb, 3),
            "max_abs_output_error": err, **_training_record(ckpt),
            "best_epoch": best.get("epoch"), "best_val_acc_trans_mm": best.get("val_acc_trans_mm"),
            "best_val_acc_rot_deg": best.get("val_acc_rot_deg"),
            "calibrated": "gate_covariance" in ckpt, "config": ckpt.get("config"),
            "init": [_init_entry(Path(p)) for p in (ckpt.get("config") or {}).get("init_from", ())]}


def _training_record(ckpt: dict[str, Any]) -> dict[str, Any]:
    """Epochs and seconds of training (validation excluded) behind a checkpoint."""
    hist = ckpt.get("history") or []
    return {"epochs": int(ckpt.get("epoch", len(hist))),
            "train_seconds": float(sum(h.get("seconds", 0.0) for h in hist))}


def _init_entry(src: Path) -> dict[str, Any]:
    """What a fine-tuned model started from: the source checkpoint's epochs and training time
    (None where that file is no longer there)."""
    if not src.is_file():
        return {"source": str(src), "epochs": None, "train_seconds": None}
    return {"source": str(src), **_training_record(load_checkpoint(src))}


def _train_data(ckpt: dict[str, Any]) -> Path | None:
    d = (ckpt.get("config") or {}).get("data")
    return Path(d) if d and (Path(d) / "manifest.json").is_file() else None


def _source(run: Path) -> Path | None:
    """The run directory's checkpoint (:func:`dgml.checkpoint.resolve_checkpoint`), or None."""
    try:
        return resolve_checkpoint(run)
    except DGMLError:
        return None


def _dest(out: Path, name: str) -> Path:
    return out / f"{name}.pt" if name in VARIANTS else out / "extensions" / f"{name}.pt"


def _shipped_epochs(out: Path) -> dict[str, int]:
    f = out / "MANIFEST.json"
    if not f.is_file():
        raise DGMLError(f"{f}: --exact needs the shipped MANIFEST.json (epochs per model)")
    return {k: int(v["epochs"]) for k, v in json.loads(f.read_text())["models"].items()}
