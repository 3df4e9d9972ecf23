"""Tracker adapters: composing the pre-grasp prior, streaming a tracker over measurements."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from eval.experiments.tracker_adapters import available_trackers, compose_prior, make_track_fn
from fusion import se2
from fusion.types import Measurement, PoseEstimate


def test_compose_prior_covariance_matches_sampling():
    rng = np.random.default_rng(0)
    dp = np.array([[3.0, -2.0, 0.4]])
    dp_cov = np.diag([0.5, 0.2, 0.003])
    prior = PoseEstimate(np.array([10.0, 4.0, -0.7]), np.diag([1.0, 2.0, 0.001]), 0.0)
    q, cov = compose_prior(dp, dp_cov[None], prior)
    np.testing.assert_allclose(q[0], se2.compose(dp[0], prior.pose))
    n = 100000
    a = rng.multivariate_normal(np.zeros(3), dp_cov, n)
    b = rng.multivariate_normal(np.zeros(3), prior.covariance, n)
    samples = se2.compose(se2.compose(se2.compose(dp, se2.exp(a)), prior.pose[None]), se2.exp(b))
    xi = se2.log(se2.between(q, samples))  # body-frame deviations
    c = cov[0]
    stderr = np.sqrt((np.outer(np.diag(c), np.diag(c)) + c**2) / n)  # of a sample covariance
    assert np.all(np.abs(np.cov(xi.T) - c) < 5 * stderr + 1e-3 * np.abs(c))


class ChainTracker:
    """Stand-in with the fusion.trackers interface: chains accepted measurements, adds covariances."""

    def start(self, *, prior, index=0):
        self.poses, self.covs = {index: prior.pose}, {index: prior.covariance}

    def advance(self, *, index, stamp):
        last = max(self.poses)
        for i in range(last + 1, index + 1):
            self.poses[i], self.covs[i] = self.poses[i - 1], self.covs[i - 1] + np.eye(3)

    def add(self, *, measurement):
        m = measurement
        self.poses[m.i1] = se2.compose(self.poses[m.i0], m.mean)
        self.covs[m.i1] = self.covs[m.i0] + m.covariance
        return True

    def estimate(self, *, index=None):
        return PoseEstimate(self.poses[index], self.covs[index], 0.0)


def test_make_track_fn_streams_and_composes_the_prior():
    pytest.importorskip("fusion.trackers.base")
    rng = np.random.default_rng(1)
    n = 30
    dp = se2.cumulative_compose(rng.normal(0, 1, (n - 1, 3)) * [1, 1, 0.02])
    ms = [Measurement(se2.between(dp[t - 1], dp[t]), np.eye(3) * 0.01, t - 1, t, 0, 0, "s")
          for t in range(1, n) if t != 10]  # step 10 has no measurement
    prior = PoseEstimate(np.array([5.0, 1.0, 0.2]), np.eye(3) * 0.5, 0.0)
    track = make_track_fn(ChainTracker)(prior=prior, measurements=ms, stamps=np.arange(n) / 15.0)
    assert track.poses.shape == (n, 3) and track.covariances.shape == (n, 3, 3)
    np.testing.assert_allclose(track.poses[:10], se2.compose(dp[:10], prior.pose[None]), atol=1e-9)
    # the missing step holds the previous change, so later poses are off by that one step
    np.testing.assert_allclose(track.poses[10], track.poses[9], atol=1e-9)
    assert np.all(np.diff(track.covariances[:, 0, 0]) >= -1e-12)


def test_available_trackers_are_the_factory_backends():
    from fusion.trackers import DeadReckoning, EKFTracker, FactorGraphTracker

    found, notes = available_trackers()
    assert set(found) == {"dead_reckoning", "ekf", "graph"} and notes == []
    from eval.experiments.tracker_adapters import TRACKERS
    from estimators.factory import TrackerConfig, build_tracker

    kinds = {k: type(build_tracker(TrackerConfig(backend=b))) for k, b in TRACKERS.items()}
    assert kinds == {"dead_reckoning": DeadReckoning, "ekf": EKFTracker,
                     "graph": FactorGraphTracker}


def test_cached_predictor_runs_each_sequence_once(tmp_path):
    from eval.experiments.base import Prediction
    from eval.experiments.dgml_source import CachedPredictor
    from test_eval_experiments import make_dataset

    ds = make_dataset(tmp_path / "d", per_object=1, t=30)
    calls = []

    def noisy(*, sequence):
        calls.append(sequence.name)
        alpha = np.linspace(0.1, 0.9, sequence.length)
        return Prediction(sequence.ground_truth, alpha, 1 - alpha)

    cached = CachedPredictor(noisy)
    seq = ds.load(ds.names[0])
    first, again = cached(sequence=seq), cached(sequence=seq)
    assert first is again and calls == [seq.name]
    cached(sequence=dataclasses.replace(seq, meta={**seq.meta, "corruption": ["noise"]}))
    assert calls == [seq.name, seq.name]  # another corruption is another input
