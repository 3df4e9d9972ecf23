"""Corruption augmentation for DGML training (an extension; the paper trains on clean data only).

The paper's gate (Eq. 1) has no teaching signal of its own: it learns whatever weighting lowers
the pose loss on complete data, so a modality that fails at test time (noise, blackout) is not
down-weighted unless the network has seen such failures. Here a training window's camera or
tactile frames (one modality, 50/50) are corrupted with probability ``p`` by one of the
families below, from an onset inside the window (a failure starting mid-grasp) or from its first
step; the pose target stays the true motion, so the network must read it from the other
modality. :func:`gate_targets` gives the gate's optional teaching signal (alpha -> 0 where the
image is corrupted, -> 1 where the tactile is), used by ``TrainConfig.gate_supervision``.

Families (frames ``(L, H, W) uint8`` at the network's input size, 0..255):

- ``uniform_noise``: replaced by uniform noise on 0..255 (the paper's "replaced by noise");
- ``gaussian_noise``: additive Gaussian noise, variance log-uniform in 100..3000, clipped;
- ``blackout``: a constant frame (0, or a random grey level 0..64);
- ``blur``: separable Gaussian blur, sigma 1.5..3 px (texture gone, shape kept);
- ``freeze``: the last frame before the onset repeated (a stalled driver: no motion signal);
- ``occlusion``: a box of 0.3..0.6 of each side painted 0 or 255.

One family (default ``uniform_noise``) is held out of training, so evaluating with it tests
generalisation to an unseen failure rather than recall of a trained one. No ``eval`` import:
this module works on arrays only (``dgml`` never imports ``eval``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dgml.errors import DGMLError

FAMILIES = ("uniform_noise", "gaussian_noise", "blackout", "blur", "freeze", "occlusion")
DEFAULT_HOLDOUT = "uniform_noise"
CAMERA, TACTILE = 0, 1
#: Gate supervision weight per family: partial failures (blur, occlusion) leave some
#: information, so the gate is pushed towards the other modality with half the weight.
GATE_WEIGHT = {"uniform_noise": 1.0, "gaussian_noise": 1.0, "blackout": 1.0, "freeze": 1.0,
               "blur": 0.5, "occlusion": 0.5}


def parse_holdout(text: str) -> tuple[str, ...]:
    """``"uniform_noise,blur"`` -> the held-out families; ``""`` -> none. Unknown names are an
    error naming the option and the known families."""
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [n for n in names if n not in FAMILIES]
    if bad:
        raise DGMLError(f"--corrupt-holdout: unknown corruption famil{'ies' if len(bad) > 1 else 'y'}"
                        f" {bad}; expected a comma-separated subset of {list(FAMILIES)}")
    return names


@dataclass(frozen=True)
class CorruptionAugment:
    """Probability ``p`` per window of corrupting one modality with a trained family."""

    p: float = 0.5
    holdout: tuple[str, ...] = (DEFAULT_HOLDOUT,)
    onset_p: float = 0.5  # probability that the failure starts inside the window, not at step 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.p <= 1.0:
            raise DGMLError(f"--corrupt-augment: expected a probability in [0, 1], got {self.p}")
        parse_holdout(",".join(self.holdout))
        if not self.families:
            raise DGMLError("--corrupt-holdout: holds out every family; none left to train on")

    @classmethod
    def from_options(cls, p: float, holdout: str) -> "CorruptionAugment | None":
        """None when ``p`` is 0 (no augmentation), else the augmenter."""
        return None if p <= 0 else cls(p=p, holdout=parse_holdout(holdout))

    @property
    def families(self) -> tuple[str, ...]:
        return tuple(f for f in FAMILIES if f not in self.holdout)


def _blur(frames: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of (L, H, W) frames with edge padding, float32 out."""
    r = max(1, int(np.ceil(2.5 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    x = frames.astype(np.float32)
    for axis in (1, 2):
        pad = [(0, 0)] * 3
        pad[axis] = (r, r)
        xp = np.pad(x, pad, mode="edge")
        n = x.shape[axis]
        x = sum(w * np.take(xp, np.arange(i, i + n), axis=axis) for i, w in enumerate(k))
    return x


def corrupt_frames(frames: np.ndarray, family: str, rng: np.random.Generator) -> np.ndarray:
    """A corrupted copy of ``frames`` (n, H, W) uint8 by ``family`` (parameters drawn from
    ``rng``); the whole span is corrupted (callers pass the part after the onset)."""
    if family not in FAMILIES:
        raise DGMLError(f"corruption family {family!r}: expected one of {list(FAMILIES)}")
    f = np.asarray(frames)
    if family == "uniform_noise":
        return rng.integers(0, 256, size=f.shape, dtype=np.uint8)
    if family == "gaussian_noise":
        std = np.sqrt(np.exp(rng.uniform(np.log(100.0), np.log(3000.0))))
        noisy = f.astype(np.float32) + rng.normal(0.0, std, f.shape).astype(np.float32)
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    if family == "blackout":
        value = 0 if rng.random() < 0.5 else int(rng.integers(0, 65))
        return np.full_like(f, value)
    if family == "blur":
        return np.clip(np.rint(_blur(f, float(rng.uniform(1.5, 3.0)))), 0, 255).astype(np.uint8)
    if family == "freeze":
        return np.repeat(f[:1], len(f), axis=0)
    out = f.copy()  # occlusion
    h, w = f.shape[1:3]
    bh, bw = (max(1, int(round(s * rng.uniform(0.3, 0.6)))) for s in (h, w))
    v0, u0 = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
    out[:, v0:v0 + bh, u0:u0 + bw] = 0 if rng.random() < 0.5 else 255
    return out


@dataclass(frozen=True)
class Applied:
    """What :func:`augment_window` did: ``modality`` CAMERA / TACTILE (None: window clean),
    ``family``, and ``onset``, the first corrupted step."""

    modality: int | None = None
    family: str | None = None
    onset: int = 0


def augment_window(camera: np.ndarray, tactile: np.ndarray, n: int, aug: CorruptionAugment,
                   rng: np.random.Generator) -> Applied:
    """Corrupt, in place, the first ``n`` steps of one window's camera (L, H, W) or tactile
    (L, H', W') uint8 frames with probability ``aug.p``; returns what was done."""
    if n <= 0 or rng.random() >= aug.p:
        return Applied()
    modality = CAMERA if rng.random() < 0.5 else TACTILE
    family = aug.families[int(rng.integers(0, len(aug.families)))]
    onset = int(rng.integers(1, n)) if n > 1 and rng.random() < aug.onset_p else 0
    victim = camera if modality == CAMERA else tactile
    # a freeze repeats the last frame delivered before the onset (a stalled driver)
    first = onset - 1 if family == "freeze" and onset > 0 else onset
    victim[first:n] = corrupt_frames(victim[first:n], family, rng)
    return Applied(modality, family, onset)


def gate_targets(applied: Applied, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Gate teaching signal of one window: target alpha (L,) float32 (0 where the image is
    corrupted, 1 where the tactile is) and its weight (L,) float32 (0 on clean steps: the gate is
    free there, as in the paper)."""
    target, weight = np.zeros(length, np.float32), np.zeros(length, np.float32)
    if applied.modality is not None:
        target[applied.onset:] = 0.0 if applied.modality == CAMERA else 1.0
        weight[applied.onset:] = GATE_WEIGHT[applied.family]
    return target, weight
