"""Slip as an output: the pure model (fusion.slip) and the flag through InHandTracker."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion import slip
from fusion.api import InHandTracker
from fusion.protocols import Frame
from fusion.types import Measurement, PoseEstimate

evidence = dict(motion_mm=st.floats(0, 50), motion_deg=st.floats(0, 90), rate_mm_s=st.floats(0, 50),
                rate_deg_s=st.floats(0, 90), contact_fade=st.floats(0, 1), contact_lost=st.booleans(),
                disagreement=st.booleans(), estimator_evidence=st.floats(0, 1),
                nonrigid_evidence=st.floats(0, 1))


@settings(max_examples=80, deadline=None)
@given(**evidence, more=st.floats(0, 20))
def test_probability_is_in_range_and_monotone_in_every_piece_of_evidence(more, **ev):
    p = slip.probability(**ev)
    assert 0.0 <= p <= 1.0
    for key in ("motion_mm", "motion_deg", "rate_mm_s", "rate_deg_s"):
        assert slip.probability(**{**ev, key: ev[key] + more}) >= p
    assert slip.probability(**{**ev, "contact_fade": min(1.0, ev["contact_fade"] + more / 20)}) >= p
    assert slip.probability(**{**ev, "contact_lost": True}) >= p
    assert slip.probability(**{**ev, "disagreement": True}) >= p
    assert slip.probability(**{**ev, "estimator_evidence": min(1.0, ev["estimator_evidence"] + more / 20)}) >= p
    assert slip.probability(**{**ev, "nonrigid_evidence": min(1.0, ev["nonrigid_evidence"] + more / 20)}) >= p


def test_thresholds_are_where_the_documented_evidence_says():
    still = dict(motion_mm=0.0, motion_deg=0.0)
    assert slip.probability(**still) < 0.01
    assert slip.probability(motion_mm=slip.MOTION_MM, motion_deg=0.0) == pytest.approx(0.5, abs=0.01)
    assert slip.probability(**still, contact_lost=True) >= slip.CONTACT_LOST_P
    assert slip.probability(**still, disagreement=True) < slip.THRESHOLD   # alone: never the flag


def test_motion_rate_and_contact_evidence():
    assert slip.motion(np.array([3.0, 4.0, np.pi / 2])) == pytest.approx((5.0, 90.0))
    hist = [(0.0, np.zeros(3)), (0.5, np.array([0.0, 2.0, 0.1]))]
    mm, deg = slip.rate(hist)
    assert mm == pytest.approx(4.0) and deg == pytest.approx(np.degrees(0.2))
    assert slip.rate(hist[:1]) == (0.0, 0.0) and slip.rate([hist[0], hist[0]]) == (0.0, 0.0)
    m = Measurement(mean=np.zeros(3), covariance=np.eye(3), i0=0, i1=1, t0=0.0, t1=0.1, source="s",
                    extras={"contact_fade": 1.7}, health=("contact_lost",))
    assert slip.contact([m]) == (1.0, True)
    s = slip.assess(change=np.array([3.0, 4.0, 0.0]), history=hist, measurements=[m])
    assert s.flag and s.contact_lost and s.motion_mm == pytest.approx(5.0)


class Slider:
    """Test double: the object is held still, then slips at 0.5 mm per step from ``slip_from``."""

    inputs = frozenset({"tactile"})
    name = "slider"

    def __init__(self, slip_from: int):
        self.slip_from = slip_from

    def reset(self, *, first_frame: Frame) -> None:
        self.last = first_frame

    def update(self, *, frame: Frame) -> Measurement:
        d = 0.5 if frame.index >= self.slip_from else 0.0
        m = Measurement(mean=[d, 0.0, 0.0], covariance=np.diag([0.01, 0.01, 1e-5]), i0=self.last.index,
                        i1=frame.index, t0=self.last.stamp, t1=frame.stamp, source=self.name)
        self.last = frame
        return m


@pytest.mark.parametrize("backend", ["graph", "ekf"])
def test_flag_rises_with_a_synthetic_slip_and_not_before(backend):
    tr = InHandTracker(estimators=[Slider(slip_from=30)], backend=backend)
    tac = np.zeros((4, 4), np.uint8)
    tr.start(pre_grasp_pose=np.zeros(3), covariance=np.eye(3), tactile=tac)
    states = [tr.step(tactile=tac, stamp=t / 15.0) for t in range(1, 60)]
    p = np.array([s.slip.probability for s in states])
    flags = np.array([s.slip.flag for s in states])
    assert not flags[:29].any() and p[:29].max() < 0.05
    assert flags[40:].all()
    first = int(np.argmax(flags)) + 1
    assert 30 <= first <= 35     # the rate (7.5 mm/s) raises it within a few steps
    assert np.all(np.diff(p[30:]) >= -1e-9) or p[30:].min() > 0.99
    assert states[-1].slip.motion_mm == pytest.approx(0.5 * 30, rel=0.05)
    assert states[-1].to_dict()["slip"]["flag"] is True


def _m(source, mean, sd, i0, i1, **kw):
    return Measurement(mean=mean, covariance=np.diag(np.square(sd)), i0=i0, i1=i1, t0=i0 / 15.0,
                       t1=i1 / 15.0, source=source, **kw)


def _feed(steps):
    """Run a SlipMonitor over ``steps`` = [(fused pose (3,), fused sd (3,), measurements)]."""
    mon = slip.SlipMonitor()
    out = []
    for i, (pose, sd, ms) in enumerate(steps):
        change = PoseEstimate(pose=pose, covariance=np.diag(np.square(sd)), stamp=i / 15.0)
        out.append(mon.assess(index=i, change=change, history=[], measurements=ms))
    return out


def test_estimator_seeing_motion_the_fused_estimate_cannot_explain_is_slip_evidence():
    """A precise estimator holds the fused change at zero; a wide, calibrated one sees 6 mm
    since contact (sd 1.3 mm: chi2 ~21): its own motion counts. Within its sd it adds nothing."""
    zero, still = np.zeros(3), (0.15, 0.15, 0.01)
    wide = (1.3, 1.3, 0.04)
    far = _feed([(zero, (1e-6,) * 3, []), (zero, still, [_m("markers", zero, still, 0, 1)]),
                 (zero, still, [_m("markers", zero, still, 0, 2), _m("dgml", [6.0, 0, 0], wide, 0, 2)])])
    assert far[-1].estimator_chi2 == pytest.approx(36.0 / (1.3**2 + 0.15**2), rel=1e-6)
    assert far[-1].estimator_evidence > 0.95 and far[-1].flag
    near = _feed([(zero, (1e-6,) * 3, []), (zero, still, [_m("markers", zero, still, 0, 1)]),
                  (zero, still, [_m("markers", zero, still, 0, 2), _m("dgml", [2.5, 0, 0], wide, 0, 2)])])
    assert near[-1].estimator_chi2 < 4.0 and near[-1].estimator_evidence < 0.05 and not near[-1].flag
    # a flagged measurement is not tested; a chained keyframe accumulates since contact
    flagged = _feed([(zero, (1e-6,) * 3, []),
                     (zero, still, [_m("dgml", [6.0, 0, 0], wide, 0, 1, health=("camera_noise",))])])
    assert flagged[-1].estimator_evidence == 0.0
    chain = _feed([(zero, (1e-6,) * 3, []), (zero, still, [_m("cam", [3.0, 0, 0], (0.3, 0.3, 0.01), 0, 1)]),
                   (zero, still, [_m("cam", [3.0, 0, 0], (0.3, 0.3, 0.01), 1, 2)])])
    assert chain[-1].estimator_chi2 == pytest.approx(36.0 / (2 * 0.3**2 + 0.15**2), rel=1e-6)


@settings(max_examples=40, deadline=None)
@given(chi2=st.floats(0, 100), more=st.floats(0, 50), mm=st.floats(0, 20))
def test_estimator_piece_is_monotone_and_bounded(chi2, more, mm):
    own = np.array([mm, 0.0, 0.0])
    p = slip.estimator_piece(chi2, own)
    assert 0.0 <= p <= 1.0
    assert slip.estimator_piece(chi2 + more, own) >= p
    assert slip.estimator_piece(chi2, own + [more, 0.0, 0.0]) >= p
    assert slip.estimator_piece(float("inf"), own) == 0.0
    assert slip.estimator_piece(slip.DISAGREE_CHI2, np.array([50.0, 0, 0])) == pytest.approx(0.49, abs=0.01)


@pytest.mark.parametrize("backend", ["graph", "ekf"])
def test_one_estimator_gives_no_estimator_evidence(backend):
    """The fused estimate of a single estimator is that estimator: it cannot disagree with it,
    so a fast slip raises the flag through motion and rate, never through this term."""
    tr = InHandTracker(estimators=[Slider(slip_from=5)], backend=backend)
    tac = np.zeros((4, 4), np.uint8)
    tr.start(pre_grasp_pose=np.zeros(3), covariance=np.eye(3), tactile=tac)
    states = [tr.step(tactile=tac, stamp=t / 15.0) for t in range(1, 30)]
    assert max(s.slip.estimator_chi2 for s in states) < 1.0
    assert max(s.slip.estimator_evidence for s in states) < 1e-3 and states[-1].slip.flag
