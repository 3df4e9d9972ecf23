"""A ROS bag (ROS 1 ``.bag``, ROS 2 sqlite3 or mcap) streamed as a :class:`~eval.sources.Recording`.

Two passes, no HDF5. Pass 1 (:meth:`BagRecording.open`) is the importer's own reading
(:func:`eval.importers.rosbag.read_bag`) with an image collector that keeps the stamp and the
bag time of each image message but no pixels; the importer's synchronisation
(:func:`eval.importers.rosbag.build_sequences`) then picks, per grasp and step, the camera and
tactile message of that step: the choice the import makes, because it is the same code. Pass 2
(once per grasp, when its frames are iterated) reads only that grasp's time range of the two
image topics, decodes only the picked messages (:func:`eval.importers.rosbag_decode.decode_frame`,
the importer's decoding) and yields a step as soon as its camera and tactile frames are in; a
frame is dropped once no later step needs it, so memory is bounded by the sync tolerance and
not by the grasp length (``bench/track_memory.py``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from eval.importers import rosbag as rb
from eval.importers import rosbag_decode as rd
from eval.importers import rosbag_streams as rs
from eval.sequence import Sequence
from eval.sources import Frame, Source, StreamedGrasp

ROLES = ("camera", "tactile")


@dataclass(frozen=True)
class StampStream(rs.ImageStream):
    """An image stream without pixels: ``frames`` (N,) int64 are message ordinals in stamp
    order; ``bag_ns`` (M,) int64 the bag time of message ordinal ``k`` (M >= N: duplicates)."""

    bag_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


class StampCollector(rs.ImageCollector):
    """Pass 1's image collector: the importer's grasp-window filter and stamps, no pixels
    (one message is decoded for the recorded frame size that ``meta["sensor"]`` needs)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.bag_ns: list[int] = []

    def add(self, msg: Any, msgtype: str, t_ns: int) -> None:
        if self.windows is not None and not np.any((self.windows[:, 0] <= t_ns) & (t_ns <= self.windows[:, 1])):
            return
        if self.raw_shape is None:
            self.raw_shape = rd.decode_frame(msg, msgtype, size=self.size, channels=self.channels)[1]
        self.stamps.append(rs.stamp_ns(msg, t_ns, self.stamp_source))
        self.bag_ns.append(int(t_ns))

    def finish(self) -> tuple[StampStream, list[str]]:
        stamps = np.asarray(self.stamps, np.int64)
        if not stamps.size:
            return StampStream(stamps, stamps, ()), []
        idx, notes = rs.clean_order(stamps)
        return StampStream(stamps[idx], idx.astype(np.int64), tuple(self.raw_shape or ()),
                           np.asarray(self.bag_ns, np.int64)), notes


def _header(name: str, steps: dict[str, np.ndarray], streams: Any, mapping: Any, **kwargs: Any
            ) -> tuple[Sequence, dict[str, list[int]]]:
    """The importer's Sequence of one grasp without its frames, and the message ordinals
    (T,) of each step's camera and tactile frame (``build_sequences``' ``make`` hook)."""
    picks = {role: np.asarray(steps[role], np.int64).tolist() for role in ROLES}
    frameless = {**steps, "camera": None, "tactile": None}
    return rs.make_sequence(name, frameless, streams, mapping, **kwargs), picks


class BagRecording:
    """The grasps of one bag, streamed (see the module docstring). ``notes``: the importer's
    warnings; ``dropped``: camera steps without a tactile frame or pose in the tolerance."""

    def __init__(self, bag: Path, streams: rb.BagStreams, grasps: dict[str, Any],
                 notes: list[str], dropped: int):
        self.root, self.streams, self.grasps = bag, streams, grasps
        self.mapping = streams.mapping
        self.notes, self.dropped = tuple(notes), dropped

    @classmethod
    def open(cls, bag: Path | str, mapping: Any, *, progress: bool = False) -> "BagRecording":
        """Pass 1: stamps, poses, grasp windows and calibration of ``bag``; no pixels kept."""
        bag = Path(bag)
        streams = rb.read_bag(bag, mapping, progress=progress, images=StampCollector)
        made, dropped, notes = rb.build_sequences(streams, mapping, name=rb._safe_name(bag), make=_header)
        if not made:
            raise rb.BagImportError(f"{bag}: no grasp has two or more synchronised steps "
                                    f"({'; '.join(notes[-3:]) or 'no frames'})")
        return cls(bag, streams, {seq.name: (seq, picks) for seq, picks in made}, notes, dropped)

    @property
    def names(self) -> list[str]:
        return list(self.grasps)

    def split(self, split: str) -> list[str]:
        if split != "all":
            raise rb.BagImportError(f"{self.root}: a bag has the one split 'all', not {split!r}")
        return self.names

    def length(self, name: str) -> int:
        return self.grasps[name][0].length

    def meta(self, name: str) -> dict[str, Any]:
        return dict(self.grasps[name][0].meta)

    def load(self, name: str) -> Source:
        if name not in self.grasps:
            raise rb.BagImportError(f"{self.root}: no grasp {name!r} (grasps: {', '.join(self.grasps)})")
        return StreamedGrasp(self.grasps[name][0], lambda: self._frames(name))

    def _frames(self, name: str) -> Iterator[Frame]:
        """Pass 2 for grasp ``name``: its frames in order, each decoded once."""
        header, picks = self.grasps[name]
        uses = {role: Counter(picks[role]) for role in ROLES}  # later steps that need a message
        buf: dict[str, dict[int, np.ndarray]] = {role: {} for role in ROLES}
        t = 0
        for role, ordinal, msg, msgtype in self._messages(picks):
            if ordinal in buf[role]:
                continue
            buf[role][ordinal] = self._decode(role, msg, msgtype, ordinal)
            while t < header.length and all(picks[r][t] in buf[r] for r in ROLES):
                frames = {}
                for r in ROLES:  # a frame that a later step reuses is handed on as a copy, as the
                    uses[r][picks[r][t]] -= 1  # store's arrays are, so no step sees another's edits
                    keep = uses[r][picks[r][t]] > 0
                    frames[r] = buf[r][picks[r][t]].copy() if keep else buf[r].pop(picks[r][t])
                yield Frame(t, float(header.stamps[t]), frames["camera"], frames["tactile"],
                            np.asarray(header.gripper_poses[t]))
                t += 1
        if t < header.length:
            raise rb.BagImportError(f"{self.root}: grasp {name}: step {t} of {header.length} not found "
                                    f"on the second reading (was the bag changed meanwhile?)")

    def _decode(self, role: str, msg: Any, msgtype: str, ordinal: int) -> np.ndarray:
        m, stream = self.mapping, getattr(self.streams, role)
        size, channels = (m.camera_size, 1) if role == "camera" else (m.tactile_size, m.tactile_channels)
        where = f"{self.root}: {role} topic {getattr(m, f'{role}_topic')!r}: message {ordinal}"
        try:
            frame, shape = rd.decode_frame(msg, msgtype, size=size, channels=channels)
        except rs.StreamError as exc:
            raise rb.BagImportError(f"{where}: {exc}") from None
        if tuple(shape[:2]) != tuple(stream.raw_shape[:2]):
            raise rb.BagImportError(f"{where} is {shape[0]}x{shape[1]} px, earlier ones "
                                    f"{stream.raw_shape[0]}x{stream.raw_shape[1]}")
        return frame

    def _messages(self, picks: dict[str, list[int]]) -> Iterator[tuple[str, int, Any, str]]:
        """(role, ordinal, message, type) of the picked image messages, in bag order; only
        the picks' bag-time range is read and only picked messages are deserialised."""
        times = {role: getattr(self.streams, role).bag_ns for role in ROLES}
        lo = min(int(times[r][picks[r]].min()) for r in ROLES)
        hi = max(int(times[r][picks[r]].max()) for r in ROLES)
        wanted: dict[str, dict[int, list[int]]] = {r: {} for r in ROLES}  # bag time -> ordinals there
        for r in ROLES:
            for k in np.flatnonzero((times[r] >= lo) & (times[r] <= hi)).tolist():
                wanted[r].setdefault(int(times[r][k]), []).append(k)
        needed = {r: set(picks[r]) for r in ROLES}
        reader = rb._rosbags()(rb._reader_paths(self.root))
        reader.open()
        try:
            roles = {id(c): r for r in ROLES for c in rb._connections(
                reader, self.root, getattr(self.mapping, f"{r}_topic"), rb.IMAGE_TYPES, r)}
            seen: dict[str, Counter] = {r: Counter() for r in ROLES}
            conns = [c for c in reader.connections if id(c) in roles]
            for conn, t_ns, raw in reader.messages(connections=conns, start=lo, stop=hi + 1):
                r = roles[id(conn)]
                ords, k = wanted[r].get(int(t_ns), ()), seen[r][int(t_ns)]
                seen[r][int(t_ns)] += 1
                if k < len(ords) and ords[k] in needed[r]:
                    yield r, ords[k], reader.deserialize(raw, conn.msgtype), conn.msgtype
        except rb._read_errors() as exc:
            raise rb.BagImportError(f"{self.root}: corrupt or truncated bag on the second reading "
                                    f"({type(exc).__name__}: {exc})") from None
        finally:
            reader.close()
