"""The table of network presets: input sizes and CNN widths, in one place.

``paper`` is exactly the paper's network table (Table "Network Design", Sec. IV-A): per modality
three blocks of two conv3x3(32)+BN+ReLU (stride 1, padding 1) followed by average pooling 4, 2
and 2; inputs 1x80x120 (camera) and 1x160x120 (tactile) give 5x7x32 = 1120 and 10x7x32 = 2240
features; LSTM(3360 -> 170); FC(170 -> 3).

The other presets exist because the paper preset trains at only ~20 frames/s on this 2-core
CPU. ``half`` halves both input sides (the CNN's cost falls 4x, the LSTM's input 5x);
``half-lite`` also narrows the first block to 16 channels (the full-resolution block is where
most of the convolution FLOPs are); ``quarter`` quarters both input sides and pools by 2 three times, so its feature counts
(192 + 480) equal ``half-lite``'s while a training step costs about a seventh (the shipped
models use it: it is what trains to a useful model on two shared CPU cores in about an hour);
``quarter-motion`` adds the frame difference as a second input channel (an extension: the
paper-faithful presets did not beat a zero-motion predictor within an hour of shared CPU, see
README); ``tiny`` is for tests only. Measured training throughput is
recorded in :data:`MEASURED_FPS` (see ``README.md`` for the command).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping

from dgml.errors import DGMLError


@dataclass(frozen=True)
class Preset:
    """Network shape. ``camera_hw`` / ``tactile_hw``: (H, W) pixels of the network input;
    ``channels``: output channels of the three conv blocks; ``pools``: average-pool size after
    each block; ``convs_per_block``: conv3x3+BN+ReLU layers per block; ``hidden``: LSTM units."""

    name: str
    camera_hw: tuple[int, int]
    tactile_hw: tuple[int, int]
    channels: tuple[int, int, int] = (32, 32, 32)
    pools: tuple[int, int, int] = (4, 2, 2)
    convs_per_block: int = 2
    hidden: int = 170
    #: extension, off in the paper preset: each CNN sees two channels, the frame and its
    #: difference to the previous frame of the same window (FlowNet-style motion evidence).
    motion_input: bool = False

    def feature_hw(self, hw: tuple[int, int]) -> tuple[int, int]:
        """Spatial size after the three poolings (floor division, as ``AvgPool2d``)."""
        h, w = hw
        for p in self.pools:
            h, w = h // p, w // p
        return h, w

    def features(self, modality: str) -> int:
        """Flattened CNN feature count of ``"camera"`` or ``"tactile"``."""
        hw = self.camera_hw if modality == "camera" else self.tactile_hw
        h, w = self.feature_hw(hw)
        return h * w * self.channels[-1]

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Preset":
        try:
            return cls(name=str(d["name"]), camera_hw=tuple(d["camera_hw"]),
                       tactile_hw=tuple(d["tactile_hw"]), channels=tuple(d["channels"]),
                       pools=tuple(d["pools"]), convs_per_block=int(d["convs_per_block"]),
                       hidden=int(d["hidden"]), motion_input=bool(d.get("motion_input", False)))
        except (KeyError, TypeError, ValueError) as exc:
            raise DGMLError(f"preset: malformed preset description ({exc!r})") from None


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset("paper", camera_hw=(80, 120), tactile_hw=(160, 120)),
        Preset("half", camera_hw=(40, 60), tactile_hw=(80, 60)),
        Preset("half-lite", camera_hw=(40, 60), tactile_hw=(80, 60), channels=(16, 32, 32)),
        Preset("quarter", camera_hw=(20, 30), tactile_hw=(40, 30), channels=(16, 32, 32),
               pools=(2, 2, 2)),
        Preset("quarter-motion", camera_hw=(20, 30), tactile_hw=(40, 30), channels=(16, 32, 32),
               pools=(2, 2, 2), motion_input=True),
        Preset("tiny", camera_hw=(20, 30), tactile_hw=(40, 30), channels=(8, 8, 8), hidden=16),
        Preset("tiny-motion", camera_hw=(20, 30), tactile_hw=(40, 30), channels=(8, 8, 8),
               hidden=16, motion_input=True),
    )
}

#: Training throughput, frames/s (one frame = one camera + one tactile image), measured with
#: ``python -m dgml.speed --seconds 15 --variants dgml,image,tactile,nogate`` (2 threads, batch
#: 8 x 20 steps) on the shared 2-core CPU at load average 2.4 -> 6.6 (other jobs running), so
#: these are lower bounds; 2026-12-13. A real run (``inhand train`` on data/small, half-lite,
#: dgml, with data loading) measured 49 frames/s.
MEASURED_FPS: dict[str, dict[str, float]] = {
    "paper": {"dgml": 7.2, "image": 21.9, "tactile": 12.6, "nogate": 7.2},
    "half": {"dgml": 23.5, "image": 43.8, "tactile": 28.1, "nogate": 33.8},
    "half-lite": {"dgml": 42.7, "image": 65.8, "tactile": 122.9, "nogate": 58.5},
    # 1 thread, same run as half-lite/dgml at 23.3 (load average ~12): ratio 7.3x.
    "quarter": {"dgml": 169.8},
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; a clear error listing the known names otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise DGMLError(f"preset: unknown preset {name!r} (known: {sorted(PRESETS)})") from None
