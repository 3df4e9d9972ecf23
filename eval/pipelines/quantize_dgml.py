"""The int8 step graph of a DGML checkpoint, calibrated on a dataset's grasps
(:mod:`dgml.quantize`; ``inhand export-onnx RUN --int8-data DATA``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dgml.checkpoint import atomic_write_bytes, load_model, resolve_checkpoint
from dgml.errors import DGMLError
from dgml.model import DGMLNet
from dgml.onnx_export import onnx_step, step_feeds
from dgml.quantize import quantize_step
from estimators.dgml import DGMLEstimator
from estimators.runner import run
from eval.store import Dataset


def record_feeds(model: DGMLNet, sequences: Sequence[Any], *, checkpoint: Path | None = None
                 ) -> list[dict[str, np.ndarray]]:
    """The step-graph inputs (name -> float32 array) the estimator feeds while streaming each
    of ``sequences`` (:class:`eval.store.Sequence`) through ``model`` (the float graph in
    onnxruntime); ``checkpoint`` builds the estimator as ``from_checkpoint`` does."""
    step, to_feed, feeds = onnx_step(model, threads=1), step_feeds(model), []

    def recording(*args):
        feeds.append(to_feed(*args))
        return step(*args)

    for seq in sequences:
        est = (DGMLEstimator.from_checkpoint(checkpoint, step_fn=recording) if checkpoint
               else DGMLEstimator(model=model, step_fn=recording))
        run(est, stamps=seq.stamps, camera=seq.camera, tactile=seq.tactile)
    return feeds


def spread_grasps(names: Sequence[str], n: int) -> list[str]:
    """At most ``n`` of ``names``: every ``len // n``-th from the first. The grasps an int8 graph
    is calibrated on (``inhand export-onnx --int8-data``; ``bench/dgml_int8.py`` picks its
    calibration and evaluation grasps the same way)."""
    return list(names[::max(1, len(names) // max(1, n))][:n])


def export_int8(checkpoint: Path | str, data: Path | str, out: Path | str, *,
                split: str = "train", sequences: int = 15) -> tuple[Path, int]:
    """Write the int8 step graph of ``checkpoint`` to ``out`` (temp file + rename), calibrated
    on ``sequences`` grasps spread over ``split`` of the dataset ``data``; returns the path and
    the number of recorded calibration steps."""
    file = resolve_checkpoint(checkpoint)
    model = load_model(file)
    ds = Dataset.open(data)
    names = ds.split(split)
    if not names:
        raise DGMLError(f"{data}: split {split!r} is empty (int8 calibration needs grasps)")
    feeds = record_feeds(model, [ds.load(n) for n in spread_grasps(names, sequences)], checkpoint=file)
    atomic_write_bytes(out, quantize_step(model, feeds))
    return Path(out), len(feeds)
