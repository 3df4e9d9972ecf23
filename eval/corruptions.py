"""Named, parametrised, seeded sensor corruptions, applied at evaluation time to frame arrays.

Nothing here is ever written into a dataset: experiments load a clean ``Sequence`` and call
:func:`corrupt_sequence` with a :class:`CorruptionSpec`, so one stored dataset serves every
condition. Each corruption maps frames ``(T, H, W[, C]) uint8`` to a new array of the same shape
and dtype; randomness comes from a generator seeded by ``(seed, sequence name, spec)``, so a
run is reproducible and different sequences get different noise.

Registry (``CORRUPTIONS``):

- ``uniform_noise()``: the modality is replaced by uniform random noise on 0..255 (the paper's
  "replaced by random noise", Table I / II).
- ``gaussian_noise(variance)``: additive zero-mean Gaussian noise of ``variance`` on the 0..255
  scale, clipped (the paper's gate-under-noise experiment: 400, 450, 500).
- ``dead(value=-1, start=0)``: from step ``start`` on, a constant frame: the frame at ``start``
  frozen (``value=-1``) or every pixel ``value``.
- ``dropout(p=0.2, value=0)``: each step independently, with probability ``p``, a blank frame.
- ``occlusion(rate=0.05, length=10, size=0.4, value=0)``: bursts of ``length`` steps starting
  with probability ``rate`` per step, during which a random box of ``size`` times the image
  sides is painted ``value``.

- ``blackout(at=0.5, value=0)``: from the fraction ``at`` of the sequence on (0: from the
  first step, 0.5: mid-grasp), every pixel ``value`` (a camera that goes dark).
- ``contact_lost(at=0.5, sigma=0.25)``: from the fraction ``at`` on, the tactile image of a gel
  without contact: the frame at ``at`` low-passed (Gaussian, ``sigma`` times the shorter image
  side), so the smooth illumination and vignetting stay and the contact imprint is gone.
- ``defocus(sigma=2)``: Gaussian blur of ``sigma`` pixels on every frame (a defocused camera,
  a smeared gel).

Spec strings (CLI): ``"tactile:gaussian_noise(variance=400)"``, ``"camera:uniform_noise"``,
several joined by ``+``.

Every parameter has a valid range (:data:`PARAMETERS`, checked when a spec is made, so before
any work): probabilities and fractions in [0, 1], a variance in [0, 255**2], pixel values
integers in [0, 255], step counts integers bounded by ``max_steps`` (:mod:`common.bounds`),
blur widths positive and bounded. An unknown, missing, non-finite or out-of-range parameter is
one :class:`EvalError` naming the corruption, the parameter and its range; ``dropout(p=1e300)``
is refused, not run as ``p=1``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import zlib
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from eval.errors import EvalError
from eval.sequence import Sequence

Corrupt = Callable[..., np.ndarray]
MODALITIES = ("camera", "tactile")


def _uniform_noise(frames: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, 256, size=frames.shape, dtype=np.uint8)


def _gaussian_noise(frames: np.ndarray, rng: np.random.Generator, *, variance: float) -> np.ndarray:
    if variance < 0:
        raise EvalError(f"gaussian_noise: variance must be >= 0, got {variance}")
    if variance == 0:
        return frames.copy()
    noisy = frames.astype(np.float32) + rng.normal(0.0, np.sqrt(variance), frames.shape).astype(np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def _dead(frames: np.ndarray, rng: np.random.Generator, *, value: int = -1, start: int = 0) -> np.ndarray:
    out = frames.copy()
    start = int(np.clip(start, 0, len(frames)))
    if start < len(frames):
        out[start:] = frames[start] if value < 0 else np.uint8(np.clip(value, 0, 255))
    return out


def _dropout(frames: np.ndarray, rng: np.random.Generator, *, p: float = 0.2, value: int = 0) -> np.ndarray:
    out = frames.copy()
    out[rng.random(len(frames)) < p] = np.uint8(np.clip(value, 0, 255))
    return out


def _occlusion(frames: np.ndarray, rng: np.random.Generator, *, rate: float = 0.05,
               length: int = 10, size: float = 0.4, value: int = 0) -> np.ndarray:
    out = frames.copy()
    h, w = frames.shape[1:3]
    bh, bw = max(1, int(round(h * size))), max(1, int(round(w * size)))
    t = 0
    while t < len(frames):
        if rng.random() < rate:
            v0, u0 = rng.integers(0, h - bh + 1), rng.integers(0, w - bw + 1)
            out[t:t + length, v0:v0 + bh, u0:u0 + bw] = np.uint8(np.clip(value, 0, 255))
            t += length
        else:
            t += 1
    return out


def _at(frames: np.ndarray, at: float) -> int:
    if not 0.0 <= at <= 1.0:
        raise EvalError(f"corruption: 'at' is a fraction of the sequence in [0, 1], got {at}")
    return min(int(round(at * len(frames))), len(frames))


def _blackout(frames: np.ndarray, rng: np.random.Generator, *, at: float = 0.5, value: int = 0) -> np.ndarray:
    out = frames.copy()
    out[_at(frames, at):] = np.uint8(np.clip(value, 0, 255))
    return out


def _gauss(frames: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    if sigma <= 0:
        raise EvalError(f"corruption: blur sigma must be > 0, got {sigma}")
    return np.stack([cv2.GaussianBlur(f, (0, 0), float(sigma)) for f in frames]).reshape(frames.shape)


def _contact_lost(frames: np.ndarray, rng: np.random.Generator, *, at: float = 0.5,
                  sigma: float = 0.25) -> np.ndarray:
    out, t = frames.copy(), _at(frames, at)
    if t < len(frames):
        ref = frames[min(t, len(frames) - 1)][None]
        out[t:] = _gauss(ref, sigma * min(frames.shape[1:3]))[0]
    return out


def _defocus(frames: np.ndarray, rng: np.random.Generator, *, sigma: float = 2.0) -> np.ndarray:
    return _gauss(np.asarray(frames), sigma)


#: name -> function(frames, rng, **params)
CORRUPTIONS: dict[str, Corrupt] = {
    "uniform_noise": _uniform_noise,
    "gaussian_noise": _gaussian_noise,
    "dead": _dead,
    "dropout": _dropout,
    "occlusion": _occlusion,
    "blackout": _blackout,
    "contact_lost": _contact_lost,
    "defocus": _defocus,
}


@dataclass(frozen=True)
class Param:
    """Valid range of one corruption parameter: ``lo`` <= value <= ``hi`` (``lo`` excluded
    when ``open_lo``), an integer when ``integer``; ``hi`` a number or the name of a bound of
    :mod:`common.bounds` (read when checked, so ``INHAND_<NAME>`` raises it); ``required``: no
    default in the corruption's function."""

    lo: float
    hi: float | str
    what: str
    integer: bool = False
    open_lo: bool = False
    required: bool = False

    def upper(self) -> float:
        from common.bounds import limit

        return limit(self.hi) if isinstance(self.hi, str) else self.hi

    def expected(self) -> str:
        kind = "an integer" if self.integer else "a number"
        return f"{kind} in {'(' if self.open_lo else '['}{self.lo:g}, {self.upper():g}] ({self.what})"

    def holds(self, value: float) -> bool:
        if not math.isfinite(value) or (self.integer and value != int(value)):
            return False
        return (value > self.lo if self.open_lo else value >= self.lo) and value <= self.upper()


_PROB = Param(0.0, 1.0, "a probability")
_AT = Param(0.0, 1.0, "a fraction of the sequence")
_PIXEL = Param(0.0, 255.0, "a pixel value", integer=True)
#: kind -> parameter -> valid range (the functions' keywords; a test keeps the two equal)
PARAMETERS: dict[str, dict[str, Param]] = {
    "uniform_noise": {},
    # 255**2: a standard deviation of the whole 0..255 scale; more only saturates the clipping
    "gaussian_noise": {"variance": Param(0.0, 255.0 ** 2, "on the 0..255 scale", required=True)},
    "dead": {"value": Param(-1.0, 255.0, "a pixel value, -1: freeze the frame", integer=True),
             "start": Param(0.0, "max_steps", "a step", integer=True)},
    "dropout": {"p": _PROB, "value": _PIXEL},
    "occlusion": {"rate": _PROB, "length": Param(1.0, "max_steps", "steps", integer=True),
                  "size": Param(0.0, 1.0, "a fraction of the image sides", open_lo=True),
                  "value": _PIXEL},
    "blackout": {"at": _AT, "value": _PIXEL},
    # sigma x the shorter side: at 10 the low-passed frame is uniform on any aspect ratio
    "contact_lost": {"at": _AT, "sigma": Param(0.0, 10.0, "times the shorter image side",
                                               open_lo=True)},
    # cv2's kernel grows as ~6 sigma taps; 256 px already blurs a 4096-px frame to its mean
    "defocus": {"sigma": Param(0.0, 256.0, "pixels", open_lo=True)},
}


def check_params(kind: str, params: Mapping[str, float], *, where: str) -> None:
    """Refuse a parameter of ``kind`` that is unknown, missing, non-finite or out of its range
    (:data:`PARAMETERS`), with one line naming ``where`` (the spec), the parameter and the range."""
    table = PARAMETERS[kind]
    for key, value in params.items():
        if key not in table:
            takes = ", ".join(table) or "no parameters"
            raise EvalError(f"corruption {where}: unknown parameter {key!r} ({kind} takes {takes})")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise EvalError(f"corruption {where}: parameter {key}={value!r} is not a number, "
                            f"expected {table[key].expected()}")
        if not table[key].holds(float(value)):
            raise EvalError(f"corruption {where}: parameter {key}={float(value):g} is out of range, "
                            f"expected {table[key].expected()}")
    for key, param in table.items():
        if param.required and key not in params:
            raise EvalError(f"corruption {where}: parameter {key} is required, expected "
                            f"{param.expected()}")


@dataclass(frozen=True)
class CorruptionSpec:
    """One corruption of one modality: ``kind`` in :data:`CORRUPTIONS` with ``params``."""

    modality: str
    kind: str
    params: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.modality not in MODALITIES:
            raise EvalError(f"corruption: modality must be one of {MODALITIES}, got {self.modality!r}")
        if self.kind not in CORRUPTIONS:
            raise EvalError(f"corruption: unknown kind {self.kind!r} (known: {sorted(CORRUPTIONS)})")
        object.__setattr__(self, "params", dict(self.params))
        check_params(self.kind, self.params, where=f"{self.modality}:{self.kind}")

    def label(self) -> str:
        args = ",".join(f"{k}={v:g}" for k, v in sorted(self.params.items()))
        return f"{self.modality}:{self.kind}" + (f"({args})" if args else "")

    def apply(self, frames: np.ndarray, *, rng: np.random.Generator) -> np.ndarray:
        """Corrupted copy of ``frames`` (T, H, W[, C]) uint8."""
        try:
            return CORRUPTIONS[self.kind](np.asarray(frames), rng, **_int_params(self))
        except TypeError as exc:
            raise EvalError(f"corruption {self.label()}: bad parameters ({exc})") from None


_SPEC = re.compile(r"^\s*(\w+)\s*:\s*(\w+)\s*(?:\((.*)\))?\s*$")


def parse(text: str) -> tuple[CorruptionSpec, ...]:
    """Specs from ``"tactile:gaussian_noise(variance=400)+camera:dropout(p=0.1)"``; "" -> ()."""
    specs = []
    for part in filter(None, (p.strip() for p in text.split("+"))):
        m = _SPEC.match(part)
        if not m:
            raise EvalError(f"corruption {part!r}: expected MODALITY:KIND or MODALITY:KIND(k=v,...)")
        params = {}
        for kv in filter(None, (s.strip() for s in (m.group(3) or "").split(","))):
            key, sep, val = kv.partition("=")
            try:
                if not sep:
                    raise ValueError(kv)
                params[key.strip()] = float(val)
            except ValueError:
                raise EvalError(f"corruption {part!r}: parameter {kv!r} is not k=number") from None
        specs.append(CorruptionSpec(m.group(1), m.group(2), params))
    return tuple(specs)


def _int_params(spec: CorruptionSpec) -> dict[str, float]:
    # length/start/value are step or pixel counts; CLI parsing gives floats
    return {k: (int(v) if k in ("length", "start", "value") else v) for k, v in spec.params.items()}


def corrupt_sequence(seq: Sequence, specs: tuple[CorruptionSpec, ...], *, seed: int = 0) -> Sequence:
    """A copy of ``seq`` with each spec applied to its modality; ``()`` returns ``seq`` itself."""
    if not specs:
        return seq
    arrays = {"camera": seq.camera, "tactile": seq.tactile}
    for spec in specs:
        if arrays[spec.modality] is None:
            raise EvalError(f"{seq.name}: corruption {spec.label()} needs {spec.modality} frames, "
                            "the sequence has none")
        key = zlib.crc32(f"{seq.name}|{spec.label()}".encode())
        rng = np.random.default_rng([int(seed), key])
        arrays[spec.modality] = spec.apply(arrays[spec.modality], rng=rng)
    meta = dict(seq.meta)
    meta["corruption"] = [s.label() for s in specs]
    return dataclasses.replace(seq, camera=arrays["camera"], tactile=arrays["tactile"], meta=meta)


#: The paper's conditions (Table I / II): the named modality replaced by uniform random noise.
CONDITIONS: dict[str, tuple[CorruptionSpec, ...]] = {
    "normal": (),
    "no_image": (CorruptionSpec("camera", "uniform_noise"),),
    "no_tactile": (CorruptionSpec("tactile", "uniform_noise"),),
}


def tactile_noise(variance: float) -> tuple[CorruptionSpec, ...]:
    """The gate-under-noise condition: Gaussian noise of ``variance`` (0..255 scale) on tactile."""
    return (CorruptionSpec("tactile", "gaussian_noise", {"variance": float(variance)}),) if variance else ()
