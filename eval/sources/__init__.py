"""Streaming sources: what ``inhand track`` reads, one synchronised frame at a time.

A :class:`Source` is one grasp: an iterable of :class:`Frame` records plus the sequence's
header (stamps, gripper poses, ground truth, pre-grasp prior and ``meta``, whose ``sensor``
section configures the estimators). A :class:`Recording` is a set of grasps by name; the
sequence store (:class:`eval.store.Dataset`, through :class:`StoreRecording`) and a ROS bag
(:class:`eval.sources.bag.BagRecording`, no HDF5 in between) are the two implementations.
The tracker loop (:func:`eval.offline.track_sequence`) is then ``for frame in source:
tracker.step(...)`` whatever the input, as kiss-icp's ``dataset[idx] -> register_frame``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Protocol

import numpy as np

from eval.sequence import Sequence


@dataclass(frozen=True)
class Frame:
    """One synchronised step ``index`` of a grasp.

    stamp: s (the header's ``stamps[index]``); camera: (H, W) uint8 or None; tactile:
    (H, W) or (H, W, C) uint8 or None; gripper_pose: (3,) float64 mm/mm/rad (``H_R_Gt``) or None.
    """

    index: int
    stamp: float
    camera: np.ndarray | None
    tactile: np.ndarray | None
    gripper_pose: np.ndarray | None


class Source(Protocol):
    """One grasp, streamed: iterating yields its ``length`` frames in order (each iteration
    starts again at frame 0). The header fields are those of :class:`eval.sequence.Sequence`."""

    name: str
    stamps: np.ndarray
    gripper_poses: np.ndarray | None
    ground_truth: np.ndarray | None
    pregrasp_pose: np.ndarray
    pregrasp_cov: np.ndarray
    meta: Mapping[str, Any]

    @property
    def length(self) -> int: ...

    def __iter__(self) -> Iterator[Frame]: ...


class Recording(Protocol):
    """Grasps by name: ``load(name)`` gives a :class:`Source`; ``notes`` are reading warnings."""

    root: Path
    notes: tuple[str, ...]

    @property
    def names(self) -> list[str]: ...

    def split(self, split: str) -> list[str]: ...

    def length(self, name: str) -> int: ...

    def meta(self, name: str) -> dict[str, Any]: ...

    def load(self, name: str) -> Source: ...


def sequence_frames(seq: Sequence) -> Iterator[Frame]:
    """The frames of an in-memory :class:`Sequence` (views into its arrays, no copies)."""
    g = None if seq.gripper_poses is None else np.asarray(seq.gripper_poses, np.float64)
    for t in range(seq.length):
        yield Frame(t, float(seq.stamps[t]), None if seq.camera is None else seq.camera[t],
                    None if seq.tactile is None else seq.tactile[t], None if g is None else g[t])


@dataclass(frozen=True)
class StreamedGrasp:
    """A :class:`Source` from a header :class:`Sequence` (its frame arrays may be None) and a
    function that opens a fresh frame iterator."""

    header: Sequence
    open_frames: Callable[[], Iterator[Frame]]

    name = property(lambda self: self.header.name)
    stamps = property(lambda self: self.header.stamps)
    gripper_poses = property(lambda self: self.header.gripper_poses)
    ground_truth = property(lambda self: self.header.ground_truth)
    pregrasp_pose = property(lambda self: self.header.pregrasp_pose)
    pregrasp_cov = property(lambda self: self.header.pregrasp_cov)
    meta = property(lambda self: self.header.meta)
    length = property(lambda self: self.header.length)

    def __iter__(self) -> Iterator[Frame]:
        return self.open_frames()


def as_source(seq: Sequence | Source) -> Source:
    """``seq`` as a :class:`Source` (a Sequence is wrapped; a Source is returned as is)."""
    if isinstance(seq, Sequence):
        return StreamedGrasp(seq, lambda: sequence_frames(seq))
    return seq


class StoreRecording:
    """The sequence store as a :class:`Recording`. A stored grasp is read whole when it is
    loaded (checksum and values checked by :meth:`eval.store.Dataset.load`): the store holds
    datasets of bounded grasps; long recordings stream from their bag."""

    notes: tuple[str, ...] = ()

    def __init__(self, dataset: Any):
        self.dataset, self.root = dataset, dataset.root

    @property
    def names(self) -> list[str]:
        return self.dataset.names

    def split(self, split: str) -> list[str]:
        return self.dataset.split(split)

    def length(self, name: str) -> int:
        return self.dataset.length(name)

    def meta(self, name: str) -> dict[str, Any]:
        return self.dataset.meta(name)

    def load(self, name: str) -> Source:
        return as_source(self.dataset.load(name))


def is_bag(path: Path) -> bool:
    """A ROS 1 ``.bag`` file or a ROS 2 bag directory (``metadata.yaml``; sqlite3 or mcap)."""
    path = Path(path)
    return (path.is_file() and path.suffix == ".bag") or (path / "metadata.yaml").is_file()


def open_recording(path: Path, *, mapping: Path | None = None, progress: bool = False) -> Recording:
    """A bag (read with the mapping file ``mapping``, or the default mapping) or a store."""
    path = Path(path)
    if is_bag(path):
        from eval.importers.mapping import load_mapping
        from eval.sources.bag import BagRecording

        return BagRecording.open(path, load_mapping(mapping), progress=progress)
    from eval.store import Dataset

    return StoreRecording(Dataset.open(path))
