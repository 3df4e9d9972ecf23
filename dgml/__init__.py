"""DGML: deep gated multi-modal learning (Anzai & Takahashi 2020), network and training.

``import dgml`` does not import torch; the exports below that need it load on first use."""

from __future__ import annotations

from common.lazy import lazy_exports
from dgml.errors import DGMLError

_LAZY = {
    "resolve_checkpoint": "dgml.checkpoint",
    "load_model": "dgml.checkpoint",
    "DGMLNet": "dgml.model",
    "ModelConfig": "dgml.model",
    "TrainConfig": "dgml.train",
}

__all__ = ["DGMLError", "DGMLNet", "ModelConfig", "TrainConfig", "load_model", "resolve_checkpoint"]

__getattr__ = lazy_exports(__name__, _LAZY)
