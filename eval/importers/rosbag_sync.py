"""Synchronisation of the bag importer's streams: nearest stamps, pose interpolation, resampling.

The camera is the clock: per grasp its frames are resampled to the target rate
(``common.preprocess.resample_indices``; the paper records at 30 Hz and uses 15 Hz,
Sec. IV-B) and each kept step takes the nearest tactile frame and the interpolated gripper
pose within the sync tolerance; steps without them are dropped and counted.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common import preprocess


def nearest(stamps_ns: np.ndarray, at_ns: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Index of the stamp nearest to each ``at_ns`` and whether it is within ``tol_ns``."""
    if len(stamps_ns) == 1:
        j = np.zeros(len(at_ns), dtype=np.int64)
    else:
        j = np.clip(np.searchsorted(stamps_ns, at_ns), 1, len(stamps_ns) - 1)
        j = np.where(np.abs(stamps_ns[j - 1] - at_ns) <= np.abs(stamps_ns[j] - at_ns), j - 1, j)
    return j, np.abs(stamps_ns[j] - at_ns) <= tol_ns


def interpolate_poses(ns: np.ndarray, poses: np.ndarray, at_ns: np.ndarray, tol_ns: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Poses at ``at_ns``: linear between bracketing samples at most 2 tol apart, else nearest.

    Valid where the nearest sample is within ``tol_ns``. Angles interpolate along the short way.
    """
    j, ok = nearest(ns, at_ns, tol_ns)
    out = poses[j].copy()
    r = np.searchsorted(ns, at_ns)
    inside = (r > 0) & (r < len(ns))
    r, l = np.clip(r, 1, len(ns) - 1), np.clip(r - 1, 0, len(ns) - 1)
    gap = ns[r] - ns[l]
    use = inside & (gap > 0) & (gap <= 2 * tol_ns)
    w = np.where(use, (at_ns - ns[l]) / np.where(gap > 0, gap, 1), 0.0)[:, None]
    d = poses[r] - poses[l]
    d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
    out[use] = (poses[l] + w * d)[use]
    out[:, 2] = np.arctan2(np.sin(out[:, 2]), np.cos(out[:, 2]))
    return out, ok


def check_stamps(rel_s: np.ndarray, rate_hz: float, *, where: str) -> None:
    """Refuse stamps (T,) s whose gaps or resampled length exceed the named bounds: one header
    stamp of 1 s among epoch stamps would otherwise make resampling allocate ~1e10 steps."""
    from eval.bounds import check

    gaps = np.diff(rel_s)
    if gaps.size:
        worst = int(np.argmax(gaps))
        check("max_stamp_gap_s", float(gaps[worst]), field=f"{where}: gap after frame {worst}")
    check("max_steps", float(rel_s[-1] - rel_s[0]) * rate_hz + 1, field=f"{where}: resampled steps")


def synchronise(streams: Any, *, t0_ns: int, t1_ns: int, mapping: Any
                ) -> tuple[dict[str, np.ndarray] | None, int, list[str]]:
    """Resampled camera steps in ``[t0, t1]`` with their tactile frame and gripper pose.

    Returns (steps or None when fewer than two remain, steps dropped, notes).
    """
    cam, tac = streams.camera, streams.tactile
    idx = np.flatnonzero((cam.stamps_ns >= t0_ns) & (cam.stamps_ns <= t1_ns))
    if idx.size < 2:
        return None, 0, ["fewer than 2 camera frames in the grasp window; skipped"]
    rel_s = (cam.stamps_ns[idx] - cam.stamps_ns[idx[0]]) * 1e-9
    check_stamps(rel_s, mapping.rate_hz, where=f"camera stamps of the grasp at {t0_ns * 1e-9:.3f} s")
    pick = preprocess.resample_indices(rel_s, mapping.rate_hz)
    notes = []
    if np.any(np.diff(pick) == 0):
        notes.append(f"camera is slower than {mapping.rate_hz} Hz: {int(np.sum(np.diff(pick) == 0))} "
                     f"repeated frame(s) not used")
    sel = idx[np.unique(pick)]
    at = cam.stamps_ns[sel]
    tol = int(mapping.sync_tolerance_s * 1e9)
    tj, tok = nearest(tac.stamps_ns, at, tol)
    poses, pok = interpolate_poses(streams.pose_ns, streams.poses, at, tol)
    keep = tok & pok
    lost = int((~keep).sum())
    if lost:
        notes.append(f"{lost} of {len(at)} step(s) dropped: {int((~tok).sum())} without a tactile "
                     f"frame and {int((~pok).sum())} without a pose within {mapping.sync_tolerance_s} s")
    if keep.sum() < 2:
        return None, lost, notes + ["fewer than 2 synchronised steps; skipped"]
    steps = {"stamps_ns": at[keep], "camera": cam.frames[sel[keep]],
             "tactile": tac.frames[tj[keep]], "poses": poses[keep]}
    return steps, lost, notes
