"""The EKF's update against filterpy's and dead reckoning's, and its refusals."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.trackers import DeadReckoning, EKFTracker, exact_start
from tracker_helpers import feed, meas, nonlinear_problem, put


@pytest.mark.parametrize("backend", ["numpy", "filterpy"])
def test_ekf_keeps_the_lever_arm_on_odometry_chains(backend):
    """With a vague motion model, odometry-only filtering must equal dead reckoning's exact
    first-order propagation, translation-rotation correlation included (a plain EKF linearised
    at the fresh clone loses it)."""
    ms, _ = nonlinear_problem(12, seed=6)
    odo = [m for m in ms if m.source == "odo"]
    vague = (1e3, 1e3, 10.0)
    e = feed(EKFTracker(gate_chi2=None, process_sigma=vague, backend=backend), odo).estimate()
    d = feed(DeadReckoning(process_sigma=vague), odo).estimate()
    np.testing.assert_allclose(e.pose, d.pose, atol=1e-4)
    np.testing.assert_allclose(e.covariance, d.covariance, rtol=1e-2, atol=1e-6)
    assert abs(e.covariance[0, 2]) > 1e-3


@pytest.mark.parametrize("iterations", [1, 2])
def test_ekf_lean_update_equals_filterpys_joseph_form(iterations):
    """The numpy back-end's ``P - U U^T`` update (the Joseph form's value at the optimal gain)
    against filterpy's Joseph-form update, step by step over a nonlinear chain with keyframes,
    clone slots recycled and grown; the lean P stays exactly symmetric."""
    ms, _ = nonlinear_problem(40, seed=3, rot=0.3)
    lean, ref = (EKFTracker(slots=6, backend=b, iterations=iterations) for b in ("numpy", "filterpy"))
    for tr in (lean, ref):
        tr.start(prior=exact_start())
    for m in ms:
        for tr in (lean, ref):
            tr.advance(index=m.i1, stamp=m.t1)
            tr.add(measurement=m)
        a, b = lean.estimate(), ref.estimate()
        np.testing.assert_allclose(a.pose, b.pose, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-8, atol=1e-14)
        assert np.array_equal(lean._p, lean._p.T)
    assert lean.slots > 6 and lean.health.counters() == ref.health.counters()


def test_ekf_refuses_a_measurement_it_cannot_factor_and_goes_on(monkeypatch):
    """An innovation covariance that is not positive definite at the update: the measurement
    is refused as a solver failure, the state is left untouched, the next one is fused."""
    import fusion.trackers.ekf as ekf

    cov = np.diag([0.01, 0.01, 1e-4])
    tr = feed(EKFTracker(gate_chi2=None), [meas([0.2, 0, 0], cov, t - 1, t) for t in range(1, 4)])
    before = tr.estimate()
    real = ekf.chol3

    def broken(s):
        raise np.linalg.LinAlgError("matrix is not positive definite")

    monkeypatch.setattr(ekf, "chol3", broken)
    tr.add(measurement=meas([0.2, 0, 0], cov, 2, 3))
    after = tr.estimate()
    assert np.array_equal(after.pose, before.pose) and np.array_equal(after.covariance, before.covariance)
    assert tr.health.counters().rejected_solver == 1
    monkeypatch.setattr(ekf, "chol3", real)
    tr.advance(index=4, stamp=4.0)
    tr.add(measurement=meas([0.2, 0, 0], cov, 3, 4))
    assert tr.estimate().pose[0] > after.pose[0] + 0.1 and tr.health.counters().accepted == 4


def test_ekf_default_slots_cover_a_dgml_window_span():
    # regression: with 8 clone slots the EKF dropped DGML's 19-step window measurements as stale
    from fusion.types import Measurement

    ekf = EKFTracker()
    ekf.start(prior=exact_start(0.0), index=0)
    for t in range(1, 20):
        ekf.advance(index=t, stamp=t / 15.0)
    m = Measurement(mean=[3.0, -1.0, 0.05], covariance=np.diag([0.01, 0.01, 1e-5]), i0=0, i1=19,
                    t0=0.0, t1=19 / 15.0, source="dgml")
    assert put(ekf, m)
    assert np.allclose(ekf.estimate(index=19).pose, [3.0, -1.0, 0.05], atol=0.05)
