"""Training loop of DGML (Sec. IV-B): Huber loss (Eq. 5), Adam, windows of the training split.

``fit(config, train_cache=..., val_cache=...)`` is the whole run on in-memory splits
(:class:`dgml.data.FrameCache`; :func:`eval.pipelines.train_data.train` reads them from a
dataset and calls :func:`resolve_run` and :func:`fit`): fit normalisation, build the
model, train epoch by epoch (time-bounded as well as epoch-bounded), validate on the held-out
split after every epoch, write ``curves.csv/png``, ``metrics.json``, ``config.json`` and an
atomic checkpoint ``last.pt`` (plus ``best.pt``, lowest validation loss) into the run directory.
``resume=True`` continues from ``last.pt`` with weights, optimiser and every RNG restored.
"""

from __future__ import annotations

import json
import random
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from dgml.checkpoint import (atomic_write_bytes, load_checkpoint, restore_rng_state, rng_state,
                             save_checkpoint)
from dgml import distributed
from dgml.curves import write_curves
from dgml.data import FrameCache, fit_input_norm, fit_target_scale, sample_batch
from dgml.errors import DGMLError
from dgml.evaluate import evaluate, huber_loss
from dgml.model import DGMLNet, ModelConfig, build_model
from dgml.presets import get_preset


class TrainConfig(BaseModel):
    """Resolved training configuration (saved as ``config.json`` and in every checkpoint)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    data: str
    out: str
    preset: str = "half"
    variant: Literal["image", "tactile", "nogate", "dgml"] = "dgml"
    mode: Literal["paper", "windowed"] = "windowed"
    window: int = Field(20, ge=1, description="state reset (windowed) / TBPTT length (paper)")
    seq_len: int = Field(150, ge=1, description="paper mode: steps per training sequence")
    epochs: int = Field(10, ge=1)
    windows_per_epoch: int = Field(256, ge=1, description="training samples per epoch")
    batch_size: int = Field(8, ge=1)
    lr: float = Field(1e-3, gt=0)
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int = Field(2, ge=1)
    max_minutes: float | None = Field(None, gt=0)
    modality_dropout: float = Field(0.0, ge=0, le=1)
    # corruption augmentation (dgml.augment, an extension): P per window, held-out families,
    # and the weight of the gate's teaching signal (BCE of alpha against 0 / 1, 0 = none)
    corrupt_augment: float = Field(0.0, ge=0, le=1)
    corrupt_holdout: str = "uniform_noise"
    gate_supervision: float = Field(0.0, ge=0)
    gate_norm: bool = False
    bf16: bool = Field(False, description="CPU/CUDA bfloat16 autocast of the forward pass")
    channels_last: bool = Field(False, description="channels_last memory format for the CNNs")
    train_split: str = "train"
    # "auto": eval_known where the manifest has it (best.pt must not be picked on the unknown
    # objects it is scored on), else eval; the resolved name is what config.json records
    val_split: str = "auto"
    val_max_sequences: int | None = Field(16, ge=1)
    lr_schedule: Literal["constant", "cosine"] = "constant"
    lr_min: float = Field(1e-5, ge=0, description="cosine: learning rate of the last epoch")
    init_from: tuple[str, ...] = Field((), description="checkpoints whose matching tensors "
                                       "(same name and shape) initialise the model")


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DGMLError("device: 'cuda' requested but torch sees no CUDA device")
    return torch.device(name)


def _seed_everything(seed: int) -> np.random.Generator:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def _new_model(cfg: TrainConfig, train: FrameCache) -> DGMLNet:
    mc = ModelConfig(get_preset(cfg.preset), variant=cfg.variant, mode=cfg.mode,
                     window=cfg.window, gate_norm=cfg.gate_norm)
    model = build_model(mc)
    mean, std = fit_input_norm(train)
    model.set_normalisation(input_mean=mean, input_std=std,
                            target_scale=fit_target_scale(train, mode=cfg.mode, window=cfg.window))
    return model


def _initialise(model: DGMLNet, sources: tuple[str, ...]) -> dict[str, list[str]]:
    """Copy every tensor of each source checkpoint whose name and shape match the model's
    (later sources win): warm starts and unimodal encoders for a fused model. A single-modality
    source's LSTM input weights go into that modality's columns of a fused model, the other
    modality's columns set to zero, so the fused model starts from the source's function (up to
    the gate's scaling). Normalisation buffers stay as fitted on this run's training split."""
    own, loaded = model.state_dict(), {}
    for src in sources:
        ckpt = load_checkpoint(src)
        sd = dict(ckpt["state_dict"])
        sd.update(_lstm_columns(model, own, ckpt["model"].get("variant"), sd))
        keys = [k for k, v in sd.items() if k in own and own[k].shape == v.shape
                and not k.startswith(("input_", "target_"))]
        if not keys:
            raise DGMLError(f"{src}: init-from checkpoint shares no tensor (name and shape) "
                            "with this model; use the same preset")
        model.load_state_dict({k: sd[k] for k in keys}, strict=False)
        loaded[src] = keys
    return loaded


def _lstm_columns(model: DGMLNet, own_sd: dict, variant: str | None, sd: dict
                  ) -> dict[str, torch.Tensor]:
    """``lstm.weight_ih_l0`` of a single-modality source laid into a fused model's columns
    (``own_sd``: the model's state dict)."""
    key, fused = "lstm.weight_ih_l0", model.uses_camera and model.uses_tactile
    if variant not in ("image", "tactile") or not fused or key not in sd:
        return {}
    own, src = own_sd[key], sd[key]
    n_img = own.shape[1] - src.shape[1] if variant == "tactile" else src.shape[1]
    if own.shape[0] != src.shape[0] or not 0 < n_img < own.shape[1]:
        return {}
    w = torch.zeros_like(own)
    cols = slice(0, n_img) if variant == "image" else slice(n_img, own.shape[1])
    w[:, cols] = src
    return {key: w}


def learning_rate(cfg: TrainConfig, epoch: int) -> float:
    """Learning rate of 0-based ``epoch``: constant, or cosine from ``lr`` to ``lr_min`` over
    ``epochs`` (a function of the epoch index only, so a resumed run follows the same curve)."""
    if cfg.lr_schedule == "constant" or cfg.epochs <= 1:
        return cfg.lr
    return float(cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min)
                 * (1 + np.cos(np.pi * epoch / (cfg.epochs - 1))))


def _to(x: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(x).to(device)


def train_step(model: DGMLNet, opt: torch.optim.Optimizer, batch, cfg: TrainConfig,
               device: torch.device, net: torch.nn.Module | None = None
               ) -> tuple[float, float, float]:
    """One batch: TBPTT chunks of ``window`` steps (one chunk in windowed mode), an Adam step
    per chunk, state detached between chunks. Returns mean loss, alpha, beta over the batch.
    ``net``: the module to call (a DDP wrapper of ``model``), default ``model``."""
    net = model if net is None else net
    cam, tac = _to(batch.camera, device), _to(batch.tactile, device)
    tgt, mask = _to(batch.target, device), _to(batch.mask, device)
    state, losses, alphas, betas, length = None, [], [], [], tgt.shape[1]
    for c0 in range(0, length, cfg.window):
        sl = slice(c0, c0 + cfg.window)
        if mask[:, sl].sum() == 0:
            break
        with torch.autocast(device.type, torch.bfloat16, enabled=cfg.bf16):
            out, alpha, beta, state = net(cam[:, sl] if model.uses_camera else None,
                                          tac[:, sl] if model.uses_tactile else None, state)
        loss = huber_loss(out.float(), tgt[:, sl], mask[:, sl], model.target_scale)
        if cfg.gate_supervision > 0 and batch.gate_weight is not None:
            loss = loss + cfg.gate_supervision * _gate_loss(alpha, batch, sl, mask, device)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        state = (state[0].detach().float(), state[1].detach().float())
        m = mask[:, sl]
        losses.append(loss.item())
        alphas.append(float((alpha.detach() * m).sum() / m.sum()))
        betas.append(float((beta.detach() * m).sum() / m.sum()))
    return float(np.mean(losses)), float(np.mean(alphas)), float(np.mean(betas))


def _gate_loss(alpha: torch.Tensor, batch, sl: slice, mask: torch.Tensor,
               device: torch.device) -> torch.Tensor:
    """Mean BCE of alpha (B, L) against the augmentation's gate targets over weighted steps."""
    w = _to(batch.gate_weight, device)[:, sl] * mask[:, sl]
    bce = torch.nn.functional.binary_cross_entropy(
        alpha.float().clamp(1e-6, 1 - 1e-6), _to(batch.gate_target, device)[:, sl],
        reduction="none")
    return (bce * w).sum() / w.sum().clamp_min(1.0)


def _run_epoch(model: DGMLNet, opt: torch.optim.Optimizer, cache: FrameCache,
               rng: np.random.Generator, cfg: TrainConfig, device: torch.device, epoch: int,
               deadline: float | None, progress: bool,
               dist: distributed.Dist = distributed.Dist(), net: torch.nn.Module | None = None
               ) -> dict[str, Any]:
    """Train one epoch (``windows_per_epoch`` samples per rank); stops early past
    ``deadline``. Under DDP every rank draws the same global batch and trains on its slice."""
    from tqdm import tqdm

    model.train()
    n_batches = -(-cfg.windows_per_epoch // cfg.batch_size)
    length = cfg.window if cfg.mode == "windowed" else cfg.seq_len
    sums, frames, t0, timed_out = np.zeros(3), 0, time.monotonic(), False
    bar = tqdm(range(n_batches), desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress,
               leave=False)
    done = 0
    from dgml.augment import CorruptionAugment

    corruption = CorruptionAugment.from_options(cfg.corrupt_augment, cfg.corrupt_holdout)
    for _ in bar:
        batch = sample_batch(cache, rng, batch=cfg.batch_size * dist.world, length=length,
                             mode=cfg.mode, modality_dropout=cfg.modality_dropout,
                             corruption=corruption)
        frames += int(batch.mask.sum())  # all ranks' frames
        sums += train_step(model, opt, distributed.shard(batch, dist), cfg, device, net)
        done += 1
        bar.set_postfix(loss=f"{sums[0] / done:.4f}", alpha=f"{sums[1] / done:.3f}",
                        beta=f"{sums[2] / done:.3f}")
        if distributed.any_rank(deadline is not None and time.monotonic() > deadline, dist,
                                device):
            timed_out = True
            break
    bar.close()
    seconds = time.monotonic() - t0
    return {"train_loss": sums[0] / done, "train_alpha": sums[1] / done,
            "train_beta": sums[2] / done, "frames": frames, "seconds": seconds,
            "frames_per_s": frames / max(seconds, 1e-9), "batches": done, "timed_out": timed_out}


def _resumed(cfg: TrainConfig, run: Path) -> tuple[TrainConfig, dict[str, Any]]:
    """The stored config (with this call's epochs/max_minutes/device/threads) and checkpoint."""
    from pydantic import ValidationError

    path = run / "last.pt"
    ckpt = load_checkpoint(path)
    for key, kind in (("config", dict), ("history", list), ("optimizer", dict), ("rng", dict)):
        if not isinstance(ckpt.get(key), kind):
            raise DGMLError(f"{path}: field {key!r} must be a {kind.__name__} to resume from")
    if not all(isinstance(h, dict) and {"epoch", "val_loss", "timed_out"} <= set(h)
               for h in ckpt["history"]):
        raise DGMLError(f"{path}: field 'history' must hold one record per epoch")
    stored = dict(ckpt["config"])
    stored.update(epochs=cfg.epochs, max_minutes=cfg.max_minutes, device=cfg.device,
                  threads=cfg.threads, data=cfg.data, out=cfg.out)
    try:
        return TrainConfig(**stored), ckpt
    except ValidationError as exc:
        err = exc.errors()[0]
        raise DGMLError(f"{path}: field 'config.{'.'.join(map(str, err['loc']))}': "
                        f"{err['msg']}") from None


def _restore(model: DGMLNet, opt: torch.optim.Optimizer, rng: np.random.Generator,
             ckpt: dict[str, Any], where: Path) -> list[dict[str, Any]]:
    """Weights, optimiser and every RNG of a resumed run; its epoch history. A checkpoint
    whose parts do not fit this model (another preset, damaged state) is one DGMLError."""
    parts = (("state_dict", lambda: model.load_state_dict(ckpt["state_dict"])),
             ("optimizer", lambda: opt.load_state_dict(ckpt["optimizer"])),
             ("rng", lambda: restore_rng_state(ckpt["rng"], rng)))
    for field, load in parts:
        try:
            load()
        except (RuntimeError, ValueError, TypeError, KeyError, IndexError, AttributeError) as exc:
            msg = " ".join(str(exc).split())[:200]
            raise DGMLError(f"{where}: field {field!r} does not fit this run, cannot resume "
                            f"({type(exc).__name__}: {msg})") from None
    return list(ckpt["history"])


def _write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1) + "\n").encode())


def resolve_run(cfg: TrainConfig, *, resume: bool = False
                ) -> tuple[TrainConfig, dict[str, Any] | None]:
    """The configuration to train with and the checkpoint to resume from (None: a fresh run).
    ``resume`` continues ``RUN/last.pt`` with its stored configuration; a fresh run refuses a
    run directory that already holds a checkpoint."""
    run = Path(cfg.out)
    if resume:
        if not (run / "last.pt").is_file():
            raise DGMLError(f"{run / 'last.pt'}: nothing to resume (no checkpoint)")
        return _resumed(cfg, run)
    if (run / "last.pt").exists():
        raise DGMLError(f"{run}: already holds a checkpoint; pass --resume or another --out")
    from dgml.augment import CorruptionAugment

    CorruptionAugment.from_options(cfg.corrupt_augment, cfg.corrupt_holdout)  # bad option: now
    return cfg, None


def fit(cfg: TrainConfig, *, train_cache: FrameCache, val_cache: FrameCache,
        ckpt: dict[str, Any] | None = None, progress: bool = True) -> dict[str, Any]:
    """Train (or, with ``ckpt`` from :func:`resolve_run`, resume) a run on the in-memory
    splits; returns the metrics written to ``metrics.json``. ``cfg.val_split`` must be
    resolved (not ``"auto"``): it is recorded as the split ``val_cache`` holds."""
    if cfg.val_split == "auto":
        raise DGMLError("val_split 'auto': resolve it to the split val_cache holds")
    run, resume = Path(cfg.out), ckpt is not None
    torch.set_num_threads(cfg.threads)
    dist, device = distributed.init(_device(cfg.device))
    rng = _seed_everything(cfg.seed)
    model = _new_model(cfg, train_cache)
    if cfg.init_from and not resume:
        _initialise(model, cfg.init_from)
    model = model.to(device)
    if cfg.channels_last:  # a memory format only: the state_dict (checkpoint) is unchanged
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    history: list[dict[str, Any]] = []
    if resume:
        history = _restore(model, opt, rng, ckpt, run / "last.pt")
    net = distributed.wrap(model, dist, device)
    if dist.main:
        run.mkdir(parents=True, exist_ok=True)
        _remove_stale(run)
        _write_json(run / "config.json", {"train": cfg.model_dump(),
                                          "model": model.config.to_dict(), "world_size": dist.world})
    deadline = None if cfg.max_minutes is None else time.monotonic() + 60 * cfg.max_minutes
    metrics: dict[str, Any] = {}
    for epoch in range(len(history), cfg.epochs):
        for group in opt.param_groups:
            group["lr"] = learning_rate(cfg, epoch)
        stats = _run_epoch(model, opt, train_cache, rng, cfg, device, epoch, deadline,
                           progress and dist.main, dist, net)
        distributed.sync_buffers(model, dist)
        if dist.active:
            stats.update(world_size=dist.world, rank_weight_spread=distributed.weight_spread(
                model, dist))
        val = evaluate(model, val_cache, device, progress=progress and dist.main)
        history.append({"epoch": epoch + 1, "lr": opt.param_groups[0]["lr"], **stats,
                        **{f"val_{k}": v for k, v in val.items()}})
        if dist.main:
            metrics = _finish_epoch(run, model, opt, rng, cfg, history, train_cache, val_cache)
        distributed.barrier(dist)  # no rank runs ahead of the checkpoint
        if stats["timed_out"]:
            break
    distributed.finish(dist)
    if not dist.main:
        return {"rank": dist.rank, "epochs_completed": len(history)}
    if not metrics:  # resumed with no epoch left: last.pt may be newer than metrics.json
        metrics = _summarise(run, model, history, train_cache, val_cache)
    return metrics


#: what :func:`fit` writes into a run directory (each through ``atomic_write_bytes``)
RUN_FILES = ("config.json", "last.pt", "best.pt", "curves.csv", "curves.png", "metrics.json")


def _remove_stale(run: Path) -> None:
    """Remove the temporaries (``.tmp-<file>-*``) of a run killed while writing one of
    :data:`RUN_FILES`; the files themselves are whole (written by rename)."""
    for tmp in (t for name in RUN_FILES for t in run.glob(f".tmp-{name}*")):
        if tmp.is_file() and not tmp.is_symlink():
            tmp.unlink(missing_ok=True)


def _finish_epoch(run: Path, model: DGMLNet, opt: torch.optim.Optimizer,
                  rng: np.random.Generator, cfg: TrainConfig, history: list[dict[str, Any]],
                  train_cache: FrameCache, val_cache: FrameCache) -> dict[str, Any]:
    """Checkpoints, curves and metrics.json after an epoch, in an order that a SIGKILL between
    any two writes cannot break: ``best.pt`` before ``last.pt`` (a resume from ``last.pt``
    never skips the epoch that set ``best.pt``), ``last.pt`` (what ``--resume`` continues
    from) before the summary, ``metrics.json`` last (it never claims an epoch ``last.pt``
    lacks; a resume with no epoch left rewrites the summary)."""
    payload = {"model": model.config.to_dict(),
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
               "normalisation": {"input_mean": model.input_mean.tolist(),
                                 "input_std": model.input_std.tolist(),
                                 "target_scale": model.target_scale.tolist()},
               "optimizer": opt.state_dict(), "epoch": len(history), "rng": rng_state(rng),
               "config": cfg.model_dump(), "history": history}
    if min(history, key=lambda h: h["val_loss"]) is history[-1]:
        save_checkpoint(run / "best.pt", payload)
    save_checkpoint(run / "last.pt", payload)
    return _summarise(run, model, history, train_cache, val_cache)


def _summarise(run: Path, model: DGMLNet, history: list[dict[str, Any]],
               train_cache: FrameCache, val_cache: FrameCache) -> dict[str, Any]:
    """Write ``curves.csv/png`` and then ``metrics.json`` from the epoch history."""
    best = min(history, key=lambda h: h["val_loss"])
    write_curves(run, history)
    last = history[-1]
    metrics = {"epochs_completed": len(history), "best_epoch": best["epoch"],
               "final": {k: v for k, v in last.items() if k.startswith("val_")},
               "best": {k: v for k, v in best.items() if k.startswith("val_")},
               "train_frames": sum(h["frames"] for h in history),
               "train_seconds": sum(h["seconds"] for h in history),
               "train_frames_per_s": sum(h["frames"] for h in history)
               / max(sum(h["seconds"] for h in history), 1e-9),
               "stopped": "time" if last["timed_out"] else "epochs",
               "train_sequences": len(train_cache.names), "val_sequences": len(val_cache.names),
               "parameters": sum(p.numel() for p in model.parameters())}
    if "world_size" in last:
        metrics.update(world_size=last["world_size"],
                       rank_weight_spread=last["rank_weight_spread"])
    _write_json(run / "metrics.json", metrics)
    return metrics
