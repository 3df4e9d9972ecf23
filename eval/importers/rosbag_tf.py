"""TF chains for the bag importer: quaternions, 4x4 transforms, planar pose of a frame chain.

ROS positions are metres; the planar result is (x mm, y mm, yaw rad), the yaw taken from the
composed rotation. Problems raise :class:`ChainError`.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class ChainError(ValueError):
    """A TF tree is inconsistent or has no chain between the requested frames."""


def yaw_from_quaternion(x: Any, y: Any, z: Any, w: Any) -> np.ndarray:
    """Rotation about z (rad) of unit quaternions (any shape): ``atan2(2(wz+xy), 1-2(y²+z²))``."""
    x, y, z, w = (np.asarray(v, dtype=np.float64) for v in (x, y, z, w))
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def transform_matrix(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N, 3) translations and (N, 4) unit quaternions (x, y, z, w) -> (N, 4, 4) transforms."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    m = np.zeros((len(q), 4, 4))
    m[:, 0] = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y), t[:, 0]], -1)
    m[:, 1] = np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x), t[:, 1]], -1)
    m[:, 2] = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), t[:, 2]], -1)
    m[:, 3, 3] = 1.0
    return m


def _ancestors(frame: str, parent_of: dict[str, str]) -> list[str]:
    chain = [frame]
    while chain[-1] in parent_of and len(chain) <= len(parent_of):
        chain.append(parent_of[chain[-1]])
    return chain


def _edge_at(samples: list, at_ns: np.ndarray, tol_ns: int, static: bool
             ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) transforms of one TF edge nearest to ``at_ns`` and a validity mask."""
    samples = sorted(samples, key=lambda s: s[0])
    ns = np.array([s[0] for s in samples], dtype=np.int64)
    mats = transform_matrix(np.array([s[1] for s in samples], float), np.array([s[2] for s in samples], float))
    if static:
        return np.broadcast_to(mats[-1], (len(at_ns), 4, 4)), np.ones(len(at_ns), bool)
    j = np.clip(np.searchsorted(ns, at_ns), 1, max(len(ns) - 1, 1)) if len(ns) > 1 else np.zeros(len(at_ns), int)
    if len(ns) > 1:
        j = np.where(np.abs(ns[j - 1] - at_ns) <= np.abs(ns[j] - at_ns), j - 1, j)
    return mats[j], np.abs(ns[j] - at_ns) <= tol_ns


def tf_chain(edges: dict, static: set, frames: tuple[str, str], tolerance_s: float
             ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Planar poses of ``child`` in ``parent`` over time from TF edges (ns, (N, 3), notes)."""
    parent, child = frames
    parent_of: dict[str, str] = {}
    for p, c in edges:
        if parent_of.setdefault(c, p) != p:
            raise ChainError(f"frame {c!r} has two parents ({parent_of[c]!r}, {p!r})")
    up_p, up_c = _ancestors(parent, parent_of), _ancestors(child, parent_of)
    common = next((f for f in up_c if f in up_p), None)
    if common is None:
        known = ", ".join(sorted({f for e in edges for f in e}))
        raise ChainError(f"no TF chain between {parent!r} and {child!r} (frames: {known})")
    chain_p = [(parent_of[f], f) for f in up_p[: up_p.index(common)]]
    chain_c = [(parent_of[f], f) for f in up_c[: up_c.index(common)]]
    dynamic = [e for e in chain_p + chain_c if e not in static]
    if not dynamic:
        raise ChainError(f"the TF chain {parent} -> {child} never moves (only static transforms)")
    clock = max(dynamic, key=lambda e: len(edges[e]))
    at = np.unique(np.array([s[0] for s in edges[clock]], dtype=np.int64))
    tol = int(tolerance_s * 1e9)
    ok = np.ones(len(at), bool)

    def down(chain: list) -> np.ndarray:  # T_common_frame = product from the common frame down
        nonlocal ok
        m = np.broadcast_to(np.eye(4), (len(at), 4, 4))
        for e in reversed(chain):
            mat, valid = _edge_at(edges[e], at, tol, e in static)
            m, ok = m @ mat, ok & valid
        return m

    rel = np.linalg.inv(down(chain_p)) @ down(chain_c)
    poses = np.stack([rel[:, 0, 3] * 1e3, rel[:, 1, 3] * 1e3,
                      np.arctan2(rel[:, 1, 0], rel[:, 0, 0])], axis=-1)
    notes = [f"{int((~ok).sum())} TF time(s) without all chain links within "
             f"{tolerance_s} s dropped"] if not ok.all() else []
    return at[ok], poses[ok], notes
