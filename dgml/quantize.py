"""Int8 step graphs of DGML for CPU inference: an extension beside the float graph, which
stays the default.

The float step graph (:mod:`dgml.onnx_export`) is quantised with onnxruntime's tools: static
QDQ quantisation (uint8 activations, per-channel int8 weights, MinMax ranges) of every
convolution except each CNN's first, and a dynamically quantised LSTM. The first convolutions
stay float because they see the raw frames and, in motion-input presets, the frame difference:
quantised, the shipped model's rotation error on 32 unknown grasps rose by 0.42 deg [0.14,
0.71] (11 %); kept float, it moved by -0.004 deg [-0.021, 0.014] (``bench/dgml_int8.py``,
docs/speed.md). On a one-channel input an int8 convolution was also slower than the float one.

Calibration inputs are the graph inputs the estimator itself feeds (frames, LSTM state,
previous frames), recorded by streaming grasps of a dataset through the estimator on the float
graph (:mod:`eval.pipelines.quantize_dgml`, ``inhand export-onnx --int8-data``). The written
graph records the model's digest (:func:`dgml.onnx_export.model_digest`), so the estimator
refuses it for another model. Needs the ``onnx`` extra (onnx, onnxruntime).
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dgml.errors import DGMLError
from dgml.model import DGMLNet
from dgml.onnx_export import EXPORTS, model_digest, with_digest

#: at most this many recorded steps calibrate the activation ranges (a seeded choice)
MAX_CALIBRATION_STEPS = 600


def first_convolutions(graph: Any) -> set[str]:
    """Names of each CNN's first ``Conv`` node in an ONNX ``graph`` (nodes in topological
    order; a CNN is the first path component of the node name, ``/cnn_img/...``)."""
    first: dict[str, str] = {}
    for node in graph.node:
        if node.op_type == "Conv":
            first.setdefault(node.name.strip("/").split("/")[0], node.name)
    return set(first.values())


def quantize_step(model: DGMLNet, feeds: Sequence[dict[str, np.ndarray]], *, lstm: bool = True,
                  keep_first: bool = True, seed: int = 0) -> bytes:
    """The int8 step graph of ``model`` (see the module docstring), its activation ranges from
    up to :data:`MAX_CALIBRATION_STEPS` of ``feeds``; ``lstm=False`` keeps the LSTM float,
    ``keep_first=False`` quantises the first convolutions too (for comparison: less accurate)."""
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, QuantFormat, QuantType,
                                          quantize_dynamic, quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not feeds:
        raise DGMLError("int8 calibration: no recorded steps (empty dataset split?)")
    pick = np.random.default_rng(seed).choice(len(feeds), min(MAX_CALIBRATION_STEPS, len(feeds)),
                                              replace=False)

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter([feeds[i] for i in sorted(pick)])

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.it, None)

    with tempfile.TemporaryDirectory() as tmp:
        f, pre, conv, out = (str(Path(tmp) / n) for n in ("f.onnx", "pre.onnx", "conv.onnx", "q.onnx"))
        Path(f).write_bytes(EXPORTS.get(model))   # traced once: record_feeds streamed the same graph
        quant_pre_process(f, pre)
        graph = onnx.load(pre).graph
        keep = first_convolutions(graph) if keep_first else set()
        convs = [n.name for n in graph.node if n.op_type == "Conv" and n.name not in keep]
        quantize_static(pre, conv, Reader(), quant_format=QuantFormat.QDQ,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        per_channel=True, op_types_to_quantize=["Conv"], nodes_to_quantize=convs)
        if lstm:
            quiet = _Drop()   # onnxruntime warns (root logger) that the QDQ graph is quantised already
            logging.getLogger().addFilter(quiet)
            try:
                quantize_dynamic(conv, out, op_types_to_quantize=["LSTM"], weight_type=QuantType.QInt8)
            finally:
                logging.getLogger().removeFilter(quiet)
        else:
            out = conv
        return with_digest(Path(out).read_bytes(), model_digest(model))


class _Drop(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "already quantized" not in record.getMessage()
