"""Shipped DGML checkpoints: ``path(variant)`` and ``load(variant)``.

The files ``dgml/pretrained/{dgml,image,tactile,nogate}.pt`` are the four variants of the paper
(quarter preset, simulated paper data), calibrated (field ``gate_covariance``) and packed to
half-precision weights by ``python -m eval.pipelines.pretrained pack``; the extensions (modality dropout,
paper sequence mode, corruption augmentation with a supervised gate) live in ``dgml/pretrained/extensions/`` so that tools that glob the shipped
``*.pt`` see one checkpoint per variant. ``MANIFEST.json`` records source run, epochs, sizes and
the packing error. ``python -m eval.pipelines.pretrained make`` regenerates everything (see
:mod:`eval.pipelines.pretrained`; recipes and packing: :mod:`dgml.pretrained.build`). A
streaming estimator over a shipped model: ``DGMLEstimator.from_checkpoint(path(variant))``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dgml.errors import DGMLError

ROOT = Path(__file__).resolve().parent
VARIANTS = ("dgml", "image", "tactile", "nogate")
EXTENSIONS = ("dgml-md", "dgml-paper", "dgml-ca")


def path(variant: str = "dgml") -> Path:
    """The shipped checkpoint file of ``variant`` (one of VARIANTS or EXTENSIONS)."""
    if variant in VARIANTS:
        p = ROOT / f"{variant}.pt"
    elif variant in EXTENSIONS:
        p = ROOT / "extensions" / f"{variant}.pt"
    else:
        raise DGMLError(f"pretrained variant {variant!r}: expected one of {VARIANTS + EXTENSIONS}")
    if not p.is_file():
        raise DGMLError(f"{p}: not shipped in this build (regenerate with "
                        "`python -m eval.pipelines.pretrained make` or `... pack`)")
    return p


def load(variant: str = "dgml", **kwargs: Any):
    """The shipped model of ``variant`` as a :class:`dgml.model.DGMLNet` (eval mode, float32)."""
    from dgml.checkpoint import load_model

    return load_model(path(variant), **kwargs)
