"""The DGML network (Anzai & Takahashi 2020, Sec. III) and its comparison variants.

One class, :class:`DGMLNet`, with a variant switch:

- ``dgml``: gate ``alpha = sigmoid(FC_img(x_img) + FC_tac(x_tac))`` (Eq. 1), ``beta = 1 - alpha``
  (Eq. 2), ``h = [alpha * x_img, beta * x_tac]`` (Eq. 3) into LSTM -> FC (Eq. 4). The paper's
  table lists a "2nd gate 2 -> 1" layer; Eq. 1 sums the two FC outputs, which is that layer with
  unit weights (any other weights are absorbed by FC_img / FC_tac), so we implement Eq. 1.
- ``nogate``: ``alpha = beta = 1`` (the paper's "w/o gate").
- ``image`` / ``tactile``: only that modality's features feed the LSTM (its input size shrinks);
  alpha, beta are reported as (1, 0) and (0, 1).

Input normalisation (mean/std per modality, fitted on the training split) and the per-channel
target scale (mm vs rad) are buffers, so they travel in the ``state_dict`` (checkpoint, ONNX).
Inputs are raw 0..255 intensities, outputs are physical pose changes (mm, mm, rad).

Sequence modes ("LSTM history reset every 20 steps", Sec. IV-B, read two ways):
``paper``: the state is carried through the whole grasp, the output is the change since the
grasp start, and training back-propagates through ``window`` steps at a time;
``windowed``: the state is reset every ``window`` steps and the output is the change since the
window's first step. All state is explicit (``(h, c)`` in and out); ``forward`` keeps none.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping

import torch
from torch import nn

from dgml.errors import DGMLError
from dgml.presets import Preset, get_preset

VARIANTS = ("image", "tactile", "nogate", "dgml")
MODES = ("paper", "windowed")
State = tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a :class:`DGMLNet` (stored in every checkpoint).

    ``gate_norm``: LayerNorm (no affine) on the features the gate sees, an extension against
    out-of-distribution feature magnitudes (noise inputs); off in the paper-faithful default."""

    preset: Preset
    variant: str = "dgml"
    mode: str = "windowed"
    window: int = 20
    gate_norm: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise DGMLError(f"variant: {self.variant!r} is not one of {VARIANTS}")
        if self.mode not in MODES:
            raise DGMLError(f"mode: {self.mode!r} is not one of {MODES}")
        if not (isinstance(self.window, int) and self.window >= 1):
            raise DGMLError(f"window: must be a positive integer, got {self.window!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["preset"] = self.preset.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        preset = d.get("preset")
        preset = get_preset(preset) if isinstance(preset, str) else Preset.from_dict(preset or {})
        return cls(preset=preset, variant=str(d.get("variant", "dgml")),
                   mode=str(d.get("mode", "windowed")), window=int(d.get("window", 20)),
                   gate_norm=bool(d.get("gate_norm", False)))


class FeatureCNN(nn.Module):
    """Feature extraction unit of one modality: (N, 1, H, W) -> (N, F) (paper's table)."""

    def __init__(self, preset: Preset):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 2 if preset.motion_input else 1
        for c_out, pool in zip(preset.channels, preset.pools):
            for _ in range(preset.convs_per_block):
                layers += [nn.Conv2d(c_in, c_out, 3, stride=1, padding=1),
                           nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
                c_in = c_out
            layers.append(nn.AvgPool2d(pool))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.layers(x), 1)


class DGMLNet(nn.Module):
    """DGML and its comparison variants; see the module docstring."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        p = config.preset
        self.uses_camera = config.variant != "tactile"
        self.uses_tactile = config.variant != "image"
        self.cnn_img = FeatureCNN(p) if self.uses_camera else None
        self.cnn_tac = FeatureCNN(p) if self.uses_tactile else None
        n_img, n_tac = p.features("camera"), p.features("tactile")
        if config.variant == "dgml":
            self.fc_img = nn.Linear(n_img, 1)  # Eq. 1
            self.fc_tac = nn.Linear(n_tac, 1)
        n_in = n_img * self.uses_camera + n_tac * self.uses_tactile
        self.lstm = nn.LSTM(n_in, p.hidden, batch_first=True)
        self.fc_out = nn.Linear(p.hidden, 3)
        # Normalisation buffers: identity until fitted (set_normalisation).
        self.register_buffer("input_mean", torch.zeros(2))  # camera, tactile (0..255 scale)
        self.register_buffer("input_std", torch.ones(2))
        self.register_buffer("target_scale", torch.ones(3))  # mm, mm, rad per output unit

    # -- normalisation ------------------------------------------------------------------
    def set_normalisation(self, *, input_mean: tuple[float, float],
                          input_std: tuple[float, float], target_scale: tuple[float, float, float]
                          ) -> None:
        """Store input mean/std (camera, tactile) and the per-channel target scale."""
        with torch.no_grad():
            self.input_mean.copy_(torch.as_tensor(input_mean, dtype=torch.float32))
            self.input_std.copy_(torch.as_tensor(input_std, dtype=torch.float32).clamp_min(1e-3))
            self.target_scale.copy_(torch.as_tensor(target_scale, dtype=torch.float32)
                                    .clamp_min(1e-6))

    # -- per-frame part: CNNs and gate ------------------------------------------------------
    def _cnn(self, cnn: nn.Module, x: torch.Tensor, k: int,
             prev: torch.Tensor | None = None) -> torch.Tensor:
        z = ((x.float() - self.input_mean[k]) / self.input_std[k]).unsqueeze(1)
        if self.config.preset.motion_input:
            diff = torch.zeros_like(z) if prev is None else \
                ((x.float() - prev.float()) / self.input_std[k]).unsqueeze(1)
            z = torch.cat([z, diff], 1)
        return cnn(z)

    def fuse(self, camera: torch.Tensor | None, tactile: torch.Tensor | None,
             prev_camera: torch.Tensor | None = None, prev_tactile: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Frames (N, H, W) -> LSTM input (N, F), alpha (N,), beta (N,). ``prev_*``: the
        previous frames, read only by ``motion_input`` presets (None: zero difference)."""
        x_img = self._cnn(self.cnn_img, camera, 0, prev_camera) if self.uses_camera else None
        x_tac = self._cnn(self.cnn_tac, tactile, 1, prev_tactile) if self.uses_tactile else None
        ref = x_img if x_img is not None else x_tac
        ones, zeros = ref.new_ones(ref.shape[0]), ref.new_zeros(ref.shape[0])
        variant = self.config.variant
        if variant == "image":
            return x_img, ones, zeros
        if variant == "tactile":
            return x_tac, zeros, ones
        if variant == "nogate":
            return torch.cat([x_img, x_tac], 1), ones, ones
        g_img, g_tac = x_img, x_tac
        if self.config.gate_norm:
            # sizes as Python ints: fixed per preset, and the ONNX exporter cannot trace a
            # shape slice here
            g_img = nn.functional.layer_norm(x_img, (int(x_img.shape[1]),))
            g_tac = nn.functional.layer_norm(x_tac, (int(x_tac.shape[1]),))
        alpha = torch.sigmoid(self.fc_img(g_img) + self.fc_tac(g_tac)).squeeze(1)  # Eq. 1
        beta = 1.0 - alpha  # Eq. 2
        h = torch.cat([alpha[:, None] * x_img, beta[:, None] * x_tac], 1)  # Eq. 3
        return h, alpha, beta

    # -- sequence part --------------------------------------------------------------------
    def initial_state(self, batch: int, device: torch.device | str = "cpu") -> State:
        """Zero LSTM state ``(h, c)``, each (1, B, hidden)."""
        z = torch.zeros(1, batch, self.config.preset.hidden, device=device)
        return z, z.clone()

    def forward(self, camera: torch.Tensor | None, tactile: torch.Tensor | None,
                state: State | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, State]:
        """Sequences (B, T, H, W) 0..255 -> pose change (B, T, 3) mm/mm/rad, alpha, beta (B, T),
        final state. ``windowed`` mode resets the state every ``window`` steps counted from the
        first step given (so a given ``state`` only seeds the first window); ``paper`` carries
        it through. Pass ``None`` for a modality the variant does not use."""
        ref = camera if self.uses_camera else tactile
        b, t = ref.shape[:2]
        flat = lambda x: x.reshape((b * t,) + x.shape[2:])  # noqa: E731
        cam = flat(camera) if self.uses_camera else None
        tac = flat(tactile) if self.uses_tactile else None
        prev = (lambda x: flat(self._previous(x))) if self.config.preset.motion_input else None
        h, alpha, beta = self.fuse(cam, tac,
                                   prev(camera) if prev and self.uses_camera else None,
                                   prev(tactile) if prev and self.uses_tactile else None)
        h = h.reshape(b, t, -1)
        if state is None:
            state = self.initial_state(b, h.device)
        outs = []
        step = self.config.window if self.config.mode == "windowed" else t
        for c0 in range(0, t, step):
            if c0 > 0:
                state = self.initial_state(b, h.device)
            y, state = self.lstm(h[:, c0:c0 + step], state)
            outs.append(y)
        out = self.fc_out(torch.cat(outs, 1)) * self.target_scale  # Eq. 4, back to mm/rad
        return out, alpha.reshape(b, t), beta.reshape(b, t), state

    def _previous(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, ...) -> the previous frame of each step; a window's (or the sequence's) first
        step is its own previous frame, so no motion from before the window leaks in."""
        prev = torch.cat([x[:, :1], x[:, :-1]], 1)
        step = self.config.window if self.config.mode == "windowed" else x.shape[1]
        prev[:, ::step] = x[:, ::step]
        return prev

    def step(self, camera: torch.Tensor | None, tactile: torch.Tensor | None, state: State,
             prev_camera: torch.Tensor | None = None, prev_tactile: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, State]:
        """One streaming step: frames (B, H, W) and state ``(h, c)`` -> pose change (B, 3),
        alpha (B,), beta (B,), new state. The caller resets the state (``initial_state``).
        ``motion_input`` presets also read the previous frames (None at a window's first step)."""
        h, alpha, beta = self.fuse(camera, tactile, prev_camera, prev_tactile)
        y, state = self.lstm(h[:, None], state)
        return self.fc_out(y[:, 0]) * self.target_scale, alpha, beta, state


def build_model(config: ModelConfig | Mapping[str, Any]) -> DGMLNet:
    """A fresh model from a :class:`ModelConfig` or its ``to_dict()`` form."""
    if not isinstance(config, ModelConfig):
        config = ModelConfig.from_dict(config)
    return DGMLNet(config)


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters (BN running statistics and normalisation buffers excluded)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
