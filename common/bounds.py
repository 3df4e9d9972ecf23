"""Named resource bounds: what a small input may make the program allocate or do.

Each bound has a name, a default, a reason and an environment variable ``INHAND_<NAME>`` that
overrides it (read when checked, never at import). The defaults keep every input under 1 MB
below about 1 GB of memory; users with bigger sensors or longer grasps raise them. The table
is printed in docs/guarantees.md. Torch-free and file-free, so every package may use it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass


@dataclass(frozen=True)
class Bound:
    name: str
    default: float
    unit: str
    why: str

    @property
    def env(self) -> str:
        return f"INHAND_{self.name.upper()}"


BOUNDS: dict[str, Bound] = {b.name: b for b in (
    Bound("max_image_pixels", 50_000_000, "pixels",
          "decoded size of one image file (header read before decoding): 50 Mpx RGB is 150 MB"),
    Bound("max_image_side", 4096, "pixels",
          "height or width of a configured frame (camera_size, tactile_size, simulator sizes)"),
    Bound("max_frame_bytes", 64 * 2**20, "bytes", "one resized frame of a sequence"),
    Bound("max_stream_bytes", 2**30, "bytes",
          "all frames of one stream of an import at the output size (tiny frames upscaled add up)"),
    Bound("max_yaml_bytes", 2**20, "bytes", "a user YAML file (mapping, sensor, object spec)"),
    Bound("max_rate_hz", 1000.0, "Hz", "a recording or resampling rate (rate_hz)"),
    Bound("max_steps", 200_000, "steps", "steps of one grasp after resampling (3.7 h at 15 Hz)"),
    Bound("max_stamp_gap_s", 60.0, "s", "largest gap between consecutive frames inside a grasp"),
    Bound("max_abs_position_mm", 1_000_000, "mm",
          "|x| or |y| of a ground-truth or gripper pose (1 km: finite but absurd values once "
          "gave an ATE of 1e306 mm)"),
    Bound("max_model_params", 100_000_000, "parameters",
          "DGML preset size, estimated before building (400 MB of float32 weights); the paper "
          "preset has 2.50 M"),
    Bound("max_batch_size", 4096, "windows", "train --batch-size (samples of one batch)"),
    Bound("max_sample_steps", 10_000, "steps",
          "train --window and --seq-len (steps of one training sample; the defaults are 20, 150)"),
    Bound("max_batch_frames", 4096, "frames",
          "train --batch-size x steps per sample (--window, --seq-len in paper mode; the "
          "defaults give 160 and 1200): the paper preset's input alone is 115 KB a frame as "
          "float32, 0.47 GB at the bound, its activations many times that"),
)}


def limit(name: str) -> float:
    """The bound ``name`` (its environment override when set, else its default)."""
    b = BOUNDS[name]
    text = os.environ.get(b.env)
    if text is None:
        return b.default
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{b.env}={text!r}: expected a number") from None
    if not value > 0:
        raise ValueError(f"{b.env}={text!r}: expected a positive number")
    return value


def exceeded(name: str, value: float, *, field: str) -> str | None:
    """None when ``value`` is within the bound, else the one-line message naming ``field``,
    the bound and how to raise it (callers raise it as their package's error)."""
    b, lim = BOUNDS[name], limit(name)
    if value == value and value <= lim:  # NaN fails
        return None
    return (f"{field}: {_number(value)} {b.unit} exceeds the bound {name} = {_number(lim)} "
            f"({b.why}; set {b.env} to raise it)")


def _number(value: float) -> str:
    """An exact integer where the value is one (1048577, not 1.04858e+06), else ``%g``."""
    return f"{int(value)}" if value == value and abs(value) < 1e15 and value == int(value) \
        else f"{value:g}"


def table() -> str:
    """Markdown table of every bound: name, default, unit, override, reason."""
    rows = ["| bound | default | unit | override | why |", "|---|---|---|---|---|"]
    rows += [f"| `{b.name}` | {b.default:,.0f} | {b.unit} | `{b.env}` | {b.why} |" for b in BOUNDS.values()]
    return "\n".join(rows)
