"""ONNX export of DGML's streaming step: CNNs + gate + one LSTM step, state explicit in and out.

Graph inputs (batch ``B`` dynamic): ``camera`` (B, H, W) float32 0..255 and/or ``tactile``
(B, H', W') float32 0..255 (only the modalities the variant uses), ``h``, ``c`` (1, B, hidden)
float32, and for ``motion_input`` presets ``prev_camera`` / ``prev_tactile`` (the previous frames;
feed the current frame again at a window's first step: zero difference). Outputs: ``pose`` (B, 3) mm/mm/rad, ``alpha`` (B,), ``beta`` (B,), ``h_out``, ``c_out``.
Input normalisation and the target scale are inside the graph (model buffers), so a caller feeds
raw resized gray frames, exactly what :meth:`dgml.model.DGMLNet.step` takes. The legacy
TorchScript exporter is used (``dynamo=False``): it needs no onnxscript.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from dgml.checkpoint import atomic_write_bytes, load_model
from dgml.model import DGMLNet

OPSET = 17


class StepGraph(nn.Module):
    """``DGMLNet.step`` with a flat signature for tracing."""

    def __init__(self, model: DGMLNet):
        super().__init__()
        self.model = model.eval()

    def forward(self, *args: torch.Tensor):
        m = self.model
        args = list(args)
        cam = args.pop(0) if m.uses_camera else None
        tac = args.pop(0) if m.uses_tactile else None
        h, c = args[:2]
        prev = args[2:] if m.config.preset.motion_input else []
        pc = prev.pop(0) if prev and m.uses_camera else None
        pt = prev.pop(0) if prev and m.uses_tactile else None
        pose, alpha, beta, (h2, c2) = m.step(cam, tac, (h, c), pc, pt)
        return pose, alpha, beta, h2, c2


def _names(model: DGMLNet) -> list[str]:
    frames = [n for n, used in (("camera", model.uses_camera), ("tactile", model.uses_tactile))
              if used]
    prev = [f"prev_{n}" for n in frames] if model.config.preset.motion_input else []
    return frames + ["h", "c"] + prev


def example_inputs(model: DGMLNet, batch: int = 1, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random raw frames and a random state of the right shapes (float32)."""
    g = torch.Generator().manual_seed(seed)
    p = model.config.preset
    shapes = [hw for hw, used in ((p.camera_hw, model.uses_camera),
                                  (p.tactile_hw, model.uses_tactile)) if used]
    xs = [torch.randint(0, 256, (batch, *hw), generator=g).float() for hw in shapes]
    xs += [0.1 * torch.randn(1, batch, p.hidden, generator=g) for _ in range(2)]
    if p.motion_input:
        xs += [torch.randint(0, 256, (batch, *hw), generator=g).float() for hw in shapes]
    return tuple(xs)


def export_step(checkpoint: Path | str, out: Path | str) -> Path:
    """Write the ONNX step graph of ``checkpoint`` to ``out`` (temp file + rename)."""
    import io

    model = load_model(checkpoint)
    names = _names(model)
    outputs = ["pose", "alpha", "beta", "h_out", "c_out"]
    axes = {n: {0: "batch"} for n in names if n not in ("h", "c")}
    axes.update({n: {1: "batch"} for n in ("h", "c", "h_out", "c_out")})
    axes.update({n: {0: "batch"} for n in ("pose", "alpha", "beta")})
    import warnings

    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # legacy-exporter deprecation and LSTM tracer notes
        torch.onnx.export(StepGraph(model), example_inputs(model), buf, input_names=names,
                          output_names=outputs, dynamic_axes=axes, opset_version=OPSET,
                          dynamo=False)
    atomic_write_bytes(out, buf.getvalue())
    return Path(out)


def parity(checkpoint: Path | str, onnx_file: Path | str, *, batch: int = 2, steps: int = 3
           ) -> float:
    """Max abs difference between onnxruntime and torch over ``steps`` chained steps (state fed
    back), all outputs. Raises ImportError without onnxruntime."""
    import onnxruntime as ort

    model = load_model(checkpoint)
    sess = ort.InferenceSession(str(onnx_file), providers=["CPUExecutionProvider"])
    names = _names(model)
    nf = int(model.uses_camera) + int(model.uses_tactile)
    xs = list(example_inputs(model, batch))
    state_t = (xs[nf], xs[nf + 1])
    state_o = (xs[nf].numpy(), xs[nf + 1].numpy())
    worst = 0.0
    graph = StepGraph(model)
    for k in range(steps):
        xs = list(example_inputs(model, batch, seed=k + 1))
        frames, prev = xs[:nf], xs[nf + 2:]
        with torch.no_grad():
            ref = graph(*frames, *state_t, *prev)
        feed = dict(zip(names, [f.numpy() for f in frames] + list(state_o)
                        + [f.numpy() for f in prev]))
        got = sess.run(None, feed)
        for r, o in zip(ref, got):
            worst = max(worst, float(np.max(np.abs(r.numpy() - o))))
        state_t, state_o = (ref[3], ref[4]), (got[3], got[4])
    return worst
