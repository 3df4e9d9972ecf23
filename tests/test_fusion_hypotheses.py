"""Stick or slip (fusion.hypotheses): the mixture's moments, and the tracker that follows a slip
hypothesis without the contact-bound estimators."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion import InHandTracker, se2
from fusion.hypotheses import mixture_arrays
from fusion.protocols import Frame
from fusion.types import Measurement

coord = st.floats(-20.0, 20.0)
sd = st.floats(0.01, 3.0)


@settings(max_examples=60, deadline=None)
@given(a=st.tuples(coord, coord), b=st.tuples(coord, coord), sa=sd, sb=sd, p=st.floats(0.0, 1.0))
def test_mixture_of_translations_has_the_exact_moments(a, b, sa, sb, p):
    """Without rotation the tangent is the plane: the law of total mean and variance."""
    pa, pb = np.array([*a, 0.0]), np.array([*b, 0.0])
    ca, cb = np.diag([sa**2, sa**2, 1e-4]), np.diag([sb**2, sb**2, 1e-4])
    mean, cov = mixture_arrays(pa, ca, pb, cb, p)
    d = pb - pa
    np.testing.assert_allclose(mean, pa + p * d, atol=1e-9)
    np.testing.assert_allclose(cov, (1 - p) * ca + p * cb + p * (1 - p) * np.outer(d, d), atol=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


@settings(max_examples=40, deadline=None)
@given(a=st.tuples(coord, coord, st.floats(-3.0, 3.0)), b=st.tuples(coord, coord, st.floats(-0.3, 0.3)))
def test_mixture_ends_are_the_tracks(a, b):
    pa = np.array(a)
    pb = se2.compose(pa, np.array(b))
    ca, cb = np.diag([0.1, 0.2, 1e-3]), np.diag([1.0, 2.0, 1e-2])
    m0, c0 = mixture_arrays(pa, ca, pb, cb, 0.0)
    np.testing.assert_array_equal(m0, pa)
    np.testing.assert_array_equal(c0, ca)
    m1, c1 = mixture_arrays(pa, ca, pb, cb, 1.0)
    np.testing.assert_allclose(se2.log(se2.between(m1, pb)), 0.0, atol=1e-9)
    np.testing.assert_allclose(c1, cb, atol=1e-12)


class Moving:
    """A wide camera-like estimator: ``rate`` mm a step along x from ``from_step`` on."""

    name, inputs, contact_bound = "camera_like", frozenset({"tactile"}), False

    def __init__(self, rate: float, from_step: int, sd: float = 0.3) -> None:
        self.rate, self.from_step, self.sd = rate, from_step, sd

    def reset(self, *, first_frame: Frame) -> None:
        self.last = first_frame

    def update(self, *, frame: Frame) -> Measurement:
        d = self.rate if frame.index >= self.from_step else 0.0
        m = Measurement(mean=[d, 0.0, 0.0], covariance=np.diag([self.sd**2, self.sd**2, 1e-4]),
                        i0=self.last.index, i1=frame.index, t0=self.last.stamp, t1=frame.stamp,
                        source=self.name)
        self.last = frame
        return m


class Gel(Moving):
    """Printed markers: precise, and they see the gel, which stays put when the object slides."""

    name, contact_bound = "gel_markers", True

    def __init__(self) -> None:
        super().__init__(rate=0.0, from_step=0, sd=0.03)


def _run(estimators, backend, steps=40):
    tr = InHandTracker(estimators=estimators, backend=backend)
    tac = np.zeros((4, 4), np.uint8)
    tr.start(pre_grasp_pose=np.zeros(3), covariance=np.eye(3), tactile=tac)
    return tr, [tr.step(tactile=tac, stamp=t / 15.0) for t in range(1, steps + 1)]


@pytest.mark.parametrize("backend", ["graph", "ekf"])
def test_a_slide_the_gel_cannot_see_moves_the_estimate(backend):
    """The object slides 0.3 mm a step from step 10 (18 mm in all); the gel markers hold the
    stick track near zero, the slip probability rises from the camera's unexplained motion, and
    the output follows the slip track: what the stick track alone would not tell a planner."""
    _, states = _run([Gel(), Moving(rate=0.3, from_step=10)], backend)
    last = states[-1]
    assert last.hypotheses is not None and last.hypotheses.weight > 0.9
    assert abs(last.hypotheses.stick.pose[0]) < 1.0          # the gel's track: it did not move
    assert last.hypotheses.slip.pose[0] == pytest.approx(0.3 * 31, rel=0.05)
    assert last.change.pose[0] > 0.9 * last.hypotheses.slip.pose[0]
    # the mixture's spread carries the two tracks' gap: w (1 - w) d^2 on top of their own
    w, h = last.hypotheses.weight, last.hypotheses
    d = h.slip.pose[0] - h.stick.pose[0]
    assert last.change.covariance[0, 0] >= w * (1 - w) * d**2 + min(h.stick.covariance[0, 0], h.slip.covariance[0, 0])
    assert states[5].hypotheses.weight < 0.05                 # before the slide: the stick track
    assert abs(states[5].change.pose[0]) < 1e-3


@pytest.mark.parametrize("backend", ["graph", "ekf"])
def test_without_a_contact_bound_estimator_nothing_changes(backend):
    a, sa = _run([Moving(rate=0.3, from_step=10)], backend)
    b, sb = _run([Moving(rate=0.3, from_step=10), Moving(rate=0.3, from_step=10, sd=0.5)], backend)
    assert all(s.hypotheses is None for s in sa + sb)
    assert a._hypothesis is None and b._hypothesis is None


@pytest.mark.parametrize("backend", ["graph", "ekf"])
def test_stick_agrees_and_smooth_mixes_with_the_online_weights(backend):
    """Both see the same still object: the two tracks agree and the slip weight stays low;
    ``smooth`` mixes the two smoothed tracks with the weights used online."""
    tr, states = _run([Gel(), Moving(rate=0.0, from_step=0)], backend, steps=20)
    assert max(s.hypotheses.weight for s in states) < 0.05
    assert max(abs(s.change.pose[0]) for s in states) < 0.05
    poses, covs = tr.smooth()
    assert poses.shape == (21, 3) and covs.shape == (21, 3, 3)
    stick, slip_track = tr.tracker.smooth(), tr._hypothesis.tracker.smooth()
    for k in (0, 10, 20):
        w = tr._hypothesis.weights[k]
        mean, _ = mixture_arrays(stick[0][k], stick[1][k], slip_track[0][k], slip_track[1][k], w)
        np.testing.assert_allclose(poses[k], mean, atol=1e-12)
    assert states[-1].to_dict()["hypotheses"]["weight"] == states[-1].hypotheses.weight


def test_the_weight_is_the_largest_slip_probability_since_contact():
    """A slip that stopped has still displaced the object: the weight never falls back."""
    from fusion.hypotheses import SlipHypothesis
    from fusion.trackers import EKFTracker
    from fusion.types import PoseEstimate

    hyp = SlipHypothesis(backend=EKFTracker(), sources=frozenset({"gel_markers"}))
    hyp.start(stamp=0.0)
    stick = PoseEstimate(pose=np.zeros(3), covariance=np.eye(3), stamp=0.0)
    weights = []
    for k, p in enumerate((0.1, 0.7, 0.2, 0.9, 0.0), start=1):
        hyp.advance(index=k, stamp=k / 15.0)
        weights.append(hyp.mix(index=k, stick=stick, probability=p)[1].weight)
    assert weights == [0.1, 0.7, 0.7, 0.9, 0.9]


def test_a_slip_track_that_saw_nothing_widens_but_does_not_move_the_estimate():
    """Only the gel markers report (a tactile-only rig on a flat face): under slip nothing
    knows where the object is, so the estimate keeps the markers' motion and widens."""
    from fusion.hypotheses import mixture
    from fusion.types import PoseEstimate

    stick = PoseEstimate(pose=np.array([0.8, 0.0, 0.12]), covariance=np.diag([0.01, 0.01, 1e-4]), stamp=1.0)
    blind = PoseEstimate(pose=np.zeros(3), covariance=np.diag([900.0, 900.0, 1.0]), stamp=1.0)
    out = mixture(stick, blind, 0.9)
    np.testing.assert_array_equal(out.pose, stick.pose)
    assert out.covariance[0, 0] > 0.9 * 900.0
    seen = PoseEstimate(pose=np.array([3.0, 0.0, 0.1]), covariance=np.diag([1.0, 1.0, 1e-3]), stamp=1.0)
    assert mixture(stick, seen, 0.9).pose[0] == pytest.approx(0.8 + 0.9 * 2.2, rel=0.02)


def test_slip_track_can_be_turned_off_and_an_uncopyable_backend_is_named():
    import threading

    from fusion import FusionError
    from fusion.trackers import EKFTracker

    tr = InHandTracker(estimators=[Gel(), Moving(rate=0.3, from_step=10)], backend="ekf", slip_track=False)
    assert tr._hypothesis is None
    locked = EKFTracker()
    locked.lock = threading.Lock()
    with pytest.raises(FusionError, match="slip_track=False"):
        InHandTracker(estimators=[Gel()], backend=locked)


def test_factory_config_switches_the_slip_track():
    from estimators.factory import InHandConfig

    assert InHandConfig(estimators=[{"name": "tactile_markers"}]).slip_track is True
    assert InHandConfig(estimators=[{"name": "tactile_markers"}], slip_track=False).slip_track is False


def test_track_output_carries_the_slip_probability_and_the_slip_track_weight():
    from eval.offline import _scalars

    _, with_gel = _run([Gel(), Moving(rate=0.3, from_step=10)], "ekf", steps=15)
    row = _scalars(with_gel[-1])
    assert row["slip_probability"] == with_gel[-1].slip.probability
    assert row["slip_track_weight"] == with_gel[-1].hypotheses.weight
    _, without = _run([Moving(rate=0.3, from_step=10)], "ekf", steps=3)
    assert "slip_track_weight" not in _scalars(without[-1]) and "slip_probability" in _scalars(without[-1])
