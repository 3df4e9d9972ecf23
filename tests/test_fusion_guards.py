"""Stamp and span guards; smooth() on long motion-model-only stretches; keyframes beyond the lag."""

from __future__ import annotations

import numpy as np
import pytest

from fusion import se2
from fusion.health import FUTURE_MEASUREMENT, NONINCREASING_STAMP
from fusion.trackers import DeadReckoning, EKFTracker, FactorGraphTracker, exact_start
from fusion.types import Measurement

ALL = {"graph": FactorGraphTracker, "ekf": EKFTracker, "dead_reckoning": DeadReckoning}


def meas(z, cov, i0, i1, source="odo"):
    return Measurement(mean=z, covariance=cov, i0=i0, i1=i1, t0=float(i0), t1=float(i1), source=source)


@pytest.mark.parametrize("name", ALL)
def test_a_measurement_ending_after_the_current_step_is_refused(name):
    tr = ALL[name]()
    tr.start(prior=exact_start())
    tr.advance(index=3, stamp=3.0)
    cov = np.diag([0.01, 0.01, 1e-4])
    assert not tr.add(measurement=meas([5.0, 0, 0], cov, 2, 7))
    assert tr.index == 3 and tr.health.counters().rejected_future == 1
    assert FUTURE_MEASUREMENT in tr.health.flags()
    np.testing.assert_allclose(tr.estimate().pose, 0.0, atol=1e-9)


@pytest.mark.parametrize("name", ALL)
def test_non_increasing_stamps_are_flagged_and_held(name):
    tr = ALL[name]()
    tr.start(prior=exact_start(stamp=1.0))
    for i, s in enumerate([1.1, 1.1, 0.5, 1.3, float("nan")], start=1):   # repeat, back, NaN
        tr.advance(index=i, stamp=s)
    stamps = [tr.estimate(index=i).stamp for i in range(6)]
    assert stamps == pytest.approx([1.0, 1.1, 1.1, 1.1, 1.3, 1.3])
    assert tr.health.counters().stamp_faults == 3 and NONINCREASING_STAMP in tr.health.flags()


@pytest.mark.parametrize("gap", [5, 50])
@pytest.mark.parametrize("sd", [1e-3, 3e-5])
def test_graph_smooth_never_fails_on_a_motion_model_only_stretch(gap, sd):
    """Regression: Cholesky marginals raised "Indeterminate linear system" here (issue 14)."""
    tr = FactorGraphTracker()
    tr.start(prior=exact_start())
    cov = np.diag([sd ** 2, sd ** 2, (sd / 10) ** 2])
    t = 0
    for k in range(10 + gap + 5):
        t += 1
        tr.advance(index=t, stamp=float(t))
        if not 10 <= k < 10 + gap:
            assert tr.add(measurement=meas([0.2, 0.0, 0.01], cov, t - 1, t))
    poses, covs = tr.smooth()
    assert poses.shape == (t + 1, 3) and tr.health.counters().rejected_solver == 0
    assert np.all(np.linalg.eigvalsh(covs) > 0)
    np.testing.assert_allclose(poses[10], se2.cumulative_compose(np.tile([0.2, 0.0, 0.01], (10, 1)))[-1], atol=1e-3)
    q = 25.0 * gap   # the stretch adds the motion model's variance, nothing else
    assert covs[-1][0, 0] == pytest.approx(q, rel=0.05)


def keyframe_stream(T: int, seed: int = 0):
    """Odometry every step, a 20-step sliding window (DGML-like) and three keyframe estimators
    whose keyframes live 50-200 steps; all honest (sd 0.1 mm per step-equivalent)."""
    rng = np.random.default_rng(seed)
    d = np.column_stack([rng.normal(0.2, 0.05, T), rng.normal(0.0, 0.05, T), rng.normal(0.0, 0.002, T)])
    truth = se2.cumulative_compose(d)
    kf = {f"kf{k}": (0, int(rng.integers(50, 201))) for k in range(3)}
    out = []
    for t in range(1, T + 1):
        cov = np.diag([0.01, 0.01, 1e-6])
        ms = [Measurement(mean=se2.compose(d[t - 1], rng.multivariate_normal(np.zeros(3), cov)), covariance=cov,
                          i0=t - 1, i1=t, t0=t - 1.0, t1=float(t), source="odometry")]
        w0 = max(0, t - 19)
        ms.append(Measurement(mean=se2.between(truth[w0], truth[t]), covariance=cov * 4, i0=w0, i1=t,
                              t0=float(w0), t1=float(t), source="window"))
        for name, (k, life) in kf.items():
            z = se2.compose(se2.between(truth[k], truth[t]), rng.multivariate_normal(np.zeros(3), cov))
            ms.append(Measurement(mean=z, covariance=cov * 2, i0=k, i1=t, t0=float(k), t1=float(t), source=name))
            if t - k >= life:   # renew: the current frame becomes the keyframe
                kf[name] = (t, int(rng.integers(50, 201)))
        out.append(ms)
    return out, truth


@pytest.mark.parametrize("make", [lambda: FactorGraphTracker(lag=30, keep_history=False),
                                  lambda: EKFTracker()], ids=["graph_lag30", "ekf"])
def test_no_measurement_is_dropped_as_stale_with_keyframes_older_than_the_lag(make):
    T = 600
    stream, truth = keyframe_stream(T)
    tr = make()
    tr.start(prior=exact_start())
    for t, ms in enumerate(stream, start=1):
        tr.advance(index=t, stamp=float(t))
        for m in ms:
            assert tr.add(measurement=m)
        tr.current()
    c = tr.health.counters()
    assert c.rejected_stale == 0 and c.rejected_outlier == 0 and c.accepted == sum(map(len, stream))
    est = tr.estimate()
    assert np.linalg.norm(est.pose[:2] - truth[-1][:2]) < 2.0
    if isinstance(tr, EKFTracker):
        assert tr.slots <= 32   # the window (20) + 3 keyframes + first + newest, grown from 24
