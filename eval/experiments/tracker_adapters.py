"""``fusion.trackers`` back-ends as the harness's ``TrackFn``: measurements in, in-hand poses out.

A ``fusion.trackers`` tracker estimates the pose change ``dp_t`` since contact and starts from
``exact_start``; the pre-grasp prior ``q_0`` is composed at output: ``q_t = dp_t . q_0``
(:func:`fusion.frames.in_hand_poses`), with covariance
``Ad(inv(q_0)) P_dp Ad(inv(q_0))^T + P_q0`` in the body frame of ``q_t`` (the two are independent).

Estimates are the **online** ones (``estimate(index=t)`` right after step t's measurements), what
a planner would have had at that moment, not the smoothed trajectory.
"""

from __future__ import annotations

import numpy as np

from eval.experiments.tracking import Track
from fusion import se2
from fusion.types import Measurement, PoseEstimate

#: result label -> back-end name of the one factory (:data:`estimators.factory.Backend`); the
#: result row labels: the back-end names of ``estimators.factory`` (one name set everywhere)
TRACKERS = {"dead_reckoning": "dead_reckoning", "ekf": "ekf", "graph": "graph"}


def compose_prior(dp: np.ndarray, dp_cov: np.ndarray, prior: PoseEstimate) -> tuple[np.ndarray, np.ndarray]:
    """In-hand poses (T, 3) and body-frame covariances (T, 3, 3) from changes and the prior."""
    q0 = np.asarray(prior.pose, np.float64)
    ad = se2.adjoint(se2.inverse(q0))
    poses = se2.compose(dp, q0[None, :])
    cov = ad @ dp_cov @ ad.T + np.asarray(prior.covariance)[None]
    return poses, 0.5 * (cov + np.swapaxes(cov, 1, 2))


def make_track_fn(cls):
    """A ``TrackFn`` that runs a fresh ``cls()`` tracker (a class or any zero-argument
    factory) over one sequence's measurements."""
    from fusion.trackers.base import exact_start

    def track(*, prior: PoseEstimate, measurements: list[Measurement], stamps: np.ndarray) -> Track:
        n = len(stamps)
        tracker = cls()
        tracker.start(prior=exact_start(float(stamps[0])), index=0)
        by_end: dict[int, list[Measurement]] = {}
        for m in measurements:
            by_end.setdefault(m.i1, []).append(m)
        dp, cov = np.zeros((n, 3)), np.zeros((n, 3, 3))
        first = tracker.estimate(index=0)
        dp[0], cov[0] = first.pose, first.covariance
        for t in range(1, n):
            tracker.advance(index=t, stamp=float(stamps[t]))
            for m in by_end.get(t, []):
                tracker.add(measurement=m)
            est = tracker.estimate(index=t)
            dp[t], cov[t] = est.pose, est.covariance
        poses, covs = compose_prior(dp, cov, prior)
        return Track(poses, covs)

    return track


def available_trackers() -> tuple[dict, list[str]]:
    """``({label: TrackFn}, notes)`` for the comparison's trackers, each built by
    :func:`estimators.factory.build_tracker` with its default settings (no notes: every
    back-end ships with ``fusion``)."""
    from estimators.factory import TrackerConfig, build_tracker

    def maker(backend: str):
        return lambda: build_tracker(TrackerConfig(backend=backend))

    return {label: make_track_fn(maker(b)) for label, b in TRACKERS.items()}, []
