"""Each source's own motion since contact (fusion.chains) and the drift test built on it."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion import robust, se2
from fusion.chains import KEEP_STEPS, SourceChains, voter
from fusion.health import DRIFT
from fusion.trackers import EKFTracker, FactorGraphTracker, exact_start
from fusion.types import Measurement

TRACKERS = {"graph": FactorGraphTracker, "ekf": EKFTracker}


def _spd(rng, scale):
    a = rng.normal(size=(3, 3)) * scale
    return a @ a.T + 1e-6 * np.eye(3)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 5))
def test_a_chain_composes_like_gtsam_with_its_jacobians(seed, n):
    rng = np.random.default_rng(seed)
    chains = SourceChains(first=0)
    pose, cov = gtsam.Pose2(), np.zeros((3, 3))
    for i in range(n):
        z, r = rng.normal(0, [5, 5, 0.5]), _spd(rng, 0.3)
        got = chains.extend("s", i, i + 1, z, r)
        h1, h2 = np.zeros((3, 3), order="F"), np.zeros((3, 3), order="F")
        pose = pose.compose(gtsam.Pose2(*z), h1, h2)
        cov = h1 @ cov @ h1.T + h2 @ r @ h2.T
        np.testing.assert_allclose(got[0], [pose.x(), pose.y(), pose.theta()], atol=1e-9)
        np.testing.assert_allclose(got[1], cov, rtol=1e-9, atol=1e-12)


def test_a_keyframe_chain_composes_onto_its_anchor_and_keeps_the_better_of_two():
    chains = SourceChains(first=0)
    r = np.eye(3) * 1e-2
    chains.extend("kf", 0, 5, np.array([1.0, 0.0, 0.0]), r)          # keyframe 0 -> 5
    a = chains.extend("kf", 5, 9, np.array([1.0, 0.0, 0.0]), r)      # from the new keyframe
    np.testing.assert_allclose(a[0], [2.0, 0.0, 0.0])
    wide = chains.extend("kf", 5, 9, np.array([3.0, 0.0, 0.0]), r * 100)
    np.testing.assert_allclose(wide[0], a[0])                        # the more precise one kept
    assert chains.extend("kf", 7, 9, np.zeros(3), r) is None         # anchor 7: unknown
    assert chains.base("other", 0) is not None and chains.base("other", 3) is None


def test_old_chain_values_are_dropped_beyond_the_kept_steps():
    chains = SourceChains(first=0)
    for i in range(3 * KEEP_STEPS):
        chains.extend("s", i, i + 1, np.array([0.1, 0.0, 0.0]), np.eye(3) * 1e-4)
    assert chains.base("s", 1) is None and chains.base("s", 3 * KEEP_STEPS) is not None
    assert len(chains._chains["s"]) <= 2 * KEEP_STEPS


def test_voters_are_the_narrow_chains():
    assert voter(np.diag([1.0, 1.0, 0.01]))
    assert not voter(np.diag([1e6, 1.0, 0.01]))          # took in a lost step
    assert not voter(np.diag([1.0, 1.0, 1.0]))           # 57 deg


def test_a_unique_consensus_is_refused_when_a_wide_input_makes_two_majorities():
    chi = np.array([[0, 1, 1], [1, 0, 50], [1, 50, 0]], float)    # 0 agrees with 1 and with 2
    assert robust.consensus(chi, 16.0) is not None
    assert robust.consensus(chi, 16.0, unique=True) is None
    chi[0, 2] = chi[2, 0] = 40.0
    assert robust.consensus(chi, 16.0, unique=True) == (0, 1)


def _run(tracker, truth, T, bias, rng, *, honest=("a", "b", "d"), biased=None):
    """Honest odometry sources (``honest``, or ``honest(t)`` for those reporting on step t) and
    one (c) ten times as precise that is off by ``bias`` (or ``biased(t)``) mm on step t (a
    drift below one sigma of the honest ones on every step)."""
    cov = np.diag([0.01, 0.01, 1e-5])
    biased = biased or (lambda t: bias)
    reporting = honest if callable(honest) else (lambda t: honest)
    tracker.start(prior=exact_start())
    for t in range(1, T + 1):
        tracker.advance(index=t, stamp=float(t))
        step = se2.between(truth[t - 1], truth[t])
        for src, c, b in [(h, cov, 0.0) for h in reporting(t)] + [("c", cov / 10, biased(t))]:
            z = se2.compose(step, rng.multivariate_normal(np.zeros(3), c)) + np.array([b, 0.0, 0.0])
            tracker.add(measurement=Measurement(mean=z, covariance=c, i0=t - 1, i1=t, t0=t - 1.0,
                                                t1=float(t), source=src))
        tracker.current()
    return tracker


def _truth(T):
    steps = np.column_stack([np.full(T, 0.2), np.zeros(T), np.full(T, 0.002)])
    return np.vstack([np.zeros(3), se2.cumulative_compose(steps)])


@pytest.mark.parametrize("name", TRACKERS)
def test_a_slow_drift_below_every_step_test_is_found_by_the_chains(name):
    T, truth = 150, _truth(150)
    tr = _run(TRACKERS[name](), truth, T, 0.05, np.random.default_rng(3))
    est, c = tr.estimate(), tr.health.counters()
    # found after ~90 steps (once no other set of three chains agrees) and refused from then
    # on; what the track took in before stays (the known limit: 3.5 mm), against 6.9 mm when
    # the drifting source is followed throughout (three chains: test below)
    assert np.linalg.norm(est.pose[:2] - truth[T][:2]) < 4.0
    assert c.drifts > T // 3 and c.rejected_outlier == c.drifts and DRIFT in tr.health.flags()
    assert tr.fusion.reliability.weight("c") < 1.0 == tr.fusion.reliability.weight("a")
    fresh = _run(TRACKERS[name](), truth, T, 0.05, np.random.default_rng(3))
    np.testing.assert_allclose(fresh.estimate().pose, est.pose)   # deterministic


@pytest.mark.parametrize("name", TRACKERS)
def test_a_glitch_costs_one_probation_then_the_source_is_back(name):
    """A 0.8 mm bias on steps 10-29: found at once, refused; the first trial (which spans the
    bias) fails, a later one passes and the source is back at full weight."""
    T, truth = 160, _truth(160)
    tr = _run(TRACKERS[name](), truth, T, 0.0, np.random.default_rng(6),
              biased=lambda t: 0.8 if 10 <= t < 30 else 0.0)
    c = tr.health.counters()
    assert "c" not in tr.fusion._drifting and tr.fusion.reliability.weight("c") == 1.0
    assert 20 <= c.drifts <= 100 and c.rejected_outlier == c.drifts
    assert np.linalg.norm(tr.estimate().pose[:2] - truth[T][:2]) < 2.0


@pytest.mark.parametrize("name", TRACKERS)
def test_two_against_one_decides_nothing(name):
    """With three chains, two that agree may include a wide one that is itself off: no
    decision (CHAIN_MAJORITY); the step's own test handles the drifting source as before."""
    T, truth = 150, _truth(150)
    tr = _run(TRACKERS[name](), truth, T, 0.05, np.random.default_rng(3), honest=("a", "b"))
    assert tr.health.counters().drifts == 0
    assert np.linalg.norm(tr.estimate().pose[:2] - truth[T][:2]) > 6.0   # followed throughout


@pytest.mark.parametrize("name", TRACKERS)
def test_consistent_sources_are_not_found_drifting(name):
    T, truth = 150, _truth(150)
    tr = _run(TRACKERS[name](), truth, T, 0.0, np.random.default_rng(4))
    c = tr.health.counters()
    assert c.drifts == 0 and c.rejected_outlier == 0 and DRIFT not in tr.health.flags()


@pytest.mark.parametrize("name", TRACKERS)
def test_a_drifting_source_left_alone_is_weighed_not_refused(name):
    """Once the others stop reporting (the gel lost contact), refusing the last sensor would
    leave the motion model alone: it is fused with its reliability's inflation instead."""
    def honest(t):
        return ("a", "b", "d") if t <= 150 else ()

    truth = _truth(200)
    runs = [_run(TRACKERS[name](), truth, T, 0.05, np.random.default_rng(3), honest=honest)
            for T in (150, 200)]
    tr = runs[1]   # the first 150 steps of both runs are the same (seeded)
    refused_alone = tr.health.counters().rejected_outlier - runs[0].health.counters().rejected_outlier
    assert "c" in tr.fusion._drifting and tr.health.counters().drifts > 0
    assert refused_alone == 0                                 # alone: fused, not refused
