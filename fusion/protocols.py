"""The small interfaces every estimator and tracker implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import FrozenSet, Protocol, runtime_checkable

import numpy as np

from fusion.types import Measurement


@dataclass(frozen=True)
class Frame:
    """One synchronised step of sensor data.

    index: step index in the sequence (0 = grasp contact). stamp: seconds.
    camera: (H, W) uint8 grayscale or None. tactile: (H, W) or (H, W, C) uint8 or None.
    """

    index: int
    stamp: float
    camera: np.ndarray | None = None
    tactile: np.ndarray | None = None


@runtime_checkable
class Estimator(Protocol):
    """Turns frames into relative-pose ``Measurement``s.

    ``reset`` starts a grasp at ``first_frame``; ``update`` returns a measurement from an
    earlier step (the previous frame or a keyframe) to ``frame.index``, or None when it has
    nothing trustworthy to say. ``inputs`` names what it reads: ``{"camera"}``,
    ``{"tactile"}`` or both. Optional attribute ``contact_bound`` (default False): True for an
    estimator that measures the sensor's surface (printed gel markers), which moves with the
    object only while the contact sticks (:mod:`fusion.hypotheses`).
    """

    name: str
    inputs: FrozenSet[str]

    def reset(self, *, first_frame: Frame) -> None: ...

    def update(self, *, frame: Frame) -> Measurement | None: ...
