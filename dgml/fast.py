"""A faster streaming step for inference: BN folded into the convolutions, an explicit LSTM cell,
TorchScript freeze, optional channels_last and bfloat16 (oneDNN / AMX on CPUs that have it).

:func:`fast_step` returns a callable with the signature of :meth:`dgml.model.DGMLNet.step`
(``(camera (B, H, W) u8 | None, tactile | None, (h, c)) -> (pose (B, 3), alpha, beta, (h, c))``),
so ``DGMLEstimator(model=m, step_fn=fast_step(m))`` streams with it. The folded model is exact
in float32 up to rounding (``max_abs_error`` in the bench); bfloat16 changes outputs by about
1e-2 of their scale and is off by default. Training is unaffected (BN folding is inference only).
"""

from __future__ import annotations

import functools
import os

import torch
from torch import nn

from dgml.model import DGMLNet


def fold_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """``bn(conv(x))`` in eval mode as one convolution (weights rescaled, bias shifted)."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                      conv.padding, bias=True)
    with torch.no_grad():
        fused.weight.copy_(conv.weight * scale[:, None, None, None])
        bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
        fused.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
    return fused


def fused_cnn(cnn: nn.Module) -> nn.Sequential:
    """A ``FeatureCNN``'s layers with every Conv2d + BatchNorm2d pair folded."""
    layers, mods = [], list(cnn.layers)
    i = 0
    while i < len(mods):
        if isinstance(mods[i], nn.Conv2d) and i + 1 < len(mods) and isinstance(mods[i + 1], nn.BatchNorm2d):
            layers.append(fold_bn(mods[i], mods[i + 1]))
            i += 2
        else:
            layers.append(mods[i])
            i += 1
    return nn.Sequential(*layers)


class FusedStep(nn.Module):
    """One streaming step of a trained ``DGMLNet`` (eval semantics) with folded BN and an LSTM
    cell written out (PyTorch gate order i, f, g, o)."""

    def __init__(self, model: DGMLNet, *, channels_last: bool = False):
        super().__init__()
        m = model.eval()
        self.variant = m.config.variant
        self.gate_norm = bool(m.config.gate_norm)
        self.channels_last = channels_last
        self.motion = bool(m.config.preset.motion_input)
        self.cnn_img = fused_cnn(m.cnn_img) if m.uses_camera else nn.Identity()
        self.cnn_tac = fused_cnn(m.cnn_tac) if m.uses_tactile else nn.Identity()
        self.fc_img = m.fc_img if self.variant == "dgml" else nn.Identity()
        self.fc_tac = m.fc_tac if self.variant == "dgml" else nn.Identity()
        self.w_ih = nn.Parameter(m.lstm.weight_ih_l0.detach().clone(), requires_grad=False)
        self.w_hh = nn.Parameter(m.lstm.weight_hh_l0.detach().clone(), requires_grad=False)
        self.b = nn.Parameter((m.lstm.bias_ih_l0 + m.lstm.bias_hh_l0).detach().clone(),
                              requires_grad=False)
        self.fc_out = m.fc_out
        self.register_buffer("input_mean", m.input_mean.detach().clone())
        self.register_buffer("input_std", m.input_std.detach().clone())
        self.register_buffer("target_scale", m.target_scale.detach().clone())

    def _features(self, cnn: nn.Module, x: torch.Tensor, k: int, prev: torch.Tensor
                  ) -> torch.Tensor:
        z = ((x.float() - self.input_mean[k]) / self.input_std[k]).unsqueeze(1)
        if self.motion:  # ``motion_input`` presets: frame difference as a second channel
            z = torch.cat([z, ((x.float() - prev.float()) / self.input_std[k]).unsqueeze(1)], 1)
        x = z
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return torch.flatten(cnn(x).contiguous(), 1)

    def forward(self, camera: torch.Tensor, tactile: torch.Tensor, h: torch.Tensor,
                c: torch.Tensor, prev_camera: torch.Tensor, prev_tactile: torch.Tensor):
        """camera (B, H, W), tactile (B, H', W') (a dummy for an unused modality), h, c
        (1, B, hidden), previous frames (read by motion presets only) -> pose (B, 3),
        alpha (B,), beta (B,), h, c."""
        if self.variant == "image":
            x = self._features(self.cnn_img, camera, 0, prev_camera)
            alpha, beta = torch.ones_like(x[:, 0]), torch.zeros_like(x[:, 0])
        elif self.variant == "tactile":
            x = self._features(self.cnn_tac, tactile, 1, prev_tactile)
            alpha, beta = torch.zeros_like(x[:, 0]), torch.ones_like(x[:, 0])
        else:
            xi = self._features(self.cnn_img, camera, 0, prev_camera)
            xt = self._features(self.cnn_tac, tactile, 1, prev_tactile)
            if self.variant == "nogate":
                alpha, beta = torch.ones_like(xi[:, 0]), torch.ones_like(xi[:, 0])
                x = torch.cat([xi, xt], 1)
            else:
                gi, gt = xi, xt
                if self.gate_norm:
                    gi = nn.functional.layer_norm(xi, xi.shape[1:])
                    gt = nn.functional.layer_norm(xt, xt.shape[1:])
                alpha = torch.sigmoid(self.fc_img(gi) + self.fc_tac(gt)).squeeze(1)  # Eq. 1
                beta = 1.0 - alpha
                x = torch.cat([alpha[:, None] * xi, beta[:, None] * xt], 1)  # Eq. 3
        gates = torch.addmm(self.b, x, self.w_ih.t()) + h[0] @ self.w_hh.t()
        i, f, g, o = gates.chunk(4, 1)
        c2 = torch.sigmoid(f) * c[0] + torch.sigmoid(i) * torch.tanh(g)
        h2 = torch.sigmoid(o) * torch.tanh(c2)
        pose = self.fc_out(h2) * self.target_scale
        return pose, alpha, beta, h2[None], c2[None]


def fast_step(model: DGMLNet, *, jit: bool = True, channels_last: bool = False,
              bf16: bool = False):
    """A ``DGMLNet.step``-compatible callable over :class:`FusedStep` (see module docstring)."""
    fused = FusedStep(model, channels_last=channels_last).eval()
    p = model.config.preset
    dummy_cam = torch.zeros(1, *p.camera_hw, dtype=torch.uint8)
    dummy_tac = torch.zeros(1, *p.tactile_hw, dtype=torch.uint8)
    fn = fused
    if jit:
        h0, c0 = model.initial_state(1)
        import warnings

        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings(), \
                torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            warnings.simplefilter("ignore")  # TorchScript deprecation notes
            args = (dummy_cam, dummy_tac, h0, c0, dummy_cam, dummy_tac)
            fn = torch.jit.freeze(torch.jit.trace(fused, args, check_trace=False))

    def step(camera, tactile, state, prev_camera=None, prev_tactile=None):
        """``DGMLNet.step``; a missing previous frame means zero difference."""
        cam = camera if camera is not None else dummy_cam.expand(state[0].shape[1], -1, -1)
        tac = tactile if tactile is not None else dummy_tac.expand(state[0].shape[1], -1, -1)
        pc = cam if prev_camera is None else prev_camera
        pt = tac if prev_tactile is None else prev_tactile
        with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            pose, alpha, beta, h, c = fn(cam, tac, state[0], state[1], pc, pt)
        return pose.float(), alpha.float(), beta.float(), (h.float(), c.float())

    return step


#: glibc mallopt parameters (malloc.h) and the values set by :func:`tune_allocator`
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 32 << 20
TRIM_THRESHOLD_BYTES = 128 << 20


@functools.lru_cache(maxsize=1)
def tune_allocator() -> bool:
    """Keep DGML's activation buffers on the heap instead of fresh ``mmap``s every step.

    glibc serves blocks above ``M_MMAP_THRESHOLD`` (128 KiB at start, raised only when such a
    block is freed) with ``mmap`` and gives them back with ``munmap``; a streaming step that
    allocates and frees its activations (1-2.5 MB at the paper preset) then pays page faults on
    every step (issue 13: 581k vs 50k minor faults over a run). Whether it happens depends on what
    the process freed before (a freed large block raises glibc's dynamic threshold), so
    ``bench/pipeline_speed.py`` (``minflt_per_step``) sees few faults either way. Fixed thresholds
    (mmap above 32 MiB, trim above 128 MiB: the process keeps up to that much freed memory) stop
    it. Process-wide and idempotent; does nothing off glibc or when the user set
    ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` (glibc's own environment tunables
    win). Returns True when the thresholds were set."""
    if any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    import ctypes
    import platform

    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
                and libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
