"""Slip evidence from the marker field's non-rigidity (estimators.marker_field, fusion.slip):
a rigid field gives none, a sheared / partially slipping one does, at chi-square quantiles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2 as chi2_dist

import estimators_synth as S
from estimators.marker_field import nonrigid_chi2
from estimators.runner import run
from estimators.tactile_slip import TactileSlipConfig, TactileSlipEstimator
from fusion import se2, slip
from fusion.protocols import Frame
from fusion.types import Measurement

SIGMA = 0.12   # per-marker floor, mm (0.1 x a 1.2 mm marker pitch)
MOTION = np.array([0.4, -0.2, 0.05])


def _field(seed: int = 0, n: int = 80) -> tuple[np.ndarray, np.ndarray]:
    p = np.random.default_rng(seed).uniform(-6, 6, (n, 2))
    return p, se2.compose(MOTION, np.c_[p, np.zeros(n)])[:, :2]


def _evidence(p, q) -> float:
    return slip.nonrigid_evidence(*nonrigid_chi2(p, q, MOTION, sigma_mm=SIGMA, bound_mm=0.6))


def test_rigid_field_gives_no_evidence_even_with_noise_at_the_floor():
    p, q = _field()
    c2, dof = nonrigid_chi2(p, q, MOTION, sigma_mm=SIGMA, bound_mm=0.6)
    assert c2 < 1e-12 and dof == 2 * len(p) - 3 and slip.nonrigid_evidence(c2, dof) < 1e-9
    # centroid noise at the floor: chi2 about its dof, far below the 99 % quantile
    noisy = q + SIGMA * np.random.default_rng(1).standard_normal(q.shape)
    c2, dof = nonrigid_chi2(p, noisy, MOTION, sigma_mm=SIGMA, bound_mm=0.6)
    assert 0.7 * dof < c2 < 1.3 * dof and slip.nonrigid_evidence(c2, dof) < 0.01


def test_partial_slip_and_shear_give_evidence():
    p, q = _field()
    # incipient slip: the centre sticks (moves with the object), the annulus beyond 4 mm lags
    lag = np.where(np.linalg.norm(p, axis=1) > 4.0, 0.3, 0.0)
    assert _evidence(p, q - np.c_[lag, np.zeros(len(p))]) > 0.99
    # a shear growing across the patch (0.1 mm per mm along y)
    assert _evidence(p, q + np.c_[0.1 * p[:, 1], np.zeros(len(p))]) > 0.99
    # a smaller lag that stays within the floor is not evidence
    assert _evidence(p, q - np.c_[0.2 * lag, np.zeros(len(p))]) < 0.01


def test_a_mismatched_marker_counts_no_more_than_the_matching_radius():
    p, q = _field()
    wild = q.copy()
    wild[0] += 50.0
    c2, dof = nonrigid_chi2(p, wild, MOTION, sigma_mm=SIGMA, bound_mm=0.6)
    assert c2 == pytest.approx((0.6 / SIGMA) ** 2) and slip.nonrigid_evidence(c2, dof) < 1e-9
    assert nonrigid_chi2(p[:2], q[:2], MOTION, sigma_mm=SIGMA, bound_mm=0.6) == (0.0, 0.0)
    assert nonrigid_chi2(p, q, MOTION, sigma_mm=0.0, bound_mm=0.6) == (0.0, 0.0)


@pytest.mark.parametrize("dof", [3, 7, 25, 109, 400])
def test_chi2_quantile_matches_scipy(dof):
    assert slip.chi2_quantile(dof, slip.NONRIGID_Z) == pytest.approx(chi2_dist.ppf(0.99, dof), rel=3e-3)
    assert slip.chi2_quantile(dof, slip.NONRIGID_SURE_Z) == pytest.approx(chi2_dist.ppf(0.999, dof), rel=0.02)


@pytest.mark.parametrize("dof", [3, 25, 109])
def test_evidence_is_one_half_at_the_99_and_099_at_the_999_quantile(dof):
    q99, q999 = slip.chi2_quantile(dof, slip.NONRIGID_Z), slip.chi2_quantile(dof, slip.NONRIGID_SURE_Z)
    assert slip.nonrigid_evidence(q99, dof) == pytest.approx(0.5, abs=0.01)
    assert slip.nonrigid_evidence(q999, dof) == pytest.approx(0.99, abs=0.01)
    assert slip.nonrigid_evidence(dof, dof) < 0.01          # an honest field: chi2 about dof
    assert slip.nonrigid_evidence(float("nan"), dof) == 0.0 and slip.nonrigid_evidence(5.0, 0.0) == 0.0


@settings(max_examples=60, deadline=None)
@given(a=st.floats(0, 1e4), more=st.floats(0, 1e3), dof=st.integers(1, 500))
def test_evidence_is_monotone_and_in_range(a, more, dof):
    e = slip.nonrigid_evidence(a, dof)
    assert 0.0 <= e <= 1.0 and slip.nonrigid_evidence(a + more, dof) >= e


def _meas(chi2, dof, health=()):
    return Measurement(mean=np.zeros(3), covariance=np.eye(3), i0=0, i1=1, t0=0.0, t1=0.1,
                       source="tactile_markers", extras={"nonrigid_chi2": chi2, "nonrigid_dof": dof},
                       health=health)


def test_the_slip_model_reads_the_healthy_marker_fields():
    sheared, rigid = _meas(400.0, 100.0), _meas(90.0, 100.0)
    assert slip.field([rigid]) == pytest.approx((90.0, 100.0, 0.0), abs=1e-6)
    c2, dof, ev = slip.field([rigid, sheared, _meas(1e4, 100.0, health=("too_few_features",))])
    assert (c2, dof) == (400.0, 100.0) and ev > 0.99      # the flagged one does not count
    hist = [(0.0, np.zeros(3))]
    still = slip.assess(change=np.zeros(3), history=hist, measurements=[rigid])
    moving = slip.assess(change=np.zeros(3), history=hist, measurements=[rigid, sheared])
    assert still.probability < 0.01 and still.nonrigid_evidence < 1e-6
    assert moving.flag and moving.nonrigid_evidence == pytest.approx(ev) and moving.nonrigid_dof == 100.0


def _markers() -> TactileSlipEstimator:
    return TactileSlipEstimator(tactile=dict(S.TACTILE, markers=True), config=TactileSlipConfig(method="markers"))


def test_markers_estimator_rigid_sequence_gives_no_evidence():
    """Markers that move rigidly with the object (the stick phase of the synthetic gel, as in
    every simulated grasp) give chi2 far below the dof on every step: no slip evidence."""
    gt = np.c_[np.linspace(0, 1.0, 12), np.linspace(0, -0.5, 12), np.linspace(0, 0.1, 12)]
    _, ms = run(_markers(), stamps=np.arange(12) / 15.0, tactile=S.marker_frames(gt, seed=2))
    fields = [(m.extras["nonrigid_chi2"], m.extras["nonrigid_dof"]) for m in ms if slip.healthy(m)]
    assert len(fields) >= 10 and all(dof > 20 and c2 < 0.5 * dof for c2, dof in fields)
    assert max(slip.nonrigid_evidence(c2, dof) for c2, dof in fields) < 1e-9


def test_markers_estimator_partial_slip_gives_evidence():
    """The gel's outer markers left behind (they move 2 px where the centre moves 8 px, a
    sliding annulus around a sticking centre) is slip evidence from the same estimator."""
    import cv2

    still = S.marker_frames(np.zeros((1, 3)), seed=3)[0]
    h, w = still.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.hypot(u - w / 2, v - h / 2) / (0.5 * np.hypot(w, h))
    sheared = cv2.remap(still, (u - 8.0 + 6.0 * r).astype(np.float32), v, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=170)
    est = _markers()
    est.reset(first_frame=Frame(index=0, stamp=0.0, tactile=still))
    m = est.update(frame=Frame(index=1, stamp=0.1, tactile=sheared))
    assert slip.healthy(m)
    assert slip.nonrigid_evidence(m.extras["nonrigid_chi2"], m.extras["nonrigid_dof"]) > 0.5
