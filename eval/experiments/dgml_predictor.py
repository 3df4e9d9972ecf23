"""DGML checkpoints as predictors: per-step pose change since step 0 and gate values.

``paper`` mode models output the change since the grasp start directly (state carried through
the grasp). ``windowed`` models output the change since each window's first step; to get the
change since step 0 without losing the step between two windows, windows **overlap by one
step** (starts 0, w-1, 2(w-1), ...) and are chained: ``p[s + k] = p[s] * out_s[k]``.

:meth:`DGMLPredictor.prepare` converts a sequence to the network's input (gray, resized to the
preset's sizes, as :func:`dgml.data.load_split` does for training) and the harness applies
corruptions **after** it, so a Gaussian variance on the 0..255 scale means what it means in the
paper (noise added to the network's input images) whatever the preset's input size: at half
size, noise added before an area resize would lose three quarters of its variance.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from eval.experiments.base import Prediction
from eval.sequence import Sequence
from fusion import se2


def _torch():
    import torch

    return torch


class DGMLPredictor:
    """Wraps one checkpoint; ``predictor(sequence=seq) -> Prediction``. CPU, no grad."""

    def __init__(self, checkpoint: Path | str, *, device: str = "cpu"):
        from dgml.checkpoint import load_model

        self.path = Path(checkpoint)
        self.model = load_model(self.path, map_location=device)
        self.device = device
        self.variant = self.model.config.variant
        self.inputs = frozenset(m for m, used in (("camera", self.model.uses_camera),
                                                  ("tactile", self.model.uses_tactile)) if used)

    def prepare(self, seq: Sequence) -> Sequence:
        """``seq`` with frames as the network reads them: (T, H, W) uint8 at the preset's sizes."""
        from dgml.data import _prepare  # the training loader's own resize, so inputs match

        preset = self.model.config.preset
        cam = tac = None
        if self.model.uses_camera:
            cam = _prepare(seq.camera, preset.camera_hw, f"{seq.name}/camera")
        if self.model.uses_tactile:
            tac = _prepare(seq.tactile, preset.tactile_hw, f"{seq.name}/tactile")
        return dataclasses.replace(seq, camera=cam, tactile=tac)

    def _inputs(self, seq: Sequence):
        torch = _torch()
        seq = self.prepare(seq)  # a no-op resize when the harness already prepared it
        cam = None if seq.camera is None else torch.from_numpy(np.ascontiguousarray(seq.camera))
        tac = None if seq.tactile is None else torch.from_numpy(np.ascontiguousarray(seq.tactile))
        return cam, tac

    def __call__(self, *, sequence: Sequence) -> Prediction:
        torch = _torch()
        cam, tac = self._inputs(sequence)
        n = sequence.length
        cfg = self.model.config
        with torch.no_grad():
            if cfg.mode == "paper":
                changes, alpha, beta = self._carried(cam, tac, n, cfg.window)
            else:
                changes, alpha, beta = self._windowed(cam, tac, n, cfg.window)
        changes = changes.copy()
        changes[:, 2] = se2.wrap_angle(changes[:, 2])
        return Prediction(changes, alpha, beta)

    def _carried(self, cam, tac, n: int, w: int):
        # chunks of w steps with the LSTM state carried, so memory stays bounded on long grasps
        state, outs, alphas, betas = None, [], [], []
        for s in range(0, n, w):
            out, a, b, state = self.model(_b(cam, s, s + w), _b(tac, s, s + w), state)
            outs.append(out[0].double().numpy())
            alphas.append(a[0].double().numpy())
            betas.append(b[0].double().numpy())
        return np.concatenate(outs), np.concatenate(alphas), np.concatenate(betas)

    def _windowed(self, cam, tac, n: int, w: int):
        changes, alpha, beta = np.zeros((n, 3)), np.zeros(n), np.zeros(n)
        step = max(w - 1, 1)
        for s in range(0, max(n - 1, 1), step):
            e = min(s + w, n)
            out, a, b, _ = self.model(_b(cam, s, e), _b(tac, s, e))
            out = out[0].double().numpy()
            changes[s:e] = se2.compose(changes[s][None, :], out)
            alpha[s:e], beta[s:e] = a[0].double().numpy(), b[0].double().numpy()
        return changes, alpha, beta


def _b(x, s: int | None = None, e: int | None = None):
    """(T, H, W) -> (1, T', H, W) slice; None stays None."""
    return None if x is None else x[s:e][None]
