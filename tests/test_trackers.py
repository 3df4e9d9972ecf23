"""Trackers against closed-form answers, GTSAM built-ins and each other."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fusion import se2
from fusion.errors import FusionError
from fusion.health import MISSING_FRAMES, OUTLIERS
from fusion.trackers import DeadReckoning, EKFTracker, FactorGraphTracker, exact_start
from fusion.types import PoseEstimate
from tracker_helpers import Q_LIN, closed_form, feed, meas, nonlinear_problem, put, translation_chain

@pytest.mark.parametrize("make", [
    lambda: FactorGraphTracker(process_sigma=Q_LIN, gate_chi2=None),
    lambda: FactorGraphTracker(process_sigma=Q_LIN, gate_chi2=None, lag=50),
    lambda: EKFTracker(process_sigma=Q_LIN, gate_chi2=None, slots=6),
    lambda: EKFTracker(process_sigma=Q_LIN, gate_chi2=None, slots=6, backend="filterpy"),
], ids=["isam2", "isam2_lag", "ekf", "ekf_filterpy"])
def test_linear_gaussian_chain_matches_closed_form(make):
    T = 30
    ms = translation_chain(T, seed=0)
    tr = feed(make(), ms)
    mean, cov = closed_form(ms, T, exact_start().covariance)
    for k in range(4):   # the newest steps: filtered = smoothed there for every back-end
        e = tr.estimate(index=T - k)
        np.testing.assert_allclose(e.pose[:2], mean[T - k], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(e.covariance[:2, :2], cov[T - k], rtol=1e-5, atol=1e-8)
        assert abs(e.pose[2]) < 1e-9


def test_graph_smooth_matches_closed_form_everywhere():
    T = 25
    ms = translation_chain(T, seed=1)
    tr = feed(FactorGraphTracker(process_sigma=Q_LIN, gate_chi2=None, pin_start=False), ms)
    poses, covs = tr.smooth()
    mean, cov = closed_form(ms, T, exact_start().covariance)
    np.testing.assert_allclose(poses[:, :2], mean, atol=1e-6)
    np.testing.assert_allclose(covs[:, :2, :2], cov, rtol=1e-5, atol=1e-8)


def _between_error(z: gtsam.Pose2):
    """Our between factor as a gtsam.CustomFactor: error = Logmap(z^-1 . a^-1 . b), Jacobians from gtsam."""

    def error(this, values, jacobians):
        a, b = values.atPose2(this.keys()[0]), values.atPose2(this.keys()[1])
        ha, hb = np.zeros((3, 3), order="F"), np.zeros((3, 3), order="F")
        h = a.between(b, ha, hb)
        err = gtsam.Pose2.Logmap(z.between(h))
        if jacobians is not None:   # chain rule: d err / d h (numerical) times gtsam's between Jacobians
            jl = _logmap_jacobian(z, h)
            jacobians[0] = jl @ ha
            jacobians[1] = jl @ hb
        return err

    return error


def _logmap_jacobian(z: gtsam.Pose2, h: gtsam.Pose2, eps: float = 1e-7) -> np.ndarray:
    base = gtsam.Pose2.Logmap(z.between(h))
    jac = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        jac[:, k] = (gtsam.Pose2.Logmap(z.between(h.compose(gtsam.Pose2.Expmap(d)))) - base) / eps
    return jac


def test_custom_factor_and_builtin_and_isam2_give_the_same_optimum():
    T = 20
    ms, _ = nonlinear_problem(T, seed=2)
    prior = gtsam.noiseModel.Gaussian.Covariance(np.diag([1e-6, 1e-6, 1e-10]))
    q = gtsam.noiseModel.Gaussian.Covariance(np.diag([5.0, 5.0, 0.1]) ** 2)
    results = []
    for custom in (False, True):
        g = gtsam.NonlinearFactorGraph()
        init = gtsam.Values()
        g.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), prior))
        for t in range(1, T + 1):
            g.add(gtsam.BetweenFactorPose2(t - 1, t, gtsam.Pose2(), q))
        for m in ms:
            z = gtsam.Pose2(*m.mean)
            noise = gtsam.noiseModel.Gaussian.Covariance(m.covariance)
            g.add(gtsam.CustomFactor(noise, [m.i0, m.i1], _between_error(z)) if custom
                  else gtsam.BetweenFactorPose2(m.i0, m.i1, z, noise))
        for t in range(T + 1):
            init.insert(t, gtsam.Pose2())
        out = gtsam.LevenbergMarquardtOptimizer(g, init).optimize()
        results.append(np.array([[out.atPose2(t).x(), out.atPose2(t).y(), out.atPose2(t).theta()]
                                 for t in range(T + 1)]))
    np.testing.assert_allclose(results[0], results[1], atol=1e-6)
    tr = feed(FactorGraphTracker(gate_chi2=None), ms)
    poses, _ = tr.smooth()
    np.testing.assert_allclose(poses, results[0], atol=1e-4)   # LM stopping tolerance
    # streaming iSAM2: relinearises only above its threshold, so close to but not at the optimum
    np.testing.assert_allclose(tr.estimate().pose, results[0][-1], atol=5e-3)


def test_ekf_and_graph_agree_on_a_nonlinear_chain_and_beat_dead_reckoning():
    ms, truth = nonlinear_problem(60, seed=3, rot=0.05)   # within the motion model's 0.1 rad/step
    g = feed(FactorGraphTracker(), ms)
    e = feed(EKFTracker(slots=8), ms)
    d = DeadReckoning(source="odo")
    d.start(prior=exact_start())
    for m in ms:
        put(d, m)
    ge, ee, de = g.estimate(), e.estimate(), d.estimate()
    diff = se2.log(se2.between(ge.pose, ee.pose))     # linearisation differences: << 1 sigma
    assert diff @ np.linalg.solve(ge.covariance, diff) < 0.1
    np.testing.assert_allclose(np.sqrt(np.diag(ee.covariance)), np.sqrt(np.diag(ge.covariance)), rtol=0.1)
    err = lambda est: np.linalg.norm(se2.log(se2.between(truth[-1], est.pose))[:2])  # noqa: E731
    assert err(ge) < err(de) and np.trace(ge.covariance[:2, :2]) < np.trace(de.covariance[:2, :2])


def test_dead_reckoning_is_plain_composition():
    ms, _ = nonlinear_problem(15, seed=4)
    d = DeadReckoning()
    d.start(prior=exact_start())
    accepted = [m for m in ms if put(d, m)]
    assert [m.source for m in accepted] == ["odo"] * 15
    expect = se2.cumulative_compose(np.stack([m.mean for m in accepted]))
    poses, covs = d.smooth()
    np.testing.assert_allclose(poses, expect, atol=1e-9)
    assert d.health.counters().rejected_stale == len(ms) - 15
    assert np.all(np.diff(np.trace(covs, axis1=1, axis2=2)) > 0)


def test_dead_reckoning_composes_from_a_keyframe():
    cov = np.diag([0.01, 0.01, 1e-4])
    d = DeadReckoning()
    d.start(prior=exact_start())
    for t in range(1, 5):   # a keyframe estimator: every measurement from step 0, then from 4
        assert put(d, meas([0.2 * t, 0, 0], cov, 0, t, "kf"))
    for t in range(5, 8):
        assert put(d, meas([0.2 * (t - 4), 0, 0], cov, 4, t, "kf"))
    e = d.estimate()
    np.testing.assert_allclose(e.pose, [1.4, 0, 0], atol=1e-12)
    np.testing.assert_allclose(np.diag(e.covariance)[0], 0.02 + 1e-6, rtol=1e-6)   # two links
    assert not put(d, meas([0.2, 0, 0], cov, 5, 6, "kf"))   # ends inside the chain


@pytest.mark.parametrize("make", [FactorGraphTracker, EKFTracker, DeadReckoning])
def test_missing_frames_grow_covariance_and_raise_the_flag(make):
    tr = make()
    tr.start(prior=exact_start())
    cov = np.diag([0.01, 0.01, 1e-4])
    put(tr, meas([0.2, 0, 0], cov, 0, 1))
    before = tr.estimate().covariance
    tr.advance(index=6, stamp=6.0)
    after = tr.estimate().covariance
    q = np.diag(np.square((5.0, 5.0, 0.1)))
    assert np.all(np.diag(after - before) >= 0.9 * 5 * np.diag(q))
    assert tr.health.counters().missing_steps == 4
    assert MISSING_FRAMES in tr.health.flags()


@pytest.mark.parametrize("make", [FactorGraphTracker, EKFTracker])
def test_outliers_are_gated_counted_and_flagged(make):
    tr = make()
    tr.start(prior=exact_start())
    cov = np.diag([0.01, 0.01, 1e-4])
    for t in range(1, 6):
        assert put(tr, meas([0.2, 0, 0], cov, t - 1, t))
    assert put(tr, meas([0.2, 0, 0], cov, 5, 6))
    before = tr.estimate().pose
    assert put(tr, meas([100.0, 0, 0], cov, 0, 6, "kf"))   # taken into the step, then resolved:
    np.testing.assert_allclose(tr.estimate().pose, before)  # ~1e5 sigma off: refused
    assert tr.health.counters().rejected_outlier == 1 and OUTLIERS in tr.health.flags()
    assert tr.health.counters().accepted == 6


def test_robust_kernel_limits_an_outlier_the_gate_let_through():
    cov = np.diag([0.01, 0.01, 1e-4])
    ms = [meas([0.2, 0, 0], cov, t - 1, t) for t in range(1, 11)] + [meas([4.0, 0, 0], cov, 0, 10, "kf")]
    plain = feed(FactorGraphTracker(gate_chi2=None), ms).estimate().pose
    huber = feed(FactorGraphTracker(gate_chi2=None, robust="huber"), ms).estimate().pose
    cauchy = feed(FactorGraphTracker(gate_chi2=None, robust="cauchy"), ms).estimate().pose
    assert abs(cauchy[0] - 2.0) < abs(huber[0] - 2.0) < abs(plain[0] - 2.0)


def test_fixed_lag_reanchors_measurements_from_beyond_the_window():
    tr = FactorGraphTracker(lag=5)
    cov = np.diag([0.01, 0.01, 1e-4])
    feed(tr, [meas([0.2, 0, 0], cov, t - 1, t) for t in range(1, 21)])
    before = tr.estimate()
    assert put(tr, meas([0.2 * 17 + 0.5, 0, 0], cov, 3, 20, "kf"))   # step 3: out of the window
    after = tr.estimate()
    assert tr.health.counters().rejected_stale == 0 and tr.health.counters().accepted == 21
    assert before.pose[0] < after.pose[0] < 4.5 and after.covariance[0, 0] < before.covariance[0, 0]
    e = tr.estimate(index=2)   # marginalised: its last in-window value
    np.testing.assert_allclose(e.pose[0], 0.4, atol=1e-3)   # shrunk by R / (R + Q) ~ 4e-4
    poses, _ = tr.smooth()
    np.testing.assert_allclose(poses[:20, 0], 0.2 * np.arange(20), atol=0.3)


def test_ekf_keeps_a_referenced_keyframe_beyond_the_window():
    tr = EKFTracker(slots=4, gate_chi2=None)
    tr.start(prior=exact_start())
    cov = np.diag([0.01, 0.01, 1e-4])
    for t in range(1, 12):
        put(tr, meas([0.2, 0, 0], cov, t - 1, t))
        if t >= 2:
            assert put(tr, meas([0.2 * (t - 1), 0, 0], cov, 1, t, "kf"))
    assert put(tr, meas([2.0, 0, 0], cov, 0, 11, "kf"))   # the first step is kept (loop closure)
    assert not put(tr, meas([1.8, 0, 0], cov, 2, 11, "kf"))   # step 2: nobody's anchor, evicted
    assert tr.health.counters().rejected_stale == 1 and tr.slots <= 8


def test_bad_use_raises_clear_errors():
    with pytest.raises(FusionError, match="process_sigma"):
        EKFTracker(process_sigma=(1.0, -1.0, 0.1))
    with pytest.raises(FusionError, match="robust"):
        FactorGraphTracker(robust="tukey-ish")
    with pytest.raises(FusionError, match="backend"):
        EKFTracker(backend="torch")
    tr = FactorGraphTracker()
    with pytest.raises(FusionError, match="start"):
        tr.advance(index=1, stamp=1.0)
    tr.start(prior=PoseEstimate(np.zeros(3), np.eye(3), 0.0))
    with pytest.raises(FusionError, match="outside the tracked steps"):
        tr.estimate(index=3)


def test_scalar_hot_path_matches_fusion_se2():
    from fusion.trackers.base import adjoint_inv1, between1, compose1, log1

    rng = np.random.default_rng(5)
    for _ in range(200):
        a, b = rng.normal(0, [50, 50, 3], (2, 3))
        b[2] = rng.choice([b[2], 1e-7, -1e-7])
        np.testing.assert_allclose(compose1(a, b), se2.compose(a, b), atol=1e-9)
        np.testing.assert_allclose(between1(a, b), se2.between(a, b), atol=1e-9)
        np.testing.assert_allclose(log1(b), se2.log(b), atol=1e-9)
        np.testing.assert_allclose(adjoint_inv1(a), se2.adjoint(se2.inverse(a)), atol=1e-9)


def test_solver_failure_is_survived_counted_and_flagged(monkeypatch):
    from fusion.health import SOLVER_FAILURE

    tr = FactorGraphTracker()
    cov = np.diag([0.01, 0.01, 1e-4])
    feed(tr, [meas([0.2, 0, 0], cov, t - 1, t) for t in range(1, 6)])
    tr.estimate()
    real = tr._update
    calls = {"n": 0}

    def flaky(graph, values, ts):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("Indeterminate linear system detected")
        real(graph, values, ts)

    monkeypatch.setattr(tr, "_update", flaky)
    tr.advance(index=6, stamp=6.0)
    assert put(tr, meas([0.2, 0, 0], cov, 5, 6))
    e = tr.estimate()   # the failing update: restarted from the pending belief (5 -> 6 composed)
    assert tr.health.counters().rejected_solver == 1 and SOLVER_FAILURE in tr.health.flags()
    assert np.isfinite(e.pose).all() and e.pose[0] == pytest.approx(1.2, abs=1e-2)
    assert put(tr, meas([0.2, 0, 0], cov, 6, 7))
    assert tr.estimate().pose[0] == pytest.approx(1.4, abs=1e-2)
    assert tr.estimate(index=3).pose[0] == pytest.approx(0.6, abs=1e-2)   # before the restart
