"""``FactorGraphTracker(pin_start=True)``: loop closures to an exact start as unary factors."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.trackers import FactorGraphTracker, exact_start
from fusion.trackers.base import is_exact
from fusion.types import PoseEstimate
from tests.test_trackers import Q_LIN, closed_form, meas, nonlinear_problem


def loop_chain(T: int, seed: int):
    """Pure translations: odometry every step and a loop closure to step 0 every third step."""
    rng = np.random.default_rng(seed)
    ms, pos = [], np.zeros(2)
    cov = np.diag([0.02, 0.03, 1e-12])
    for t in range(1, T + 1):
        step = rng.normal(0.4, 0.2, 2)
        pos = pos + step
        ms.append(meas([*(step + rng.normal(0, 0.1, 2)), 0.0], cov, t - 1, t))
        if t % 3 == 0:
            ms.append(meas([*(pos + rng.normal(0, 0.1, 2)), 0.0], cov * 4, 0, t, "loop"))
    return ms


def run(tracker, ms, prior=None):
    """Stream ``ms`` (sorted by end step); the estimate (PoseEstimate) at every end step."""
    tracker.start(prior=prior or exact_start())
    out = []
    for k, m in enumerate(ms):
        tracker.advance(index=m.i1, stamp=m.t1)
        assert tracker.add(measurement=m)
        if k + 1 == len(ms) or ms[k + 1].i1 != m.i1:
            out.append(tracker.estimate(index=m.i1))
    return out


def test_pinned_start_is_the_linear_optimum_with_the_start_known():
    """Linear-Gaussian chain with loop closures to step 0: the pinned graph's newest estimate
    equals the closed form with the start's covariance -> 0 (the default graph keeps the
    exact start's 1e-3 mm stand-in and differs from it by that share)."""
    T = 30
    ms = loop_chain(T, seed=0)
    pinned = run(FactorGraphTracker(process_sigma=Q_LIN, gate_chi2=None, pin_start=True), ms)
    plain = run(FactorGraphTracker(process_sigma=Q_LIN, gate_chi2=None, pin_start=False), ms)
    for t in (T - 2, T - 1, T):   # each filtered estimate against the optimum over its steps
        mean, cov = closed_form([m for m in ms if m.i1 <= t], t, np.eye(3) * 1e-10)
        e, d = pinned[t - 1], plain[t - 1]
        np.testing.assert_allclose(e.pose[:2], mean[t], atol=1e-5)
        np.testing.assert_allclose(e.covariance[:2, :2], cov[t], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(d.pose[:2], e.pose[:2], atol=1e-4)   # the stand-in's share only
        gap = np.abs(d.covariance[:2, :2] - cov[t]).max() / np.abs(cov[t]).max()
        assert gap > 1e-6 and np.trace(d.covariance) > np.trace(e.covariance)


def test_pinned_smooth_is_the_batch_optimum_with_the_start_known():
    """``smooth()`` re-solves the unary factors with everything else: every step after the
    start is the closed form with the start known (the start keeps its own prior)."""
    T = 24
    ms = loop_chain(T, seed=2)
    tracker = FactorGraphTracker(process_sigma=Q_LIN, gate_chi2=None)
    run(tracker, ms)
    poses, covs = tracker.smooth()
    mean, cov = closed_form(ms, T, np.eye(3) * 1e-10)
    np.testing.assert_allclose(poses[1:, :2], mean[1:], atol=1e-5)
    np.testing.assert_allclose(covs[1:, :2, :2], cov[1:], rtol=1e-6, atol=1e-9)


def test_pinned_start_follows_the_default_graph_on_a_nonlinear_stream():
    """With rotation, robust fusion on and keyframes: the same estimates to well below the
    estimators' floors, the same counters."""
    ms, _ = nonlinear_problem(60, seed=4, rot=0.2)
    loops = [meas(m.mean, m.covariance * 3, 0, m.i1, "loop") for m in ms if m.i0 == m.i1 - 4 and m.i1 % 12 == 0]
    ms = sorted(ms + loops, key=lambda m: (m.i1, m.i0))
    a, b = FactorGraphTracker(pin_start=True), FactorGraphTracker(pin_start=False)
    ea, eb = run(a, ms), run(b, ms)
    for x, y in zip(ea, eb):
        np.testing.assert_allclose(x.pose, y.pose, atol=1e-3)
        np.testing.assert_allclose(x.covariance, y.covariance, rtol=0.2, atol=1e-5)
    assert a.health.counters() == b.health.counters()


def test_a_start_that_is_not_exact_is_not_pinned():
    ms = loop_chain(12, seed=1)
    prior = PoseEstimate(pose=np.zeros(3), covariance=np.diag([0.5, 0.5, 1e-3]), stamp=0.0)
    assert not is_exact(prior.covariance) and is_exact(exact_start().covariance)
    a = run(FactorGraphTracker(process_sigma=Q_LIN, gate_chi2=None, pin_start=True), ms, prior)
    b = run(FactorGraphTracker(process_sigma=Q_LIN, gate_chi2=None, pin_start=False), ms, prior)
    for x, y in zip(a, b):
        assert np.array_equal(x.pose, y.pose) and np.array_equal(x.covariance, y.covariance)


def test_factory_passes_pin_start():
    from estimators.factory import TrackerConfig, build_tracker

    assert build_tracker(TrackerConfig()).pin_start and FactorGraphTracker().pin_start   # the default
    assert not build_tracker(TrackerConfig(pin_start=False)).pin_start
    with pytest.raises(ValueError):
        TrackerConfig(pin_start="maybe")
