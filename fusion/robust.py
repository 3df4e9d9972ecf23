"""Robust fusion of one step's measurements: disagreement test, consensus, reliability, cover.

Pure functions on single SE(2) poses (mm, mm, rad; covariances (3, 3) in the tangent of the pose,
gtsam order) plus two small state holders. The trackers (:mod:`fusion.trackers.base`) use them
once per step on the measurements that end at that step:

1. every measurement is *projected* onto the common span ``[c, t]`` (``c`` the latest anchor of
   the group) through the tracker's belief of the motion from its own anchor to ``c``;
2. each pair is tested: ``chi2 = r^T (C_a + C_b)^-1 r`` of their relative motions over the
   common span, with both covariances (:func:`pair_chi2`);
3. all agree: every measurement is fused with its covariance divided by its source's
   reliability. A strict majority that agrees among itself (the largest mutually consistent set,
   :func:`consensus`): the minority is down-weighted by dynamic covariance scaling
   (:func:`dcs_inflation`, Agarwal et al. 2013) and its reliability decays. No majority (e.g. two
   inputs that disagree): neither is picked; one moment-matched mixture of all of them
   (:func:`mixture`) replaces the group, its covariance grown by :class:`Cover` so that every
   input's chain stays inside it, and the ``disagreement`` flag rises.

Why not only a robust kernel: with two inputs a kernel down-weights whichever residual is large
in its *own* sigmas, i.e. the honest wide input beside a confident wrong one (the real-data
finding: a marker tracker claiming 0.01 mm kept, the camera showing 13 mm thrown out).
"""

from __future__ import annotations

from typing import cast

import itertools
import math

import numpy as np

from fusion import se2
from fusion.pose1 import adjoint_inv1, between1, compose1, log1, mahalanobis3

RELIABILITY_DECAY = 0.5      # per step of disagreement with the consensus (halves the weight)
#: per agreeing step. Decay and recovery set the disagreement rate a source may have and keep
#: its weight: ``p* = log r / (log r - log d)``. With 1.5 that was 37 %: DGML, blind to rotation
#: on a 1500-step grasp, failed the test on 19 % of its windows (and was off by 2-4 sigma on
#: most others), was back at full weight after each, and pulled the fused rotation 2.3x past
#: optical flow alone. 1.1 gives p* = 12 % (~100x the 0.1 % false alarms of the 99.9 % gate,
#: leaving room for heavy-tailed calibrated errors): a source that disagrees more often than that
#: loses weight over the long span; back to 1 from one disagreement in 8 agreeing tests, from the
#: floor in ~73.
RELIABILITY_RECOVER = 1.1
RELIABILITY_FLOOR = 1e-3     # covariance inflated at most 1000x by reliability alone


def dcs_inflation(chi2: float, phi: float) -> float:
    """Covariance multiplier of dynamic covariance scaling: ``1 / s^2``, ``s = min(1, 2 phi /
    (phi + chi2))``. The scaled residual ``chi2 s^2 <= phi``: the measurement lies in the gate."""
    if not chi2 > phi:
        return math.inf if math.isnan(chi2) else 1.0   # NaN: no information
    s = 2.0 * phi / (phi + chi2)
    return 1.0 / (s * s) if s > 1e-150 else math.inf


def project(rel: np.ndarray, rel_cov: np.ndarray, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A measurement ``z`` (3,) from anchor ``a`` to ``t`` seen over the shorter span ``[c, t]``:
    ``inv(rel) . z`` with ``rel`` the belief of ``c`` relative to ``a`` (covariance ``rel_cov``);
    covariance ``Ad(inv(zc)) rel_cov Ad(inv(zc))^T + r`` (tangent of the result)."""
    zc = between1(rel, z)
    ad = adjoint_inv1(zc)
    return zc, ad @ rel_cov @ ad.T + r


def pair_chi2(za: np.ndarray, ca: np.ndarray, zb: np.ndarray, cb: np.ndarray) -> float:
    """Chi-square (3 dof) of two estimates of the same relative motion, both covariances."""
    return mahalanobis3(log1(between1(za, zb)), ca + cb)


def pair_matrix(props: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(n, n) :func:`pair_chi2` of every pair (0 on the diagonal)."""
    n = len(props)
    chi = np.zeros((n, n))
    for a, b in itertools.combinations(range(n), 2):
        chi[a, b] = chi[b, a] = pair_chi2(*props[a], *props[b])
    return chi


def consensus(chi: np.ndarray, phi: float, *, unique: bool = False) -> tuple[int, ...] | None:
    """Largest set whose pairs all agree (:func:`pair_matrix` <= ``phi``) if it is a strict
    majority of at least two, else None; among equally large sets the most coherent one (least
    summed chi-square; then the earliest), or None with ``unique`` (a wide input that agrees
    with two that disagree makes two majorities: neither is one). ``chi``: (n, n), n small
    (exhaustive search)."""
    n = len(chi)
    for size in range(n, 1, -1):
        if 2 * size <= n:
            return None
        sets = [(sum(chi[a, b] for a, b in itertools.combinations(c, 2)), c)
                for c in itertools.combinations(range(n), size)
                if all(chi[a, b] <= phi for a, b in itertools.combinations(c, 2))]
        if sets:
            return None if unique and len(sets) > 1 else min(sets)[1]
    return None


def information_mean(props: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Information-weighted mean of estimates of one motion (tangent at the first, one step)."""
    z0 = props[0][0]
    info = sum(np.linalg.inv(c) for _, c in props)
    eta = sum(np.linalg.solve(c, log1(between1(z0, z))) for z, c in props)
    cov = np.linalg.inv(info)
    return compose1(z0, se2.exp(cov @ eta)), 0.5 * (cov + cov.T)


def mixture(props: list[tuple[np.ndarray, np.ndarray]], weights: list[float]) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Moment-matched mixture ``(mean, cov, deviations)`` of estimates with ``weights``: the mean
    lies between them, ``cov = sum w_i (C_i + e_i e_i^T) / sum w`` covers every one of them."""
    w = np.asarray(weights, float) / float(np.sum(weights))
    z0 = props[0][0]
    d = [log1(between1(z0, z)) for z, _ in props]
    mean = compose1(z0, se2.exp(cast(np.ndarray, sum(wi * di for wi, di in zip(w, d)))))
    dev = [log1(between1(mean, z)) for z, _ in props]
    cov = cast(np.ndarray, sum(wi * (c + np.outer(e, e)) for wi, (_, c), e in zip(w, props, dev)))
    return mean, 0.5 * (cov + cov.T), dev


def tolerated_rate(decay: float = RELIABILITY_DECAY, recover: float = RELIABILITY_RECOVER) -> float:
    """The disagreement rate ``p*`` at which a source's weight neither falls nor rises on
    average: ``p log(decay) + (1 - p) log(recover) = 0``."""
    return math.log(recover) / (math.log(recover) - math.log(decay))


class Reliability:
    """Per-source weight in ``[floor, 1]``: multiplied by ``decay`` on each step the source
    disagrees with the consensus (or with the track), by ``recover`` on each step it agrees.
    A measurement's covariance is divided by its source's weight before it is fused."""

    def __init__(self, *, decay: float = RELIABILITY_DECAY, recover: float = RELIABILITY_RECOVER,
                 floor: float = RELIABILITY_FLOOR) -> None:
        self.decay, self.recover, self.floor = float(decay), float(recover), float(floor)
        self.weights: dict[str, float] = {}

    def weight(self, source: str) -> float:
        return self.weights.get(source, 1.0)

    def disagree(self, source: str) -> None:
        self.weights[source] = max(self.floor, self.weight(source) * self.decay)

    def agree(self, source: str) -> None:
        self.weights[source] = min(1.0, self.weight(source) * self.recover)


class Cover:
    """Keeps every disagreeing input's chain inside the fused covariance over an episode.

    Per-step mixtures treat a systematic disagreement as independent noise: the gap grows like
    the number of steps, the summed spread like its square root. ``D`` accumulates (in the contact
    frame) the first input's deviation from the mixture, ``K`` the covariance the merged steps
    were given; :meth:`widen` adds the PSD part of ``D D^T - K`` to this step's covariance so that
    the chains stay within one sigma. An episode ends after ``recent`` steps without disagreement.
    """

    def __init__(self, *, recent: int = 10) -> None:
        self.recent = int(recent)
        self.reset()

    def reset(self) -> None:
        self._d, self._k, self._last = np.zeros(3), np.zeros((3, 3)), -10**9

    def widen(self, *, step: int, theta: float, deviation: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """This step's merged covariance (3, 3) (tangent at the step's end, heading ``theta``)."""
        if step - self._last > self.recent:
            self.reset()
        self._last = step
        c, s = math.cos(theta), math.sin(theta)
        rb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self._d = self._d + rb @ deviation
        gap = np.outer(self._d, self._d) - self._k - rb @ cov @ rb.T
        w, v = np.linalg.eigh(0.5 * (gap + gap.T))
        extra = rb.T @ ((v * np.maximum(w, 0.0)) @ v.T) @ rb
        out = cov + 0.5 * (extra + extra.T)
        self._k = self._k + rb @ out @ rb.T
        return out
