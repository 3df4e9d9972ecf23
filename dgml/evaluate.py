"""Validation of a DGML model on a cached split: Huber loss and the paper's L1 metrics.

Sequences are streamed in chunks of ``window`` steps (state carried in ``paper`` mode, reset in
``windowed`` mode), so memory stays bounded at full input size. Metrics (Sec. IV-C):
``acc_trans = mean(|dx - dx'| + |dy - dy'|)`` mm and ``acc_rot = mean |dtheta - dtheta'|`` deg,
over all steps of all sequences; in ``windowed`` mode the targets are the changes since each
window's first step.
"""

from __future__ import annotations

import numpy as np
import torch

from dgml.chain import chain_window, overlapping_windows
from dgml.data import FrameCache, targets
from dgml.model import DGMLNet
from fusion import se2


def huber_loss(out: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
               scale: torch.Tensor) -> torch.Tensor:
    """Eq. 5: Huber loss of normalised outputs, averaged over channels, steps and sequences
    (masked steps excluded). out, target (B, T, 3); mask (B, T); scale (3,)."""
    per = torch.nn.functional.huber_loss(out / scale, target / scale, reduction="none")
    return (per.mean(-1) * mask).sum() / mask.sum().clamp_min(1.0)


def _as_input(frames: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(frames).to(device)[None]


@torch.no_grad()
def predict_sequence(model: DGMLNet, camera: np.ndarray, tactile: np.ndarray,
                     device: torch.device | str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Stream one sequence (T, H, W) u8 -> outputs (T, 3) and alpha (T,), chunk by window."""
    model.eval()
    device = torch.device(device)
    w, state, outs, alphas = model.config.window, None, [], []
    for c0 in range(0, camera.shape[0], w):
        cam = _as_input(camera[c0:c0 + w], device) if model.uses_camera else None
        tac = _as_input(tactile[c0:c0 + w], device) if model.uses_tactile else None
        state = state if model.config.mode == "paper" else None
        out, alpha, _, state = model(cam, tac, state)
        outs.append(out[0].cpu().numpy())
        alphas.append(alpha[0].cpu().numpy())
    return np.concatenate(outs).astype(np.float64), np.concatenate(alphas)


def _slice(x: torch.Tensor | None, s: int, e: int) -> torch.Tensor | None:
    """(T, H, W) -> (1, e - s, H, W); None stays None."""
    return None if x is None else x[s:e][None]


@torch.no_grad()
def predict_changes(model: DGMLNet, *, camera: np.ndarray | None, tactile: np.ndarray | None,
                    length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose change since step 0 (T, 3) mm/mm/rad, alpha (T,) and beta (T,) of one sequence of
    ``length`` steps; ``camera`` / ``tactile`` (T, H, W) uint8 at the preset's sizes (None for a
    modality the model does not read). ``paper`` mode carries the state through chunks of
    ``window`` steps (bounded memory); ``windowed`` mode chains windows that overlap by one
    step (:mod:`dgml.chain`). The angle is wrapped to (-pi, pi]."""
    model.eval()
    cam = None if camera is None else torch.from_numpy(np.ascontiguousarray(camera))
    tac = None if tactile is None else torch.from_numpy(np.ascontiguousarray(tactile))
    w = model.config.window
    if model.config.mode == "paper":
        state, outs, alphas, betas = None, [], [], []
        for s in range(0, length, w):
            out, a, b, state = model(_slice(cam, s, s + w), _slice(tac, s, s + w), state)
            outs.append(out[0].double().numpy())
            alphas.append(a[0].double().numpy())
            betas.append(b[0].double().numpy())
        changes = np.concatenate(outs)
        alpha, beta = np.concatenate(alphas), np.concatenate(betas)
    else:
        changes, alpha, beta = np.zeros((length, 3)), np.zeros(length), np.zeros(length)
        for s, e in overlapping_windows(length, w):
            out, a, b, _ = model(_slice(cam, s, e), _slice(tac, s, e))
            chain_window(changes, s, out[0].double().numpy())
            alpha[s:e], beta[s:e] = a[0].double().numpy(), b[0].double().numpy()
    changes = changes.copy()
    changes[:, 2] = se2.wrap_angle(changes[:, 2])
    return changes, alpha, beta


def expected_outputs(gt: np.ndarray, *, mode: str, window: int) -> np.ndarray:
    """The targets :func:`predict_sequence` should produce for ground truth (T, 3)."""
    if mode == "paper":
        return targets(gt, 0, len(gt))
    return np.concatenate([targets(gt, s, window) for s in range(0, len(gt), window)])


def _huber(x: np.ndarray) -> np.ndarray:
    """Huber (delta 1) of normalised errors (T, 3), averaged over channels -> (T,)."""
    a = np.abs(x)
    return np.where(a < 1, 0.5 * a * a, a - 0.5).mean(-1)


def evaluate(model: DGMLNet, cache: FrameCache, device: torch.device | str = "cpu", *,
             progress: bool = False) -> dict[str, float]:
    """Loss (normalised Huber), acc_trans mm, acc_rot deg, mean alpha/beta over ``cache``."""
    from tqdm import tqdm

    scale = model.target_scale.detach().cpu().double().numpy()
    losses, trans, rot, alphas, zero = [], [], [], [], []
    seqs = tqdm(list(zip(cache.camera, cache.tactile, cache.ground_truth)), desc="validation",
                disable=not progress, leave=False)
    for cam, tac, gt in seqs:
        out, alpha = predict_sequence(model, cam, tac, device)
        tgt = expected_outputs(gt, mode=model.config.mode, window=model.config.window)
        err = out - tgt
        losses.append(_huber(err / scale))
        trans.append(np.abs(err[:, 0]) + np.abs(err[:, 1]))
        rot.append(np.degrees(np.abs(err[:, 2])))
        alphas.append(alpha)
        zero.append(np.c_[_huber(tgt / scale), np.abs(tgt[:, :2]).sum(-1), np.abs(tgt[:, 2])])
    alpha, zero = float(np.concatenate(alphas).mean()), np.concatenate(zero)
    beta = {"image": 0.0, "tactile": 1.0, "nogate": 1.0}.get(model.config.variant, 1.0 - alpha)
    return {"loss": float(np.concatenate(losses).mean()),
            "acc_trans_mm": float(np.concatenate(trans).mean()),
            "acc_rot_deg": float(np.concatenate(rot).mean()),
            "alpha": alpha, "beta": beta,
            # the "no motion" predictor (all zeros) on the same steps: a model must beat it
            "zero_loss": float(zero[:, 0].mean()), "zero_acc_trans_mm": float(zero[:, 1].mean()),
            "zero_acc_rot_deg": float(np.degrees(zero[:, 2].mean()))}
