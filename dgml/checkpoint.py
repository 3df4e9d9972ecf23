"""Checkpoints: atomic save, ``weights_only=True`` load, one clear error for bad files.

A checkpoint is a plain dict of tensors and plain containers (so ``torch.load(...,
weights_only=True)`` reads it without unpickling code):

``format`` ("inhand-dgml-checkpoint"), ``version``, ``model`` (``ModelConfig.to_dict()``:
preset, variant, mode, window, gate_norm), ``state_dict`` (weights, BN statistics and the
normalisation buffers), ``normalisation`` (the same values as plain floats, for readers without
torch), ``optimizer``, ``epoch`` (epochs completed), ``rng`` (torch, numpy global, python, and
the sampler's numpy Generator state), ``config`` (resolved training config), ``history``.

:func:`resolve_checkpoint` is the one place that turns "a .pt file or a training run
directory" into a file; every command (``track``, ``eval``, ``demo``, ``calibrate``,
``export-onnx``, the pretrained build) uses it, so one run directory means one file everywhere.
"""

from __future__ import annotations

import io
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.atomic import atomic_write_bytes  # noqa: F401  (re-exported)
from dgml.errors import DGMLError
from dgml.model import DGMLNet, build_model

FORMAT = "inhand-dgml-checkpoint"
VERSION = 1
#: a run directory's checkpoints, most preferred first: the calibrated copy (``inhand
#: calibrate``), the best validation epoch, the last epoch (``dgml.train``)
RUN_CHECKPOINTS = ("calibrated.pt", "best.pt", "last.pt")


def resolve_checkpoint(path: Path | str, *, calibrated: bool = True) -> Path:
    """The checkpoint file that ``path`` names: a file is itself; a run directory gives its
    first of :data:`RUN_CHECKPOINTS` that exists (``calibrated=False`` skips
    ``calibrated.pt``: the trained weights, as calibration reads them). Anything else raises
    one :class:`DGMLError` naming the folder and the files looked for."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise DGMLError(f"{path}: no such checkpoint file or run directory")
    names = RUN_CHECKPOINTS if calibrated else RUN_CHECKPOINTS[1:]
    for name in names:
        if (path / name).is_file():
            return path / name
    raise DGMLError(f"{path}: no checkpoint (expected a .pt file or a run directory holding "
                    f"one of {', '.join(names)})")


def plain(obj: Any) -> Any:
    """``obj`` with numpy scalars/arrays turned into Python numbers / tensors, recursively,
    so that ``weights_only=True`` loading accepts it."""
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(plain(v) for v in obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj.copy())
    return obj


def save_checkpoint(path: Path | str, payload: dict[str, Any]) -> None:
    """Write ``payload`` (plus format and version) to ``path`` via a temp file + os.replace."""
    buf = io.BytesIO()
    torch.save(plain({"format": FORMAT, "version": VERSION, **payload}), buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path | str, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint; a missing, corrupt or foreign file raises one :class:`DGMLError`."""
    path = Path(path)
    if not path.is_file():
        raise DGMLError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many kinds (pickle, zip, EOF, RuntimeError)
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DGMLError(f"{path}: not a readable DGML checkpoint ({msg})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise DGMLError(f"{path}: not a DGML checkpoint (field 'format' must be {FORMAT!r})")
    if ckpt.get("version") != VERSION:
        raise DGMLError(f"{path}: checkpoint version {ckpt.get('version')!r}, "
                        f"this code reads version {VERSION}")
    for key in ("model", "state_dict"):
        if key not in ckpt:
            raise DGMLError(f"{path}: checkpoint lacks field {key!r}")
    validate_checkpoint(ckpt, where=str(path))
    return ckpt


def validate_checkpoint(ckpt: dict[str, Any], *, where: str) -> None:
    """Refuse a checkpoint whose model description is malformed or larger than the bound
    ``max_model_params`` (``common.bounds``; a preset with ``hidden: 200000`` asks for 640 GB),
    or whose weights are not all finite tensors (NaN weights once passed ONNX parity as 0.0)."""
    from common.bounds import exceeded
    from dgml.model import ModelConfig

    if not isinstance(ckpt["model"], dict) or not isinstance(ckpt["state_dict"], dict):
        raise DGMLError(f"{where}: fields 'model' and 'state_dict' must be mappings")
    _finite_tensors(ckpt["state_dict"], where)
    if ckpt["model"].get("preset") is None:  # weights only (e.g. --init-from): nothing to build
        return
    try:
        cfg = ModelConfig.from_dict(ckpt["model"])
        p = cfg.preset
        dims = [*p.camera_hw, *p.tactile_hw, *p.channels, *p.pools, p.convs_per_block, p.hidden]
        if not all(isinstance(d, int) and d >= 1 for d in dims):
            raise DGMLError(f"preset dimensions must be positive integers, got {dims}")
        n_in = p.features("camera") + p.features("tactile")
    except DGMLError as exc:
        raise DGMLError(f"{where}: field 'model': {exc}") from None
    except (TypeError, ValueError, AttributeError, KeyError) as exc:
        raise DGMLError(f"{where}: field 'model' is malformed ({exc!r})") from None
    convs = 2 * 9 * max(p.channels) ** 2 * p.convs_per_block * len(p.channels)
    params = convs + 4 * p.hidden * (n_in + p.hidden + 2) + 3 * p.hidden + n_in
    msg = exceeded("max_model_params", float(params), field=f"{where}: preset {p.name!r}")
    if msg:
        raise DGMLError(msg)


def _finite_tensors(state: dict[str, Any], where: str) -> None:
    for key, val in state.items():
        if not torch.is_tensor(val):
            raise DGMLError(f"{where}: state_dict[{key!r}] is {type(val).__name__}, expected a tensor")
        if val.is_floating_point() and not bool(torch.isfinite(val).all()):
            raise DGMLError(f"{where}: state_dict[{key!r}] holds NaN or inf weights")


def model_from_checkpoint(ckpt: dict[str, Any], *, where: str = "checkpoint") -> DGMLNet:
    """The model of a loaded checkpoint dict, in eval mode, float32 (half-precision weights of
    packed checkpoints, ``dgml.pretrained``, are widened here)."""
    model = build_model(ckpt["model"])
    state = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v
             for k, v in ckpt["state_dict"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise DGMLError(f"{where}: weights do not fit the stored model config ({exc})") from None
    return model.eval()


def load_model(path: Path | str, map_location: str | torch.device = "cpu") -> DGMLNet:
    """Rebuild the model stored in a checkpoint, in eval mode."""
    return model_from_checkpoint(load_checkpoint(path, map_location), where=str(path))


def rng_state(sampler: np.random.Generator) -> dict[str, Any]:
    """Every RNG the training loop uses, as tensors and plain containers."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "numpy": [name, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached],
            "python": random.getstate(),
            "sampler": sampler.bit_generator.state}


def restore_rng_state(state: dict[str, Any], sampler: np.random.Generator) -> None:
    """Inverse of :func:`rng_state` (restores into the globals and into ``sampler``)."""
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    sampler.bit_generator.state = state["sampler"]
