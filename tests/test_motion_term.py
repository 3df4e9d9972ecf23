"""A learned source's motion term: its math, its fit, its file form and the trackers' regressor."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators import motion_term as mt
from estimators.chain_calibration import ChainTerm, with_chain
from estimators.errors import EstimatorError
from fusion import se2
from fusion.consistency import MOTION_K, MOTION_S2, first_hop, motion_scaled, window_motion
from fusion.trackers import EKFTracker, FactorGraphTracker, exact_start
from fusion.types import Measurement

COV = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 4e-4]])
TERM = ChainTerm(a=(1.0, 1.0, 2.0), b=(0.0, 0.0, 0.1), motion_s2=(0.25, 0.5, 0.1), motion_k=(0.5, 0.8, 0.3))


def window(z, i0=0, i1=19, cov=COV, term=TERM):
    m = Measurement(mean=np.asarray(z, float), covariance=cov, i0=i0, i1=i1, t0=float(i0),
                    t1=float(i1), source="dgml")
    return with_chain(m, term)


STEP = np.array([0.2, 0.0, np.radians(1.0)])   # odometry turning 1 deg a step


def _turning(tr, odo: np.ndarray, keyframe: int | None = None):
    """``tr`` fed steps 1-19 of :data:`STEP` odometry (covariance ``odo``), each step resolved
    but the last; with ``keyframe``, a keyframe source anchored there as well (4 ``odo``)."""
    tr.start(prior=exact_start())
    for t in range(1, 20):
        tr.advance(index=t, stamp=float(t))
        tr.add(measurement=Measurement(mean=STEP, covariance=odo, i0=t - 1, i1=t, t0=t - 1.0,
                                       t1=float(t), source="odometry"))
        if keyframe is not None and t > keyframe:
            z = se2.cumulative_compose(np.tile(STEP, (t - keyframe, 1)))[-1]
            tr.add(measurement=Measurement(mean=z, covariance=4 * odo, i0=keyframe, i1=t,
                                           t0=float(keyframe), t1=float(t), source="keyframes"))
        if t < 19:
            tr.current()
    return tr


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-30.0, 30.0), min_size=3, max_size=3),
       st.lists(st.floats(0.0, 5.0), min_size=3, max_size=3))
def test_motion_scaled_is_s_c_s_plus_the_motion_share(motion, var):
    m = window([1.0, -2.0, 0.1])
    got = motion_scaled(m, motion, var)
    s = np.sqrt(TERM.motion_s2)
    want = COV * np.outer(s, s) + np.diag(np.square(TERM.motion_k) * (np.square(motion) + var))
    np.testing.assert_allclose(got.covariance, want, rtol=1e-12, atol=1e-15)
    assert np.array_equal(got.covariance, got.covariance.T)


def test_without_a_term_or_information_nothing_changes():
    plain = window([1.0, 0.0, 0.0], term=None)
    assert motion_scaled(plain, [5.0, 5.0, 0.5], [0, 0, 0]) is plain
    lost = window([1.0, 0.0, 0.0], cov=np.diag([1e6, 1e6, 10.0]))
    assert motion_scaled(lost, [5.0, 5.0, 0.5], [0, 0, 0]) is lost


def test_window_motion_is_the_measurement_alone_or_the_information_mean():
    z, c = np.array([2.0, 1.0, 0.2]), np.diag([1.0, 1.0, 0.01])
    est, var = window_motion(z, c)
    np.testing.assert_allclose(est, z) and np.testing.assert_allclose(var, np.diag(c))
    b, v = np.array([4.0, 1.0, 0.3]), np.diag([1e-6, 1.0, 0.01])
    est, var = window_motion(z, c, b, v)
    assert est[0] == pytest.approx(4.0, abs=1e-4) and var[0] == pytest.approx(1e-6, rel=1e-3)
    assert est[1] == pytest.approx(1.0) and est[2] == pytest.approx(0.25) and var[2] == pytest.approx(0.005)


def test_fit_recovers_the_law_it_was_drawn_from():
    rng = np.random.default_rng(0)
    n = 4000
    var = rng.uniform(0.5, 2.0, (n, 3))
    motion = np.abs(rng.normal(0.0, 3.0, (n, 3)))
    s2, k = np.array([0.2, 0.5, 1.0]), np.array([0.3, 0.2, 0.6])
    err = rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(s2 * var + (k * motion) ** 2)
    got_s2, got_k, rec = mt.fit_motion(err, var, motion, widen_only=False)
    np.testing.assert_allclose(got_s2, s2, rtol=0.15)
    np.testing.assert_allclose(got_k, k, rtol=0.15)
    assert all(r["nees_after"] == pytest.approx(1.0, abs=0.1) for r in rec)
    with pytest.raises(EstimatorError, match="at least"):
        mt.fit_motion(err[:10], var[:10], motion[:10])


def test_chain_term_carries_the_motion_term_through_its_file_form():
    d = TERM.to_dict()
    assert d["motion"] == {"s2": [0.25, 0.5, 0.1], "k": [0.5, 0.8, 0.3]}
    assert ChainTerm.from_dict(d) == TERM
    assert {*MOTION_S2, *MOTION_K} <= set(TERM.extras())
    assert "motion" not in ChainTerm().to_dict() and not set(MOTION_K) & set(ChainTerm().extras())
    with pytest.raises(EstimatorError, match="motion"):
        ChainTerm.from_dict({**d, "motion": {"s2": [1, 1, 1], "kk": [0, 0, 0]}})
    with pytest.raises(EstimatorError, match="motion_k"):
        ChainTerm(motion_k=(-0.1, 0.0, 0.0))


def test_with_true_motion_uses_the_true_window():
    truth = se2.cumulative_compose(np.tile([0.5, 0.0, 0.01], (20, 1)))
    m = window([9.0, 0.5, 0.15], i0=0, i1=19)
    got = mt.with_true_motion(m, truth)
    true = se2.between(truth[0], truth[19])
    want = motion_scaled(m, np.abs(true), np.zeros(3))
    np.testing.assert_allclose(got.covariance, want.covariance)


@pytest.mark.parametrize("tracker", [FactorGraphTracker, EKFTracker])
def test_trackers_regress_on_their_belief_over_the_window(tracker):
    """Precise odometry turning 1 deg a step: the window 0 -> 19 under-reads the turn (DGML's
    trait), and its claimed rotation variance is s2 C + k^2 (true turn)^2, the regressor being the
    belief over steps 0 .. 18 extrapolated to 19 steps, not the window's own short reading."""
    tr = _turning(tracker(), np.diag([1e-6, 1e-6, 1e-10]))
    true = se2.cumulative_compose(np.tile(STEP, (19, 1)))[-1]
    short = dataclasses.replace(window(true), mean=true * np.array([1.0, 1.0, 0.5]))
    got = tr._motion_termed(short)
    want = TERM.motion_s2[2] * COV[2, 2] + (TERM.motion_k[2] * true[2]) ** 2
    assert got.covariance[2, 2] == pytest.approx(want, rel=0.01)
    alone = motion_scaled(short, *window_motion(short.mean, short.covariance))
    assert alone.covariance[2, 2] < 0.5 * got.covariance[2, 2]   # its own reading: too little
    # fused with the widened claim, tested by the gate law's first-hop claim (without the term)
    assert tr.add(measurement=short)
    pending = tr._pending[-1]
    assert pending.covariance[2, 2] > got.covariance[2, 2]       # chain term on top of the motion term
    np.testing.assert_allclose(tr.tested(pending).covariance, first_hop(short).covariance)


def test_widen_only_fit_holds_s2_at_one():
    rng = np.random.default_rng(1)
    n = 3000
    var, motion = rng.uniform(0.5, 2.0, (n, 3)), np.abs(rng.normal(0.0, 3.0, (n, 3)))
    k = np.array([0.3, 0.0, 0.5])
    err = rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(var + (k * motion) ** 2)
    s2, got_k, rec = mt.fit_motion(err, var, motion)
    assert s2 == (1.0, 1.0, 1.0)
    np.testing.assert_allclose(got_k, k, atol=0.06)
    assert rec[0]["nees_top10_after"] < rec[0]["nees_top10_before"]


def _grasps(n_grasps, rng, k=0.3):
    """Synthetic DGML windows (19 steps) whose rotation error grows with the true turn."""
    out = []
    for _ in range(n_grasps):
        steps = np.column_stack([rng.normal(0.1, 0.05, 96), rng.normal(0.0, 0.05, 96),
                                 rng.normal(0.0, 0.01, 96)])
        truth = se2.cumulative_compose(np.vstack([np.zeros(3), steps]))
        ms = []
        for i0 in range(0, 77, 19):
            t = se2.between(truth[i0], truth[i0 + 19])
            sd = np.sqrt(np.diag(COV) + (np.array([0.0, 0.0, k]) * np.abs(t)) ** 2)
            ms.append(Measurement(mean=t + rng.normal(0.0, 1.0, 3) * sd, covariance=COV, i0=i0,
                                  i1=i0 + 19, t0=float(i0), t1=i0 + 19.0, source="dgml"))
        out.append({"truth": truth, "meas": {"dgml": ms}})
    return out


def test_the_chain_pass_fits_a_motion_term_then_the_chain_term_on_top():
    from eval.pipelines.calibrate_chain import fit_motion_only, fit_terms

    grasps = _grasps(30, np.random.default_rng(5))
    models, record = fit_terms(grasps, {}, motion_sources=("dgml",))
    term = models["dgml"].chain
    assert term.motion_s2 == (1.0, 1.0, 1.0) and term.motion_k[2] == pytest.approx(0.3, abs=0.1)
    assert record["dgml"]["motion_fit"][2]["nees_top10_after"] < record["dgml"]["motion_fit"][2]["nees_top10_before"]
    assert ChainTerm.from_dict(record["dgml"]["chain"]) == term
    only, rec = fit_motion_only(grasps, models)
    assert only["dgml"].chain.a == term.a and only["dgml"].chain.motion_k[2] == pytest.approx(term.motion_k[2])
    few, record = fit_terms(_grasps(3, np.random.default_rng(6)), {}, motion_sources=("dgml",))
    assert not few["dgml"].chain.has_motion and "skipped" in record["dgml"]["motion_fit"][0]


@pytest.mark.parametrize("flag", ["--motion-only", "--motion-term", "--learned-only"])
def test_the_chain_pipeline_refuses_a_dgml_flag_without_a_checkpoint(flag, tmp_path):
    from eval.pipelines.calibrate_chain import main

    out = tmp_path / "out.json"
    with pytest.raises(SystemExit, match="--checkpoint"):
        main([str(tmp_path), "--calibration", str(tmp_path / "in.json"), flag, "--out", str(out)])
    assert not out.exists()


class _CountingSmoother:
    """iSAM2 seen through a proxy that counts its joint marginal queries."""

    def __init__(self, inner) -> None:
        self.inner, self.joint_queries = inner, 0

    def jointMarginalCovariance(self, keys):  # noqa: N802 (gtsam's name)
        self.joint_queries += 1
        return self.inner.jointMarginalCovariance(keys)


def _window_step_queries(share: bool) -> tuple[int, np.ndarray, np.ndarray]:
    """Steps 1-19 of odometry and of a keyframe source anchored at 5, then at step 19 a DGML
    window 2 -> 19 beside them: joint queries that step, and the fused pose and covariance.
    ``share=False``: the motion term's query on its own (the code before the shared query)."""
    tr = _turning(FactorGraphTracker(), np.diag([1e-4, 1e-4, 1e-8]), keyframe=5)
    counting = _CountingSmoother(tr._isam())
    tr._isam = lambda: counting
    if not share:
        tr._motion_termed = lambda m: super(FactorGraphTracker, tr)._motion_termed(m)
    true = se2.cumulative_compose(np.tile(STEP, (17, 1)))[-1]   # from step 2: not the pinned start
    tr.add(measurement=window(true * np.array([1.0, 1.0, 0.8]), i0=2, i1=19))
    pose, cov = tr.current()
    return counting.joint_queries, pose, cov


def test_graph_window_step_takes_one_joint_query_for_the_motion_term_and_the_tests():
    """The motion term's belief over the window and the step's projections onto the common
    anchor share one Bayes-tree joint query; the fused result is the one of two queries."""
    shared, pose, cov = _window_step_queries(share=True)
    alone, pose0, cov0 = _window_step_queries(share=False)
    assert (shared, alone) == (1, 2)
    np.testing.assert_allclose(pose, pose0, atol=1e-9)
    np.testing.assert_allclose(cov, cov0, rtol=1e-7, atol=1e-15)
