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

import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dgml.checkpoint import atomic_write_bytes, load_model
from dgml.model import DGMLNet

OPSET = 17
#: metadata key of an exported graph: the digest of the model it was built from
DIGEST_KEY = "inhand_model_digest"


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
    """Write the ONNX step graph of ``checkpoint`` to ``out`` (temp file + rename), with the
    model's digest in its metadata (:data:`DIGEST_KEY`)."""
    atomic_write_bytes(out, stored_graph(load_model(checkpoint)))
    return Path(out)


def stored_graph(model: DGMLNet) -> bytes:
    """The serialised float step graph of ``model`` with its digest (:data:`DIGEST_KEY`), as
    :func:`export_step` writes it and :func:`graph_step` reads it."""
    return with_digest(EXPORTS.get(model), model_digest(model))


def model_digest(model: DGMLNet) -> str:
    """sha256 of ``model``'s preset, variant and every state tensor (name, shape, bytes): the
    identity a stored step graph is checked against."""
    import hashlib

    h = hashlib.sha256(f"{model.config.preset.name}|{model.config.variant}".encode())
    for name, t in sorted(model.state_dict().items()):
        a = t.detach().cpu().contiguous().numpy()
        h.update(f"{name}|{a.dtype}|{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def with_digest(graph: bytes, digest: str) -> bytes:
    """The serialised ONNX ``graph`` with ``digest`` stored under :data:`DIGEST_KEY`."""
    import onnx

    proto = onnx.load_from_string(graph)
    kept = [p for p in proto.metadata_props if p.key != DIGEST_KEY]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    entry = proto.metadata_props.add()
    entry.key, entry.value = DIGEST_KEY, digest
    return proto.SerializeToString()


def _graph_bytes(model: DGMLNet) -> bytes:
    """The serialised ONNX step graph of ``model`` (see the module docstring). A copy is
    exported: the legacy exporter updates BatchNorm running statistics of the module it traces
    (measured: every BN layer's running mean/var changed), which would corrupt a model in use."""
    import copy
    import io

    model = copy.deepcopy(model).eval()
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
    return buf.getvalue()


class _Exports:
    """The step graphs of the last ``size`` models exported in this process, by
    :func:`model_digest`: a model loaded again from the same checkpoint (``inhand track`` and the
    factory build one per grasp) reuses its graph instead of tracing it again (~0.12 s of the
    ~0.17 s a DGML estimator took to build); another weight, buffer or preset is another digest,
    so a graph is only ever reused for a model it was exported from. Thread-safe."""

    def __init__(self, size: int = 4) -> None:
        self.size, self._graphs = size, OrderedDict()
        self._lock = threading.Lock()
        self.exports = 0   # graphs traced (not reused) so far

    def get(self, model: DGMLNet) -> bytes:
        key = model_digest(model)
        with self._lock:
            if key in self._graphs:
                self._graphs.move_to_end(key)
                return self._graphs[key]
        graph = _graph_bytes(model)
        with self._lock:
            self.exports += 1
            self._graphs[key] = graph
            while len(self._graphs) > self.size:
                self._graphs.popitem(last=False)
        return graph


EXPORTS = _Exports()


def onnx_step(model: DGMLNet, *, threads: int | None = None):
    """A ``DGMLNet.step``-compatible callable running the step graph in onnxruntime (CPU):
    ``(camera (B, H, W) u8 | None, tactile | None, (h, c), prev_camera=None, prev_tactile=None)
    -> (pose (B, 3), alpha (B,), beta (B,), (h, c))`` as torch tensors; a missing previous
    frame means zero difference. ``threads``: intra-op threads (default torch's;
    :class:`estimators.dgml.DGMLEstimator` asks for 1, one core per stream). The graph is
    traced once per model digest in a process (:data:`EXPORTS`). Raises ImportError without
    onnx or onnxruntime (the ``onnx`` extra)."""
    import onnx  # noqa: F401  (the exporter needs it; fail here with an ImportError)

    sess = session(EXPORTS.get(model.eval()), threads=int(threads or torch.get_num_threads()))
    return session_step(sess, model)


def session(graph: bytes | Path | str, *, threads: int):
    """An onnxruntime CPU session over a step graph (serialised bytes or a file) on ``threads``
    intra-op threads, one inter-op thread, every graph optimisation. Raises ImportError
    without onnxruntime."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = int(threads), 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(graph if isinstance(graph, bytes) else str(graph), opts,
                                providers=["CPUExecutionProvider"])


def graph_step(model: DGMLNet, graph: Path | str, *, threads: int = 1):
    """:func:`session_step` of the stored step graph ``graph`` (e.g. the int8 one of
    :mod:`dgml.quantize`) in onnxruntime on ``threads`` intra-op threads. Raises ValueError
    naming the file when it is not an ONNX graph or was built for another model (its
    :data:`DIGEST_KEY` differs from :func:`model_digest`), ImportError without onnxruntime."""
    try:
        sess = session(Path(graph), threads=threads)
    except ImportError:
        raise
    except Exception as e:  # onnxruntime raises its own exception types
        raise ValueError(f"{graph}: not a readable ONNX step graph ({type(e).__name__})") from None
    stored, want = sess.get_modelmeta().custom_metadata_map.get(DIGEST_KEY), model_digest(model)
    if stored != want:
        raise ValueError(f"{graph}: metadata {DIGEST_KEY} is {stored!r}, expected this model's "
                         f"digest {want[:12]}...: the graph was built for another model "
                         "(rebuild it with inhand export-onnx)")
    return session_step(sess, model)


def step_feeds(model: DGMLNet):
    """``(camera, tactile, (h, c), prev_camera=None, prev_tactile=None) -> {input name: float32
    array}``: the step graph's inputs for ``DGMLNet.step``'s arguments (see :func:`onnx_step`)."""
    names, motion = _names(model), model.config.preset.motion_input
    used = (model.uses_camera, model.uses_tactile)

    def feeds(camera, tactile, state, prev_camera=None, prev_tactile=None) -> dict[str, np.ndarray]:
        frames = [f for f, u in zip((camera, tactile), used) if u]
        prev = [f if p is None else p for f, p, u in
                zip((camera, tactile), (prev_camera, prev_tactile), used) if u]
        arrays = [np.asarray(f, dtype=np.float32) for f in frames]
        arrays += [state[0].detach().cpu().numpy().astype(np.float32, copy=False),
                   state[1].detach().cpu().numpy().astype(np.float32, copy=False)]
        if motion:
            arrays += [np.asarray(f, dtype=np.float32) for f in prev]
        return dict(zip(names, arrays))

    return feeds


def session_step(sess, model: DGMLNet):
    """The ``DGMLNet.step``-compatible callable of an onnxruntime session ``sess`` holding a
    step graph of ``model`` (the float one of :func:`onnx_step`, or another with the same
    inputs and outputs)."""
    feeds = step_feeds(model)

    def step(camera, tactile, state, prev_camera=None, prev_tactile=None):
        pose, alpha, beta, h, c = sess.run(None, feeds(camera, tactile, state, prev_camera, prev_tactile))
        t = torch.from_numpy
        return t(pose), t(alpha), t(beta), (t(h), t(c))

    return step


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
