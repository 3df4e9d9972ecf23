"""DGML checkpoints as predictors: per-step pose change since step 0 and gate values.

``paper`` mode models output the change since the grasp start directly (state carried through
the grasp). ``windowed`` models output the change since each window's first step; to get the
change since step 0 without losing the step between two windows, windows **overlap by one
step** (starts 0, w-1, 2(w-1), ...) and are chained: ``p[s + k] = p[s] * out_s[k]``.

:meth:`DGMLPredictor.prepare` converts a sequence to the network's input (gray, resized to the
preset's sizes, as :func:`eval.pipelines.train_data.load_split` does for training) and the harness applies
corruptions **after** it, so a Gaussian variance on the 0..255 scale means what it means in the
paper (noise added to the network's input images) whatever the preset's input size: at half
size, noise added before an area resize would lose three quarters of its variance.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path


from eval.experiments.base import Prediction
from eval.sequence import Sequence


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
        from dgml.data import prepare_frames  # the training loader's own resize: inputs match

        preset = self.model.config.preset
        cam = tac = None
        if self.model.uses_camera:
            cam = prepare_frames(seq.camera, preset.camera_hw, f"{seq.name}/camera")
        if self.model.uses_tactile:
            tac = prepare_frames(seq.tactile, preset.tactile_hw, f"{seq.name}/tactile")
        return dataclasses.replace(seq, camera=cam, tactile=tac)

    def __call__(self, *, sequence: Sequence) -> Prediction:
        from dgml.evaluate import predict_changes

        seq = self.prepare(sequence)  # a no-op resize when the harness already prepared it
        changes, alpha, beta = predict_changes(self.model, camera=seq.camera,
                                               tactile=seq.tactile, length=sequence.length)
        return Prediction(changes, alpha, beta)
