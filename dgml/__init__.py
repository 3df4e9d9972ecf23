"""DGML: deep gated multi-modal learning (Anzai & Takahashi 2020), network and training."""

from dgml.errors import DGMLError

__all__ = ["DGMLError"]
