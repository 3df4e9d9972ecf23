"""eval.metrics: the paper's L1 accuracies, ATE/RPE (checked against evo), NEES and coverage."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from eval import metrics
from eval.errors import EvalError
from fusion import se2

finite = st.floats(-200.0, 200.0, allow_nan=False)
pose_arrays = st.integers(2, 30).flatmap(
    lambda n: st.tuples(arrays(np.float64, (n, 3), elements=finite),
                        arrays(np.float64, (n, 3), elements=finite)))


def _random_walk(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    steps = rng.normal(0.0, 1.0, (n - 1, 3)) * np.array([scale, scale, 0.05])
    return se2.cumulative_compose(steps, start=rng.normal(0, 10, 3))


def test_l1_matches_hand_computed_values():
    pred = np.array([[1.0, 2.0, 0.1], [0.0, 0.0, np.pi - 0.01]])
    truth = np.array([[0.0, 0.0, 0.0], [1.0, -1.0, -np.pi + 0.01]])
    acc = metrics.paper_accuracy([(pred, truth)])
    assert acc.steps == 2
    assert acc.trans_mm == pytest.approx((3.0 + 2.0) / 2)
    # the second angle difference wraps to 0.02 rad, not 2 pi - 0.02
    assert acc.rot_deg == pytest.approx((np.degrees(0.1) + np.degrees(0.02)) / 2)


def test_paper_accuracy_pools_steps_not_sequences():
    a = (np.zeros((1, 3)), np.array([[3.0, 0.0, 0.0]]))
    b = (np.zeros((3, 3)), np.zeros((3, 3)))
    acc = metrics.paper_accuracy([a, b])
    assert acc.trans_mm == pytest.approx(3.0 / 4)  # a per-sequence mean would give 1.5


@settings(max_examples=60, deadline=None)
@given(pose_arrays)
def test_l1_properties(pair):
    p, q = pair
    t, r = metrics.l1_errors(p, q)
    t2, r2 = metrics.l1_errors(q, p)
    np.testing.assert_allclose(t, t2)
    np.testing.assert_allclose(r, r2, atol=1e-9)
    assert np.all(t >= 0) and np.all(r >= 0) and np.all(r <= 180.0 + 1e-9)
    z_t, z_r = metrics.l1_errors(p, p)
    assert np.all(z_t == 0) and np.all(z_r == 0)


@settings(max_examples=60, deadline=None)
@given(pose_arrays, arrays(np.float64, (3,), elements=finite))
def test_rpe_invariant_to_a_common_left_transform(pair, g):
    est, ref = pair
    r1 = metrics.rpe(est, ref)
    g = g[None, :]
    r2 = metrics.rpe(se2.compose(g, est), se2.compose(g, ref))
    np.testing.assert_allclose(r1.trans_mm, r2.trans_mm, atol=1e-6)
    np.testing.assert_allclose(r1.rot_deg, r2.rot_deg, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(pose_arrays)
def test_ate_zero_on_self_and_symmetric(pair):
    est, ref = pair
    assert metrics.ate(ref, ref).trans_rmse == 0.0
    a, b = metrics.ate(est, ref), metrics.ate(ref, est)
    assert a.trans_rmse == pytest.approx(b.trans_rmse)
    assert a.rot_rmse == pytest.approx(b.rot_rmse)


def test_constant_offset_gives_known_ate_and_zero_rpe():
    ref = _random_walk(np.random.default_rng(0), 50)
    est = ref + np.array([3.0, 4.0, 0.0])  # a pure translation in the world frame
    assert metrics.ate(est, ref).trans_rmse == pytest.approx(5.0)
    est_world = se2.compose(np.array([[3.0, 4.0, 0.3]]), ref)  # a fixed world-frame offset
    assert metrics.rpe(est_world, ref).trans_rmse < 1e-9
    assert metrics.rpe(est_world, ref).rot_rmse < 1e-9


@pytest.mark.parametrize("delta,all_pairs", [(1, False), (5, False), (4, True)])
def test_ate_rpe_match_evo(delta, all_pairs):
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.core.trajectory import PoseTrajectory3D

    rng = np.random.default_rng(delta)
    ref = _random_walk(rng, 80)
    est = se2.compose(ref, rng.normal(0, 1, (80, 3)) * np.array([2.0, 2.0, 0.03]))

    def traj(p):
        m = np.repeat(np.eye(4)[None], len(p), axis=0)
        m[:, :2, :2] = se2.to_matrix(p)[:, :2, :2]
        m[:, :2, 3] = p[:, :2]
        return PoseTrajectory3D(poses_se3=list(m), timestamps=np.arange(len(p)) / 15.0)

    stat = evo_metrics.StatisticsType.rmse
    rel = evo_metrics.PoseRelation
    for relation, ours_ape, ours_rpe in [
        (rel.translation_part, metrics.ate(est, ref).trans_rmse,
         metrics.rpe(est, ref, delta=delta, all_pairs=all_pairs).trans_rmse),
        (rel.rotation_angle_deg, metrics.ate(est, ref).rot_rmse,
         metrics.rpe(est, ref, delta=delta, all_pairs=all_pairs).rot_rmse),
    ]:
        ape = evo_metrics.APE(relation)
        ape.process_data((traj(ref), traj(est)))
        rpe = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_metrics.Unit.frames,
                              all_pairs=all_pairs)
        rpe.process_data((traj(ref), traj(est)))
        assert ours_ape == pytest.approx(ape.get_statistic(stat), rel=1e-9, abs=1e-9)
        assert ours_rpe == pytest.approx(rpe.get_statistic(stat), rel=1e-9, abs=1e-9)


def test_nees_of_a_consistent_estimator_is_chi_square_3():
    rng = np.random.default_rng(1)
    n = 20000
    ref = _random_walk(rng, n, scale=3.0)
    sigma = np.array([2.0, 1.0, 0.02])
    corr = np.array([[1.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 1.0]])
    cov = corr * np.outer(sigma, sigma)
    xi = rng.multivariate_normal(np.zeros(3), cov, size=n)
    est = se2.compose(ref, se2.exp(-xi))  # ref = est * exp(xi) with xi ~ N(0, cov)
    v = metrics.nees(est, np.broadcast_to(cov, (n, 3, 3)), ref)
    c = metrics.consistency(v)
    assert c["anees"] == pytest.approx(3.0, abs=0.1)
    assert c["coverage95"] == pytest.approx(0.95, abs=0.01)
    # an overconfident covariance (10x too small) is caught
    c2 = metrics.consistency(metrics.nees(est, np.broadcast_to(cov / 10, (n, 3, 3)), ref))
    assert c2["anees"] > 20 and c2["coverage95"] < 0.5


def test_tracking_metrics_and_pooling():
    rng = np.random.default_rng(2)
    ref = _random_walk(rng, 40)
    est = se2.compose(ref, rng.normal(0, 0.5, (40, 3)) * np.array([1, 1, 0.01]))
    cov = np.broadcast_to(np.diag([0.25, 0.25, 1e-4]), (40, 3, 3))
    row = metrics.tracking_metrics(est, cov, ref)
    assert set(row) == {"ate_trans_mm", "ate_rot_deg", "rpe_trans_mm", "rpe_rot_deg",
                        "anees", "coverage95", "steps"}
    assert row["steps"] == 40
    pooled = metrics.pool_tracking([(est, cov, ref), (est, cov, ref)])
    assert pooled["ate_trans_mm"] == pytest.approx(row["ate_trans_mm"])
    assert pooled["steps"] == 80


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(EvalError, match=r"\(T, 3\)"):
        metrics.ate(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(EvalError, match="differ in length"):
        metrics.ate(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(EvalError, match="NaN"):
        metrics.l1_errors(np.full((2, 3), np.nan), np.zeros((2, 3)))
    with pytest.raises(EvalError, match="covariance"):
        metrics.nees(np.zeros((2, 3)), np.zeros((2, 2, 2)), np.zeros((2, 3)))
    with pytest.raises(EvalError, match="no sequences"):
        metrics.paper_accuracy([])


def test_nees_agrees_with_fusion_consistency():
    consistency = pytest.importorskip("fusion.consistency")
    rng = np.random.default_rng(5)
    ref = _random_walk(rng, 50)
    est = se2.compose(ref, rng.normal(0, 1, (50, 3)) * [1, 1, 0.02])
    a = rng.normal(0, 1, (50, 3, 3))
    cov = a @ np.swapaxes(a, 1, 2) + np.eye(3) * 0.1
    ours = metrics.nees(est, cov, ref)
    theirs = consistency.nees(consistency.pose_errors(est, ref), cov)
    np.testing.assert_allclose(ours, theirs, rtol=1e-9)
    assert metrics.consistency(ours)["coverage95"] == pytest.approx(consistency.coverage(theirs))
