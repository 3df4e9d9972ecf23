"""Bounded reading of user files: image headers before decoding, YAML without aliases.

The bounds themselves (names, defaults, ``INHAND_*`` overrides) are in :mod:`common.bounds`;
this module applies them where ``eval`` reads files. Errors are :class:`BoundError`, one line
naming the file, the field and the bound.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import yaml

from common.bounds import exceeded, limit
from eval.errors import EvalError


class BoundError(EvalError):
    """An input asks for more than a named bound allows (the message names it)."""


def check(name: str, value: float, *, field: str) -> None:
    """Raise :class:`BoundError` when ``value`` exceeds the bound ``name``."""
    msg = exceeded(name, value, field=field)
    if msg:
        raise BoundError(msg)


def check_training_sizes(*, batch_size: int, window: int, seq_len: int, mode: str) -> None:
    """Refuse training sizes past their bounds before anything is loaded or allocated
    (``--batch-size 1000000000`` is one line naming the option, not an out-of-memory error)."""
    check("max_batch_size", float(batch_size), field=f"--batch-size {batch_size}")
    check("max_sample_steps", float(window), field=f"--window {window}")
    check("max_sample_steps", float(seq_len), field=f"--seq-len {seq_len}")
    steps, name = (seq_len, "--seq-len") if mode == "paper" else (window, "--window")
    check("max_batch_frames", float(batch_size) * steps,
          field=f"--batch-size {batch_size} x {name} {steps}")


def image_size(head: bytes) -> tuple[int, int] | None:
    """(width, height) from the first bytes of a PNG, JPEG, BMP or TIFF-less file, or None
    when the format is not recognised (the decoder's own limit then applies)."""
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
        return struct.unpack(">II", head[16:24])
    if head[:2] == b"BM" and len(head) >= 26:
        w, h = struct.unpack("<ii", head[18:26])
        return abs(w), abs(h)
    if head[:2] == b"\xff\xd8":
        return _jpeg_size(head)
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg = struct.unpack(">H", data[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + seg
    return None


def check_image_file(path: Path, data: bytes | None = None) -> None:
    """Refuse an image whose header promises more than ``max_image_pixels`` (checked before
    decoding, so a 100-byte PNG cannot ask for 30000x30000 pixels)."""
    if data is None:
        with open(path, "rb") as f:
            data = f.read(1 << 16)
    size = image_size(data[: 1 << 16])
    if size is not None:
        check("max_image_pixels", float(size[0]) * float(size[1]),
              field=f"{path}: image of {size[0]}x{size[1]}")


class _NoAliasLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses anchors and aliases (billion-laughs expansion)."""

    def compose_node(self, parent, index):  # noqa: ANN001 (PyYAML's signature)
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.YAMLError(f"aliases are not allowed in user files (alias *{event.anchor} "
                                 f"at line {event.start_mark.line + 1})")
        return super().compose_node(parent, index)


def load_yaml(path: Path | str, *, what: str = "YAML file") -> Any:
    """``yaml.safe_load`` of a user file, at most ``max_yaml_bytes`` and without aliases;
    every failure is one :class:`BoundError` naming the file."""
    path = Path(path)
    cap = int(limit("max_yaml_bytes"))
    try:
        check("max_yaml_bytes", float(path.stat().st_size), field=f"{path}: {what}")
        with open(path, "rb") as f:  # read to the bound only: /dev/zero or a FIFO has size 0
            data = f.read(cap + 1)
        check("max_yaml_bytes", float(len(data)), field=f"{path}: {what}")
        text = data.decode("utf-8")
    except IsADirectoryError:
        raise BoundError(f"{path}: {what} is a directory, expected a file") from None
    except OSError as exc:
        raise BoundError(f"{path}: cannot read {what} ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise BoundError(f"{path}: {what} is not UTF-8 text") from None
    return loads_yaml(text, where=str(path))


def loads_yaml(text: str, *, where: str) -> Any:
    """:func:`load_yaml` of a string (``where`` names it in errors)."""
    check("max_yaml_bytes", float(len(text.encode("utf-8"))), field=where)
    try:
        return yaml.load(text, Loader=_NoAliasLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        raise BoundError(f"{where}: not valid YAML ({exc})".replace("\n", " ")) from None
    except (ValueError, RecursionError) as exc:  # e.g. an integer of 5000 digits, deep nesting
        raise BoundError(f"{where}: YAML value out of range ({type(exc).__name__}: "
                         f"{str(exc)[:120]})") from None
