"""Training data for DGML: a uint8 in-memory frame cache of one split and a window sampler.

``dgml`` reads no datasets: :func:`eval.pipelines.train_data.load_split` fills a
:class:`FrameCache` from the sequence store through :func:`prepare_frames` (the shared
``common.preprocess`` resize / grayscale), and everything here works on those arrays.

Frames are cached as uint8 at the preset's input size (resized at load time when the stored
frames are larger), so sampling a batch is array indexing and data loading is never the
bottleneck: a paper-size training split is ~1-2 GB, a half-size one a quarter of that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.preprocess import resize, to_gray
from dgml.errors import DGMLError
from fusion import se2


@dataclass(frozen=True)
class FrameCache:
    """One split in memory. camera[i]: (T_i, H, W) uint8; tactile[i]: (T_i, H', W') uint8;
    ground_truth[i]: (T_i, 3) float64 mm/mm/rad (pose change since grasp start)."""

    names: tuple[str, ...]
    camera: tuple[np.ndarray, ...]
    tactile: tuple[np.ndarray, ...]
    ground_truth: tuple[np.ndarray, ...]

    @property
    def lengths(self) -> np.ndarray:
        return np.array([g.shape[0] for g in self.ground_truth], dtype=np.int64)

    @property
    def frames(self) -> int:
        return int(self.lengths.sum())


def prepare_frames(frames: np.ndarray, hw: tuple[int, int], where: str) -> np.ndarray:
    """Stored frames (T, H, W[, C]) uint8 -> (T, *hw) uint8 gray at the network's input size
    (the training loader and every inference path use this, so inputs match)."""
    frames = to_gray(np.asarray(frames))  # (T, H, W[, C]) -> (T, H, W); paper: one channel
    if frames.ndim == 4:
        frames = frames.mean(axis=-1).astype(np.uint8)
    if frames.ndim != 3:
        raise DGMLError(f"{where}: expected (T, H, W[, C]) uint8 frames, got {frames.shape}")
    return np.ascontiguousarray(resize(frames, hw))


def evenly_spaced(names: list[str], limit: int | None) -> list[str]:
    """At most ``limit`` of ``names``, evenly spaced and in order (deterministic); all if None."""
    if limit is None or len(names) <= limit:
        return list(names)
    keep = np.linspace(0, len(names) - 1, limit).round().astype(int)
    return [names[i] for i in sorted(set(keep))]


def fit_input_norm(cache: FrameCache) -> tuple[tuple[float, float], tuple[float, float]]:
    """Mean and std (0..255) of camera and tactile pixels: ((m_cam, m_tac), (s_cam, s_tac))."""
    stats = []
    for frames in (cache.camera, cache.tactile):
        n = sum(f.size for f in frames)
        s1 = sum(float(f.sum(dtype=np.float64)) for f in frames)
        s2 = sum(float(np.square(f, dtype=np.float64).sum()) for f in frames)
        mean = s1 / n
        stats.append((mean, float(np.sqrt(max(s2 / n - mean * mean, 1e-6)))))
    return (stats[0][0], stats[1][0]), (stats[0][1], stats[1][1])


def targets(gt: np.ndarray, start: int, length: int) -> np.ndarray:
    """Pose change of steps ``start .. start+length-1`` since step ``start``: (L, 3)
    = ``se2.between(gt[start], gt[t])`` (for ``start = 0`` this is the paper's target)."""
    return se2.between(gt[start], gt[start:start + length])


def fit_target_scale(cache: FrameCache, *, mode: str, window: int) -> tuple[float, float, float]:
    """Per-channel RMS of the training targets (mm, mm, rad), so the loss weighs mm and rad
    alike; windows start at every 5th step in ``windowed`` mode."""
    chunks = []
    for gt in cache.ground_truth:
        starts = range(0, max(len(gt) - window, 0) + 1, 5) if mode == "windowed" else [0]
        length = window if mode == "windowed" else len(gt)
        chunks += [targets(gt, s, length) for s in starts]
    rms = np.sqrt(np.mean(np.square(np.concatenate(chunks)), axis=0))
    return tuple(float(max(v, 1e-3)) for v in rms)


@dataclass(frozen=True)
class Batch:
    """camera (B, L, H, W) u8, tactile (B, L, H', W') u8, target (B, L, 3) float32, mask (B, L);
    with corruption augmentation, the gate's target alpha and its weight (B, L) float32."""

    camera: np.ndarray
    tactile: np.ndarray
    target: np.ndarray
    mask: np.ndarray
    gate_target: np.ndarray | None = None
    gate_weight: np.ndarray | None = None


def sample_batch(cache: FrameCache, rng: np.random.Generator, *, batch: int, length: int,
                 mode: str, modality_dropout: float = 0.0, corruption=None) -> Batch:
    """Random training windows. ``windowed``: ``length``-step windows at uniform random starts;
    ``paper``: the first ``length`` steps of random sequences (the target is the change since
    the grasp start), zero-padded and masked where a sequence is shorter.

    ``modality_dropout`` p: with probability p a window's camera or tactile frames (50/50) are
    replaced by uniform noise (an extension; the paper trains on complete data only).
    ``corruption``: a :class:`dgml.augment.CorruptionAugment` (another extension): one
    modality of a window corrupted by a trained family, with the gate targets it implies."""
    lengths = cache.lengths
    seqs = rng.integers(0, len(lengths), size=batch)
    cam = np.zeros((batch, length) + cache.camera[0].shape[1:], np.uint8)
    tac = np.zeros((batch, length) + cache.tactile[0].shape[1:], np.uint8)
    tgt = np.zeros((batch, length, 3), np.float32)
    mask = np.zeros((batch, length), np.float32)
    gate = np.zeros((2, batch, length), np.float32) if corruption is not None else None
    for b, s in enumerate(seqs):
        n = min(length, int(lengths[s]))
        start = int(rng.integers(0, lengths[s] - n + 1)) if mode == "windowed" else 0
        cam[b, :n] = cache.camera[s][start:start + n]
        tac[b, :n] = cache.tactile[s][start:start + n]
        tgt[b, :n] = targets(cache.ground_truth[s], start, n)
        mask[b, :n] = 1.0
        if modality_dropout > 0 and rng.random() < modality_dropout:
            victim = cam if rng.random() < 0.5 else tac
            victim[b, :n] = rng.integers(0, 256, size=victim[b, :n].shape, dtype=np.uint8)
        if corruption is not None:
            from dgml.augment import augment_window, gate_targets

            gate[:, b] = gate_targets(augment_window(cam[b], tac[b], n, corruption, rng), length)
    return Batch(cam, tac, tgt, mask, *(gate if gate is not None else (None, None)))
