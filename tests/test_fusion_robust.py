"""Robust fusion: consensus, disagreement cover, reliability, and the real-data regression."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion import robust, se2
from fusion.health import DISAGREEMENT, DOWNWEIGHTED
from fusion.trackers import EKFTracker, FactorGraphTracker, exact_start
from fusion.trackers.base import CHI2_3_999
from fusion.types import Measurement

TRACKERS = {"graph": FactorGraphTracker, "ekf": EKFTracker}
COV = np.diag([0.01, 0.01, 1e-5])


def truth_steps(T: int, seed: int = 0, mean=(0.2, 0.05, 0.004)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.normal(mean[0], 0.05, T), rng.normal(mean[1], 0.05, T),
                            rng.normal(mean[2], 0.001, T)])


def odometry(steps, t, *, source, cov=COV, bias=(0.0, 0.0, 0.0), rng):
    z = se2.compose(steps[t - 1], rng.multivariate_normal(np.zeros(3), cov)) + np.asarray(bias)
    return Measurement(mean=z, covariance=cov, i0=t - 1, i1=t, t0=t - 1.0, t1=float(t), source=source)


def run(tracker, T, make):
    """``make(t) -> list[Measurement]`` per step; returns the tracker after the last step."""
    tracker.start(prior=exact_start())
    for t in range(1, T + 1):
        tracker.advance(index=t, stamp=float(t))
        for m in make(t):
            tracker.add(measurement=m)
        tracker.current()
    return tracker


def mahalanobis(est, pose):
    r = se2.log(se2.between(est.pose, pose))
    return float(r @ np.linalg.solve(est.covariance, r))


@pytest.mark.parametrize("name", TRACKERS)
def test_three_inputs_one_biased_follow_the_consensus_of_the_two(name):
    T, steps = 60, truth_steps(60, seed=1)
    truth = se2.cumulative_compose(steps)
    rng = np.random.default_rng(2)
    tr = run(TRACKERS[name](), T, lambda t: [
        odometry(steps, t, source="biased", bias=(0.5, 0.0, 0.0), cov=COV / 100, rng=rng),  # confident, wrong
        odometry(steps, t, source="a", rng=rng), odometry(steps, t, source="b", rng=rng)])
    est = tr.estimate()
    assert np.linalg.norm(est.pose[:2] - truth[-1][:2]) < 1.0          # biased alone: 30 mm off
    assert mahalanobis(est, truth[-1]) < CHI2_3_999
    assert tr.fusion.reliability.weight("biased") <= 0.01 < tr.fusion.reliability.weight("a") == 1.0
    c = tr.health.counters()
    assert c.disagreements == 0 and c.downweighted >= T - 1
    # only the biased input is ever refused (once nothing of it is left: reliability at the floor)
    assert c.accepted + c.rejected_outlier == 3 * T and c.accepted >= 2 * T


@pytest.mark.parametrize("name", TRACKERS)
def test_two_disagreeing_inputs_widen_the_covariance_to_cover_both_and_raise_the_flag(name):
    T, steps = 40, truth_steps(40, seed=3)
    rng = np.random.default_rng(4)
    chains = {"a": [np.zeros(3)], "b": [np.zeros(3)]}

    def make(t):
        ms = [odometry(steps, t, source="a", cov=COV / 100, rng=rng),
              odometry(steps, t, source="b", bias=(0.5, -0.3, 0.0), rng=rng)]
        for m in ms:
            chains[m.source].append(se2.compose(chains[m.source][-1], m.mean))
        return ms

    tr = run(TRACKERS[name](), T, make)
    est = tr.estimate()
    assert DISAGREEMENT in tr.health.flags() and tr.health.counters().disagreements >= T // 2
    for src in "ab":   # neither is picked: both chains lie inside the fused covariance
        assert mahalanobis(est, chains[src][-1]) < CHI2_3_999
    mid = np.linalg.norm(est.pose[:2] - chains["a"][-1][:2]) / np.linalg.norm(chains["b"][-1][:2] - chains["a"][-1][:2])
    assert 0.2 < mid < 0.8


@pytest.mark.parametrize("name", TRACKERS)
def test_reliability_decays_with_repeated_disagreement_then_recovers(name):
    T, steps = 130, truth_steps(130, seed=5)
    rng = np.random.default_rng(6)
    weights = []

    def make(t):
        bias = (0.8, 0.0, 0.0) if 10 <= t < 30 else (0.0, 0.0, 0.0)
        if tr.index > 1:
            weights.append(tr.fusion.reliability.weight("c"))
        return [odometry(steps, t, source="a", rng=rng), odometry(steps, t, source="b", rng=rng),
                odometry(steps, t, source="c", bias=bias, rng=rng)]

    tr = TRACKERS[name]()
    run(tr, T, make)
    w = np.array(weights)
    assert w[:8].min() == 1.0 and w[20:28].max() < 0.01      # decayed during the bias
    assert w[-5:].min() == 1.0                                # recovered after it ended
    from_floor = np.log(1 / robust.RELIABILITY_FLOOR) / np.log(robust.RELIABILITY_RECOVER)
    assert np.argmax(w[30:] == 1.0) < from_floor + 10


def test_tolerated_disagreement_rate_is_near_ten_percent():
    """A calibrated source fails the 99.9 % gate on ~0.1 % of its tests (heavy tails: a few
    %); one that fails on 20 % (DGML blind to rotation on a long grasp) must lose weight."""
    p = robust.tolerated_rate()
    assert 0.05 < p < 0.15
    assert robust.tolerated_rate(0.5, 1.5) > 0.35   # the old recovery kept a 37 %-wrong source


@pytest.mark.parametrize("rate,falls", [(0.03, False), (0.2, True)])
def test_reliability_follows_the_long_run_disagreement_rate(rate, falls):
    rel = robust.Reliability()
    rng = np.random.default_rng(11)
    w = []
    for _ in range(400):
        (rel.disagree if rng.random() < rate else rel.agree)("s")
        w.append(rel.weight("s"))
    mean = float(np.mean(w[100:]))
    assert (mean < 0.1) if falls else (mean > 0.7)


@pytest.mark.parametrize("name", TRACKERS)
def test_honest_wide_input_is_never_rejected_beside_a_confident_wrong_one(name):
    """Regression of the real-data finding: a marker tracker claiming 0.01 mm per step that sees
    no motion, a camera (keyframes of 50 steps, ~0.5 mm) that sees 13 mm of slip."""
    T = 150
    slip = np.tile([13.0 / T, 0.0, 0.0], (T, 1))
    truth = se2.cumulative_compose(slip)
    rng = np.random.default_rng(7)
    cam_cov = np.diag([0.25, 0.25, 1e-4])

    def make(t):
        marker = Measurement(mean=rng.normal(0, 0.01, 3) * [1, 1, 0.01], covariance=np.diag([1e-4, 1e-4, 1e-8]),
                             i0=t - 1, i1=t, t0=t - 1.0, t1=float(t), source="markers")
        k = (t - 1) // 50 * 50
        z = se2.compose(se2.between(truth[k], truth[t]), rng.multivariate_normal(np.zeros(3), cam_cov))
        cam = Measurement(mean=z, covariance=cam_cov, i0=k, i1=t, t0=float(k), t1=float(t), source="camera")
        return [marker, cam]

    tr = run(TRACKERS[name](), T, make)
    est, c = tr.estimate(), tr.health.counters()
    assert c.rejected_outlier == 0 and c.rejected_stale == 0 and c.accepted == 2 * T
    assert est.pose[0] > 6.5                        # fused followed the markers to 0.4 mm before
    assert c.disagreements > 0
    # Known limit: a tension below the gate is fused, not flagged, so the fused pose stays up to
    # ~2 mm short of the camera (measured chi2 of the truth 18.6 for both trackers)
    assert mahalanobis(est, truth[-1]) < 2 * CHI2_3_999


@settings(max_examples=60, deadline=None)
@given(chi2=st.floats(0.0, 1e9), phi=st.floats(0.1, 100.0))
def test_dcs_keeps_the_scaled_residual_inside_the_gate(chi2, phi):
    k = robust.dcs_inflation(chi2, phi)
    assert k >= 1.0 and chi2 / k <= phi * (1 + 1e-9)
    assert (k == 1.0) == (chi2 <= phi)


def test_dcs_of_an_unusable_residual_is_infinite():
    assert robust.dcs_inflation(float("inf"), 16.0) == float("inf")
    assert robust.dcs_inflation(float("nan"), 16.0) == float("inf")


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 4))
def test_mixture_covers_every_input(seed, n):
    rng = np.random.default_rng(seed)
    props = []
    for _ in range(n):
        a = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-3, 0)
        props.append((rng.normal(0, [5, 5, 0.3]), a @ a.T + 1e-6 * np.eye(3)))
    mean, cov, dev = robust.mixture(props, [1.0] * n)
    for (z, _), e in zip(props, dev):
        np.testing.assert_allclose(se2.compose(mean, se2.exp(e)), z, atol=1e-9)
        assert e @ np.linalg.solve(cov, e) <= n + 1e-6   # weight 1/n each: d_i^T C^-1 d_i <= n
    assert np.linalg.eigvalsh(cov)[0] > 0


def test_consensus_needs_a_strict_majority_and_prefers_the_most_coherent():
    chi3 = np.array([[0, 1, 50], [1, 0, 40], [50, 40, 0]], float)
    assert robust.consensus(chi3, 16.0) == (0, 1)
    chi3[0, 2] = chi3[2, 0] = 9.0     # 2 agrees with 0 as well: (0, 1) is still the more coherent
    assert robust.consensus(chi3, 16.0) == (0, 1)
    assert robust.consensus(np.array([[0, 30], [30, 0]], float), 16.0) is None
    chi4 = np.full((4, 4), 99.0)
    chi4[:2, :2] = chi4[2:, 2:] = 1.0
    assert robust.consensus(chi4, 16.0) is None      # 2 against 2: no majority


def test_downweighted_flag_and_order_independence():
    steps = truth_steps(20, seed=8)
    out = []
    for order in (1, -1):
        rng = np.random.default_rng(9)
        tr = run(FactorGraphTracker(), 20, lambda t, rng=rng, order=order: [
            odometry(steps, t, source="a", rng=rng), odometry(steps, t, source="b", rng=rng),
            odometry(steps, t, source="c", bias=(1.0, 0, 0), rng=rng)][::order])
        out.append(tr.estimate().pose)
        assert DOWNWEIGHTED in tr.health.flags()
    np.testing.assert_allclose(out[0], out[1], atol=1e-4)   # iSAM2 relinearisation order only


def test_scalar_mahalanobis_matches_numpy():
    from fusion.pose1 import mahalanobis3

    rng = np.random.default_rng(11)
    for _ in range(200):
        a = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-4, 2)
        s, r = a @ a.T + 1e-9 * np.eye(3), rng.normal(size=3)
        assert mahalanobis3(r, s) == pytest.approx(float(r @ np.linalg.solve(s, r)), rel=1e-6)
    assert mahalanobis3(np.ones(3), -np.eye(3)) == float("inf")


def _window(truth, t0, t1, *, bias, extras):
    z = se2.compose(se2.between(truth[t0], truth[t1]), np.asarray(bias, float))
    return Measurement(mean=z, covariance=COV, i0=t0, i1=t1, t0=float(t0), t1=float(t1),
                       source="window", extras=extras)


def _biased_windows(name: str, tested_as_chained: bool, monkeypatch, bias=1.0):
    """Two honest odometries and a chained window source (5-step hops, a chain term that has
    widened hop 20 by 200 x) that is 1 mm off from step 100 on: 10 sigma of its own claim for
    one hop, 0.7 sigma of its chained one."""
    if tested_as_chained:   # the rule before: tests weighed each input by its chained covariance
        monkeypatch.setattr(TRACKERS[name], "tested", lambda self, m: m)
    T, steps = 150, truth_steps(150, seed=11)
    truth = np.vstack([np.zeros((1, 3)), se2.cumulative_compose(steps)])
    rng = np.random.default_rng(12)
    extras = {"chain_b_x": 5.0, "chain_b_y": 5.0, "chain_b_theta": 5.0}

    def make(t):
        out = [odometry(steps, t, source="a", rng=rng), odometry(steps, t, source="b", rng=rng)]
        if t % 5 == 0:
            out.append(_window(truth, t - 5, t, bias=(bias, 0.0, 0.0) if t > 100 else (0.0, 0.0, 0.0),
                               extras=extras))
        return out

    return run(TRACKERS[name](), T, make)


@pytest.mark.parametrize("name", TRACKERS)
def test_a_chained_input_is_tested_by_its_claim_for_one_hop(name, monkeypatch):
    """The chain term widens a hop so that a chain of them claims its correlated error; one
    window tested against the others over a common span involves no chain, so the robust step
    weighs the test by the first-hop claim (``fusion.consistency.first_hop``) and fuses the
    chained covariance. The same biased windows pass every test under their chained claim."""
    tr = _biased_windows(name, False, monkeypatch)
    honest = _biased_windows(name, False, monkeypatch, bias=0.0)
    assert honest.health.counters().downweighted == 0
    assert tr.health.counters().downweighted >= 8 and tr.fusion.reliability.weight("window") < 0.5
    pull = float(np.linalg.norm(tr.estimate().pose[:2] - honest.estimate().pose[:2]))
    monkeypatch.undo()
    old = _biased_windows(name, True, monkeypatch)
    assert old.health.counters().downweighted == 0 and old.fusion.reliability.weight("window") == 1.0
    old_pull = float(np.linalg.norm(old.estimate().pose[:2] - honest.estimate().pose[:2]))
    assert pull < 0.25 * old_pull, (pull, old_pull)


def test_first_hop_claim_is_the_chain_model_at_hop_zero_plus_the_hops_own_scale_share():
    from fusion.consistency import SCALE_VAR, chain_factor, first_hop

    z = np.array([3.0, 4.0, 0.1])
    extras = {"chain_a_x": 2.0, "chain_a_theta": 3.0, "chain_b_x": 0.5, "scale_sigma": 0.01}
    m = Measurement(mean=z, covariance=COV, i0=0, i1=5, t0=0.0, t1=5.0, source="s", extras=extras)
    f = first_hop(m)
    np.testing.assert_allclose(chain_factor(extras, 0), [2.0, 1.0, 3.0])
    assert f.extras[SCALE_VAR] == pytest.approx(0.01 ** 2 * 25.0)
    # the scale share lies along the measured translation (rotated into the tangent of z)
    np.testing.assert_allclose(np.diag(f.covariance)[2], 3.0 * COV[2, 2])
    assert np.trace(f.covariance[:2, :2]) == pytest.approx(2.0 * COV[0, 0] + COV[1, 1] + 0.01 ** 2 * 25.0)
    # the scalar arithmetic is the numpy composition of the chain term and the scale share
    from fusion.consistency import chain_scaled, scale_covariance
    np.testing.assert_allclose(f.covariance, chain_scaled(COV, chain_factor(extras, 0))
                               + scale_covariance(z, 0.01 ** 2 * 25.0), rtol=1e-12, atol=1e-18)
    assert np.array_equal(f.covariance, f.covariance.T)   # exactly: derived values are not re-checked
    assert not f.covariance.flags.writeable and f.i0 == 0 and f.i1 == 5 and f.source == "s"
    plain = dataclasses.replace(m, extras={})
    assert first_hop(plain) is plain                  # no chain, no scale: the measurement itself
    lost = dataclasses.replace(m, covariance=np.diag([1e6, 1e6, 10.0]))
    assert first_hop(lost) is lost                    # a lost measurement is tested as it is
