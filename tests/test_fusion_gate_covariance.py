"""Gate -> covariance model: recovers known laws, calibrates NEES, picks by held-out evidence."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusion.consistency import (coverage, measurement_error, nees, nees_interval, pose_errors, summarize,
                                true_motion)
from fusion.errors import FusionError
from fusion.gate_covariance import GateCovarianceModel


def synthetic(n: int, *, seed: int, law: str = "smooth", both_bad: float = 1.0):
    """Residuals whose sd follows a known function of alpha and span (random walk in span)."""
    rng = np.random.default_rng(seed)
    alpha = 1.0 / (1.0 + np.exp(-rng.normal(-1.0, 1.2, n)))
    spans = rng.integers(1, 6, n)
    if law == "smooth":      # image share high -> larger error (tactile is the better sensor)
        sd_xy = 0.2 * np.exp(0.8 * np.log(alpha / (1 - alpha)))
    else:                    # a step at alpha = 0.3: not quadratic in logit, but monotone
        sd_xy = np.where(alpha < 0.3, 0.1, 0.6)
    sd = np.column_stack([sd_xy, 1.5 * sd_xy, 0.004 * np.ones(n)]) * np.sqrt(spans)[:, None]
    return alpha, rng.normal(size=(n, 3)) * sd * both_bad, spans, sd


def test_quadratic_law_recovered_and_calibrated_on_held_out_rows():
    a, r, s, sd = synthetic(4000, seed=1)
    m = GateCovarianceModel.fit(alpha=a, residuals=r, spans=s)
    assert m.kind == "logit_quadratic"
    assert set(m.heldout_loglik) == {"logit_quadratic", "binned", "constant"}
    assert m.heldout_loglik["logit_quadratic"] > m.heldout_loglik["binned"] > m.heldout_loglik["constant"]
    np.testing.assert_allclose(m.coef[0][1], 1.6, atol=0.1)   # log var slope = 2 * 0.8
    np.testing.assert_allclose(m.span_power, 1.0, atol=0.1)
    a2, r2, s2, sd2 = synthetic(3000, seed=2)                  # held out
    cov = m.covariances(alpha=a2, spans=s2)
    above = sd2[:, 0] ** 2 > 2 * m.inflation * m.floor[0] * s2   # where the floor is not active
    assert above.mean() > 0.7
    np.testing.assert_allclose(np.sqrt(cov[above, 0, 0]) / sd2[above, 0], 1.0, atol=0.2)
    summary = summarize(r2, cov)
    assert 2.8 < summary.mean_nees < 3.2
    assert 0.93 < summary.coverage95 < 0.97


def test_binned_monotone_law_wins_on_a_step_function():
    a, r, s, _ = synthetic(4000, seed=3, law="step")
    m = GateCovarianceModel.fit(alpha=a, residuals=r, spans=s)
    assert m.kind == "binned"
    lv = np.asarray(m.knot_log_var)[:, 0]
    assert np.all(np.diff(lv) >= 0)                            # monotone in alpha
    lo = m.covariance(alpha=0.1, beta=0.9, span=1)[0, 0]
    hi = m.covariance(alpha=0.6, beta=0.4, span=1)[0, 0]
    assert 20 < hi / lo < 60                                   # (0.6 / 0.1)^2 = 36


def test_both_modalities_bad_is_invisible_to_the_gate_and_shows_in_nees():
    """The paper's gate is relative: errors 3x larger at the same alpha are not seen by the map;
    validation NEES exposes it (~27) and ``inflated`` restores calibration."""
    a, r, s, _ = synthetic(3000, seed=4)
    m = GateCovarianceModel.fit(alpha=a, residuals=r, spans=s)
    a2, r2, s2, _ = synthetic(3000, seed=5, both_bad=3.0)
    bad = np.mean(m.nees(alpha=a2, residuals=r2, spans=s2))
    assert 20 < bad < 35
    fixed = m.inflated(bad / 3.0)
    assert 2.8 < np.mean(fixed.nees(alpha=a2, residuals=r2, spans=s2)) < 3.2


def test_floor_limits_how_much_better_than_average_the_gate_may_claim():
    a, r, s, _ = synthetic(3000, seed=6)
    m = GateCovarianceModel.fit(alpha=a, residuals=r, spans=s, kind="logit_quadratic", floor_fraction=0.1)
    tiny = m.covariance(alpha=1e-6, beta=1.0 - 1e-6, span=1)   # clipped to the fitted logit range
    assert tiny[0, 0] >= m.inflation * m.floor[0] * (1 - 1e-12)
    assert np.all(np.isfinite(tiny))


def test_a_gate_that_says_nothing_selects_the_constant_law_by_groups():
    rng = np.random.default_rng(11)
    n = 3000
    alpha = rng.uniform(0.05, 0.95, n)
    groups = np.repeat(np.arange(30), n // 30)
    scale = rng.uniform(0.5, 2.0, 30)[groups]          # per-sequence error level, unrelated to alpha
    r = rng.normal(size=(n, 3)) * (scale[:, None] * [0.2, 0.2, 0.005])
    m = GateCovarianceModel.fit(alpha=alpha, residuals=r, spans=np.ones(n), groups=groups)
    assert m.kind == "constant"
    with pytest.raises(FusionError, match="groups"):
        GateCovarianceModel.fit(alpha=alpha, residuals=r, spans=np.ones(n), groups=np.zeros(n))


def test_round_trip_through_json_and_covariance_is_spd():
    for kind in ("logit_quadratic", "binned", "constant"):
        a, r, s, _ = synthetic(800, seed=7)
        m = GateCovarianceModel.fit(alpha=a, residuals=r, spans=s, kind=kind)
        back = GateCovarianceModel.from_dict(json.loads(json.dumps(m.to_dict())))
        assert back == m
        for alpha in (0.0, 0.01, 0.5, 0.99, 1.0, float("nan")):
            c = back.covariance(alpha=alpha, beta=1.0 - alpha, span=3)
            np.testing.assert_allclose(c, c.T)
            assert np.all(np.linalg.eigvalsh(c) > 0)


def test_nonfinite_gate_gives_the_most_pessimistic_covariance():
    a, r, s, _ = synthetic(2000, seed=8)
    m = GateCovarianceModel.fit(alpha=a, residuals=r, spans=s)
    worst = m.covariance(alpha=float("nan"), beta=float("nan"), span=2)
    for alpha in np.linspace(0.01, 0.99, 25):
        assert np.trace(m.covariance(alpha=alpha, beta=1 - alpha, span=2)) <= np.trace(worst) * (1 + 1e-9)


def test_without_gate_variant_and_constant_model():
    """alpha = beta = 1 (the paper's "w/o gate"): the share is 0.5 everywhere, a constant law."""
    rng = np.random.default_rng(9)
    r = rng.normal(size=(500, 3)) * [0.3, 0.3, 0.01]
    m = GateCovarianceModel.fit(alpha=np.full(500, 0.5), residuals=r, spans=np.ones(500))
    c1 = m.covariance(alpha=1.0, beta=1.0, span=1)
    np.testing.assert_allclose(np.sqrt(np.diag(c1)), [0.3, 0.3, 0.01], rtol=0.1)
    const = GateCovarianceModel.constant(variances=(0.04, 0.04, 1e-4))
    np.testing.assert_allclose(np.diag(const.covariance(alpha=0.3, beta=0.7, span=4)),
                               [0.16, 0.16, 4e-4])


def test_bad_inputs_name_the_field():
    with pytest.raises(FusionError, match="residuals"):
        GateCovarianceModel.fit(alpha=np.ones(3) * 0.5, residuals=np.zeros((3, 2)), spans=np.ones(3))
    with pytest.raises(FusionError, match="alpha must be finite"):
        GateCovarianceModel.fit(alpha=[np.nan, 0.5], residuals=np.zeros((2, 3)), spans=[1, 1])
    with pytest.raises(FusionError, match="spans"):
        GateCovarianceModel.fit(alpha=[0.5, 0.5], residuals=np.zeros((2, 3)), spans=[0, 1])
    with pytest.raises(FusionError, match="format"):
        GateCovarianceModel.from_dict({"kind": "binned"})
    d = GateCovarianceModel().to_dict()
    d["correlation"] = [[1, 0], [0, 1]]
    with pytest.raises(FusionError, match="correlation"):
        GateCovarianceModel.from_dict(d)
    with pytest.raises(FusionError, match="span"):
        GateCovarianceModel().covariance(alpha=0.5, beta=0.5, span=0)


def test_consistency_helpers_match_definitions():
    rng = np.random.default_rng(10)
    cov = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.01], [0.0, 0.01, 0.1]])
    e = rng.multivariate_normal(np.zeros(3), cov, size=20000)
    v = nees(e, np.broadcast_to(cov, (len(e), 3, 3)))
    np.testing.assert_allclose(v[0], e[0] @ np.linalg.inv(cov) @ e[0])
    assert abs(np.mean(v) - 3.0) < 0.1
    assert abs(coverage(v) - 0.95) < 0.01
    lo, hi = nees_interval(100)
    assert lo < 3.0 < hi and hi - lo < 1.5
    s = summarize(e[:100], np.broadcast_to(cov, (100, 3, 3)))
    assert s.to_dict()["n"] == 100 and isinstance(s.consistent, bool)
    est = np.array([[1.0, 2.0, 0.1]])
    truth = np.array([[1.1, 2.0, 0.1]])
    np.testing.assert_allclose(pose_errors(est, truth)[0, 0], 0.1 * np.cos(0.1), atol=1e-3)


def test_measurement_error_against_gtsam_pose2():
    """The span's true value and the tangent error of a measurement, cross-checked with
    ``gtsam.Pose2`` (between, then Logmap)."""
    gtsam = pytest.importorskip("gtsam")
    from fusion.types import Measurement

    truth = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 0.3], [4.0, 1.0, -0.4], [3.0, 5.0, 2.9]])
    m = Measurement(mean=np.array([3.2, 0.9, -0.6]), covariance=np.eye(3), i0=1, i1=3, t0=1.0, t1=3.0,
                    source="s")
    p = [gtsam.Pose2(*row) for row in truth]
    true = p[1].between(p[3])
    np.testing.assert_allclose(true_motion(m, truth), [true.x(), true.y(), true.theta()], atol=1e-12)
    want = gtsam.Pose2.Logmap(true.between(gtsam.Pose2(*m.mean)))
    np.testing.assert_allclose(measurement_error(m, truth), want, atol=1e-12)
    exact = Measurement(mean=true_motion(m, truth), covariance=np.eye(3), i0=1, i1=3, t0=1.0, t1=3.0, source="s")
    np.testing.assert_allclose(measurement_error(exact, truth), 0.0, atol=1e-12)


def test_fit_survives_heavy_tailed_residuals_and_a_still_channel():
    # regression: thousands of heavy-tailed rows made undamped Fisher scoring overflow (NaN
    # inflation), and a channel without spread made the residual correlation undefined.
    rng = np.random.default_rng(5)
    n = 20000
    alpha = rng.uniform(0.1, 0.999, n)
    res = rng.standard_t(1.2, size=(n, 3)) * np.array([0.5, 1.0, 0.02])
    spans = rng.integers(1, 20, n)
    model = GateCovarianceModel.fit(alpha=alpha, residuals=res, spans=spans)
    cov = model.covariance(alpha=0.5, beta=0.5, span=5)
    assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)
    still = res.copy()
    still[:, 2] = 0.0
    cov = GateCovarianceModel.fit(alpha=alpha, residuals=still, spans=spans).covariance(
        alpha=0.5, beta=0.5, span=5)
    assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)
