"""In-hand motions: pose-change profiles ``dp(t)`` in the hand frame at contact.

Paper Sec. IV-A: translation, rotation and combined slides of up to about 30 mm and 40 deg, about
150 steps at 15 Hz (recorded at 30 Hz). Profiles are chains of minimum-jerk ramps between
waypoints separated by pauses (stick-slip: the object sticks, then slips). The long mode slides
back and forth between waypoints that are revisited, for thousands of steps.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

MotionKind = Literal["translation", "rotation", "combined", "long"]


def _min_jerk(s: np.ndarray) -> np.ndarray:
    return s**3 * (10 - 15 * s + 6 * s * s)


def waypoint_profile(rng: np.random.Generator, waypoints: np.ndarray, n: int) -> np.ndarray:
    """(n, D) samples moving through ``waypoints`` (K, D) with min-jerk ramps and random pauses."""
    k = len(waypoints) - 1
    ramps = rng.uniform(1.0, 2.5, k)
    pauses = rng.uniform(0.2, 1.2, k + 1)  # before, between and after the ramps
    bounds = np.cumsum(np.r_[0, np.ravel(np.column_stack([pauses[:-1], ramps])), pauses[-1]])
    t = np.linspace(0, bounds[-1], n)
    out = np.repeat(waypoints[:1], n, axis=0).astype(np.float64)
    for i in range(k):
        t0, t1 = bounds[2 * i + 1], bounds[2 * i + 2]
        s = _min_jerk(np.clip((t - t0) / (t1 - t0), 0, 1))[:, None]
        step = (waypoints[i + 1] - waypoints[i])[None, :]
        out += s * step
    return out


def _forward_profile(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) from 0 to 1 in 1-3 stick-slip stages; sometimes slides part of the way back."""
    stages = int(rng.integers(1, 4))
    cuts = np.sort(rng.uniform(0.2, 0.9, stages - 1))
    pts = [0.0, *cuts, 1.0]
    if rng.uniform() < 0.3:
        pts.append(float(rng.uniform(0.3, 0.8)))
    return waypoint_profile(rng, np.array(pts)[:, None], n)[:, 0]


def motion_profile(rng: np.random.Generator, kind: MotionKind, n: int, *, max_trans_mm: float,
                   max_rot_rad: float) -> np.ndarray:
    """Pose changes (n, 3) float64 mm/mm/rad at 30 Hz; row 0 is zero (contact)."""
    dp = np.zeros((n, 3))
    if kind in ("translation", "combined"):
        amp = rng.uniform(0.4, 1.0) * max_trans_mm
        ang = rng.uniform(-np.pi, np.pi)
        p = _forward_profile(rng, n)
        dp[:, 0], dp[:, 1] = amp * np.cos(ang) * p, amp * np.sin(ang) * p
    if kind in ("rotation", "combined"):
        dp[:, 2] = rng.choice([-1, 1]) * rng.uniform(0.4, 1.0) * max_rot_rad * _forward_profile(rng, n)
    if kind == "long":
        dp = long_profile(rng, n, max_trans_mm=max_trans_mm, max_rot_rad=max_rot_rad)
    return dp


def long_profile(rng: np.random.Generator, n: int, *, max_trans_mm: float,
                 max_rot_rad: float) -> np.ndarray:
    """(n, 3): back-and-forth slides among a few contact regions, each revisited many times."""
    spots = np.column_stack([rng.uniform(-1, 1, (4, 2)) * max_trans_mm / 2,
                             rng.uniform(-1, 1, 4) * max_rot_rad / 2])
    spots[0] = 0.0
    visits = max(2, n // 60)  # about one slide every 2 s at 30 Hz
    order = [0]
    for _ in range(visits):
        order.append(int(rng.choice([i for i in range(4) if i != order[-1]])))
    return waypoint_profile(rng, spots[order], n)
