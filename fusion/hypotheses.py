"""Stick or slip: the in-hand estimate as a mixture of two hypotheses about the contact.

Some estimators measure the sensor's surface, not the object: printed gel markers move with the
gel, and the gel moves with the object only while the contact sticks. Their measurement model
``z = motion of the object`` holds under *stick*; under *slip* the object slides across the gel
and they see the gel's shear instead (markers are blind to a sliding object by construction).
Such an estimator declares ``contact_bound = True`` (an optional attribute of
:class:`fusion.protocols.Estimator`).

Measured on the 9 real grasps of ``gelsight_camera_slip`` (docs/slip.md): the markers claim
0.17 mm a step and dominate the fused motion, which then tells slipping from stable grasps no
better than the markers do (0.74-2.81 mm on slips, 0.77-1.05 mm on stable grasps), while a
track of the other estimators alone separates them (slips 3.7-9.1 mm, stable 1.8-2.5 mm).
Neither track is the answer: on a stable grasp the markers are the most precise input there
is. So a second tracker of the same back-end follows the *slip* hypothesis (every measurement
but the contact-bound ones), the largest slip probability since contact ``w = max p``
(:mod:`fusion.slip`, computed from the stick track as before, so nothing feeds back) weighs the
two, and the output is their moment-matched mixture (:func:`mixture`): ``w = 0`` is the stick
track exactly. The largest, not the current one: the estimate is the motion *since contact*,
and a slip that has stopped has still displaced the object by what the contact-bound estimators
missed.
Without a contact-bound estimator there is no second tracker and nothing changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion import robust
from fusion.chains import voter
from fusion.trackers.base import Tracker, exact_start
from fusion.types import Measurement, PoseEstimate


@dataclass(frozen=True)
class Hypotheses:
    """The two tracks behind a mixed estimate: ``stick`` (every measurement), ``slip`` (no
    contact-bound one) and ``weight`` = the largest slip probability since contact, which mixed
    them."""

    stick: PoseEstimate
    slip: PoseEstimate
    weight: float

    def to_dict(self) -> dict:
        return {k: {"pose": e.pose.tolist(), "covariance": e.covariance.tolist()}
                for k, e in (("stick", self.stick), ("slip", self.slip))} | {"weight": self.weight}


def mixture_arrays(a: np.ndarray, ca: np.ndarray, b: np.ndarray, cb: np.ndarray, p: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched mixture ``(1 - p) N(a, ca) + p N(b, cb)`` of two poses (3,) with tangent
    covariances (3, 3), mm/mm/rad: :func:`fusion.robust.mixture` with weights ``(1 - p, p)``
    (the mean ``a . exp(p d)``, ``d = log(inv(a) b)``; the covariance the weighted sum of each
    covariance and its deviation from the mean, ``(1 - p) ca + p cb + p (1 - p) d d^T`` for
    translations). ``p = 0`` is ``a`` exactly."""
    p = float(np.clip(p, 0.0, 1.0))
    if p == 0.0:
        return np.asarray(a, np.float64), np.asarray(ca, np.float64)
    mean, cov, _ = robust.mixture([(np.asarray(a, np.float64), ca), (np.asarray(b, np.float64), cb)],
                                  [1.0 - p, p])
    return mean, cov


def mixture(stick: PoseEstimate, slip: PoseEstimate, p: float) -> PoseEstimate:
    """:func:`mixture_arrays` of two estimates (the stamp is the stick track's). A slip track
    too wide to tell anything (:func:`fusion.chains.voter`: no estimator but the contact-bound
    ones saw the object, e.g. a tactile-only rig whose imprint is flat) leaves the mean at the
    stick track: its mean is only the motion model's, and moving towards it would report a
    still object where the markers saw one move. Its covariance is the mixture's all the same."""
    mean, cov = mixture_arrays(stick.pose, stick.covariance, slip.pose, slip.covariance, p)
    if not voter(slip.covariance):
        mean = np.asarray(stick.pose, np.float64)
    return PoseEstimate(pose=mean, covariance=cov, stamp=stick.stamp)


class SlipHypothesis:
    """A tracker fed every measurement but those of the contact-bound ``sources``.

    ``backend``: an unstarted tracker (a copy of the stick track's, same settings)."""

    def __init__(self, *, backend: Tracker, sources: frozenset[str]) -> None:
        self.tracker = backend
        self.sources = frozenset(sources)
        self.weights: dict[int, float] = {}   # step -> the weight that mixed it
        self.peak = 0.0                        # the largest slip probability since contact

    def start(self, *, stamp: float, index: int = 0) -> None:
        self.tracker.start(prior=exact_start(stamp), index=index)
        self.weights = {index: 0.0}
        self.peak = 0.0

    def advance(self, *, index: int, stamp: float) -> None:
        self.tracker.advance(index=index, stamp=stamp)

    def add(self, measurements: list[Measurement]) -> None:
        for m in measurements:
            if m.source not in self.sources:
                self.tracker.add(measurement=m)

    def mix(self, *, index: int, stick: PoseEstimate, probability: float) -> tuple[PoseEstimate, Hypotheses]:
        """The mixed estimate at ``index`` and the two tracks behind it (``probability``: the
        step's slip probability; the weight is the largest since contact)."""
        slip = self.tracker.estimate()
        self.peak = w = max(self.peak, float(probability))
        self.weights[index] = w
        return mixture(stick, slip, w), Hypotheses(stick=stick, slip=slip, weight=w)

    def smooth(self, stick: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Offline: the stick track's smoothed poses (T, 3) and covariances (T, 3, 3) mixed with
        this track's, step by step, with the weights used online (a step never mixed: 0)."""
        slip = self.tracker.smooth()
        first = min(self.weights)
        poses, covs = np.array(stick[0], np.float64), np.array(stick[1], np.float64)
        for k in range(min(len(poses), len(slip[0]))):
            w = self.weights.get(first + k, 0.0)
            poses[k], covs[k] = mixture_arrays(poses[k], covs[k], slip[0][k], slip[1][k], w)
        return poses, covs
