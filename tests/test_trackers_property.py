"""Property test: covariances stay symmetric positive definite over long random streams."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from fusion.trackers import EKFTracker, FactorGraphTracker, exact_start
from fusion.types import Measurement


def random_stream(rng: np.random.Generator, n: int, dropout: float, outlier: float, max_span: int):
    """(index, measurements) per step: dropouts skip steps, outliers are 100x off, spans vary,
    covariances are random SPD over six orders of magnitude."""
    t, out = 0, []
    while len(out) < n:
        t += 1 + int(rng.random() < dropout) * int(rng.integers(1, 4))
        ms = []
        for _ in range(int(rng.integers(0, 3))):
            span = int(rng.integers(1, max_span + 1))
            a = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-3, 0)
            cov = a @ a.T + np.diag([1e-4, 1e-4, 1e-7])
            z = rng.normal([0.2 * span, 0.0, 0.0], [0.1, 0.1, 0.01])
            if rng.random() < outlier:
                z = z * 100.0 + rng.normal(0, 50, 3)
            ms.append(Measurement(mean=z, covariance=cov, i0=max(t - span, 0), i1=t,
                                  t0=0.0, t1=float(t), source=f"s{span}"))
        out.append((t, ms))
    return out


def check_spd(cov: np.ndarray) -> None:
    assert np.all(np.isfinite(cov))
    np.testing.assert_allclose(cov, cov.T, rtol=1e-9, atol=1e-12)
    assert np.linalg.eigvalsh(cov)[0] > 0.0


def run(tracker, stream, every: int = 1) -> None:
    tracker.start(prior=exact_start())
    for k, (t, ms) in enumerate(stream):
        tracker.advance(index=t, stamp=float(t))
        for m in ms:
            tracker.add(measurement=m)
        if k % every == 0:
            check_spd(tracker.current()[1])
    tracker.current()   # resolves the last step's buffered measurements (robust fusion)
    c = tracker.health.counters()
    assert c.accepted + c.rejected_outlier + c.rejected_stale == sum(len(ms) for _, ms in stream)
    assert c.rejected_solver == 0


params = dict(seed=st.integers(0, 2**31 - 1), dropout=st.floats(0.0, 0.3),
              outlier=st.floats(0.0, 0.2), max_span=st.integers(1, 12))


FAST = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow],
            phases=(Phase.explicit, Phase.generate))   # no shrinking: each example is a long stream


@settings(max_examples=2, **FAST)
@given(**params)
def test_ekf_covariance_stays_spd_over_10000_updates(seed, dropout, outlier, max_span):
    stream = random_stream(np.random.default_rng(seed), 10_000, dropout, outlier, max_span)
    run(EKFTracker(slots=16), stream)


@settings(max_examples=2, **FAST)
@given(**params, robust=st.sampled_from([None, "huber", "cauchy"]))
def test_isam2_covariance_stays_spd_over_random_updates(seed, dropout, outlier, max_span, robust):
    stream = random_stream(np.random.default_rng(seed), 1000, dropout, outlier, max_span)
    run(FactorGraphTracker(lag=20, robust=robust, keep_history=False), stream, every=5)


_SPD_ENTRIES = st.lists(st.floats(-3.0, 3.0), min_size=9, max_size=9)


@settings(max_examples=80, deadline=None)
@given(entries=_SPD_ENTRIES, theta=st.floats(-10.0, 10.0), scale=st.floats(-4, 2))
def test_ekf_noise_in_scalars_is_the_rotated_covariance(entries, theta, scale):
    """``EKFTracker._noise`` (scalar arithmetic) is ``Rb C Rb^T``, exactly symmetric."""
    from fusion.trackers.ekf import _rb
    a = np.reshape(entries, (3, 3)) * 10.0 ** scale
    cov = a @ a.T + np.diag([1e-6, 1e-6, 1e-9])
    m = Measurement(mean=np.array([1.0, -2.0, theta]), covariance=cov, i0=0, i1=1, t0=0.0,
                    t1=1.0, source="x")
    got, rb = EKFTracker._noise(m), _rb(float(m.mean[2]))
    np.testing.assert_allclose(got, rb @ m.covariance @ rb.T, rtol=1e-12,
                               atol=1e-14 * float(np.abs(cov).max()))
    assert np.array_equal(got, got.T)


@settings(max_examples=60, deadline=None)
@given(z=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-4, 4)),
       var=st.floats(1e-8, 10.0))
def test_scale_covariance_in_scalars_is_the_outer_product(z, var):
    """``consistency.scale_covariance`` equals ``var w w^T``, ``w = (R(theta)^T u, 0)``."""
    from fusion.consistency import scale_covariance
    mean = np.array(z, np.float64)
    n = float(np.hypot(mean[0], mean[1]))
    got = scale_covariance(mean, var)
    if n == 0.0:
        assert np.all(got == 0.0)
        return
    c, s = np.cos(mean[2]), np.sin(mean[2])
    w = np.array([c * mean[0] / n + s * mean[1] / n, -s * mean[0] / n + c * mean[1] / n, 0.0])
    np.testing.assert_allclose(got, var * np.outer(w, w), rtol=1e-13, atol=1e-300)


def test_ekf_innovation_from_the_two_slots_block_is_the_full_form():
    """The gate's NIS from the (6, 6) block of the two linked clones equals ``y^T S^-1 y``
    with ``S`` from the full ``P H^T`` that an update computes, fresh clones included."""
    rng = np.random.default_rng(3)
    tracker = EKFTracker(slots=6)
    tracker.start(prior=exact_start())
    checked = 0
    for t, ms in random_stream(rng, 40, dropout=0.1, outlier=0.0, max_span=4):
        tracker.advance(index=t, stamp=float(t))
        for m in ms:
            if not (tracker._has(m.i0) and tracker._has(m.i1)):
                continue
            _, y, _, _, sinv = tracker._linearise(m)
            assert np.isclose(tracker._innovation(m), float(y @ sinv @ y), rtol=1e-9)
            checked += 1
            tracker._add(m)
    assert checked > 30
