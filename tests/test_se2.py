"""Property tests of the batched SE(2) math and a cross-check against gtsam.Pose2."""

from __future__ import annotations

import gtsam
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fusion import se2

coord = st.floats(-500.0, 500.0, allow_nan=False)
angle = st.floats(-3.1, 3.1, allow_nan=False)
pose = st.tuples(coord, coord, angle).map(np.array)
angles = arrays(np.float64, st.integers(1, 20), elements=st.floats(-1e3, 1e3, allow_nan=False))


def close(a, b, tol=1e-7):
    d = np.asarray(a) - np.asarray(b)
    d[..., 2] = se2.wrap_angle(d[..., 2])
    return np.allclose(d, 0.0, atol=tol)


@given(pose, pose, pose)
def test_compose_is_associative(a, b, c):
    assert close(se2.compose(se2.compose(a, b), c), se2.compose(a, se2.compose(b, c)), 1e-6)


@given(pose)
def test_inverse_gives_identity(a):
    assert close(se2.compose(a, se2.inverse(a)), se2.identity())
    assert close(se2.compose(se2.inverse(a), a), se2.identity())


@given(pose)
def test_exp_log_roundtrip(a):
    assert close(se2.exp(se2.log(a)), a, 1e-6)


@given(st.tuples(coord, coord, st.floats(-3.0, 3.0)).map(np.array))
def test_log_exp_roundtrip(xi):
    assert np.allclose(se2.log(se2.exp(xi)), xi, atol=1e-6)


@given(angles)
def test_wrap_into_half_open_interval(theta):
    w = se2.wrap_angle(theta)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert np.allclose(np.cos(w), np.cos(theta), atol=1e-6)
    assert np.allclose(np.sin(w), np.sin(theta), atol=1e-6)


def test_wrap_edges():
    assert se2.wrap_angle(np.pi) == np.pi
    assert se2.wrap_angle(-np.pi) == np.pi
    assert se2.wrap_angle(3 * np.pi) == np.pi


@given(pose, pose)
def test_matrix_roundtrip_and_compose(a, b):
    assert close(se2.from_matrix(se2.to_matrix(a)), a)
    assert close(se2.from_matrix(se2.to_matrix(a) @ se2.to_matrix(b)), se2.compose(a, b), 1e-6)


@given(pose, st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-0.5, 0.5)).map(np.array))
def test_adjoint_moves_tangent_vectors(p, xi):
    lhs = se2.compose(p, se2.exp(xi))
    rhs = se2.compose(se2.exp(se2.adjoint(p) @ xi), p)
    assert close(lhs, rhs, 1e-6)


def test_batched_broadcasting():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 5, 3))
    b = rng.normal(size=(5, 3))
    out = se2.compose(a, b)
    assert out.shape == (4, 5, 3)
    assert close(out[2, 3], se2.compose(a[2, 3], b[3]))


def test_against_gtsam_pose2():
    rng = np.random.default_rng(42)
    a = rng.uniform([-300, -300, -np.pi], [300, 300, np.pi], size=(200, 3))
    b = rng.uniform([-300, -300, -np.pi], [300, 300, np.pi], size=(200, 3))
    comp, betw, logs, ads = se2.compose(a, b), se2.between(a, b), se2.log(a), se2.adjoint(a)
    for i in range(len(a)):
        pa, pb = gtsam.Pose2(*a[i]), gtsam.Pose2(*b[i])
        c, bt = pa.compose(pb), pa.between(pb)
        assert close(comp[i], [c.x(), c.y(), c.theta()], 1e-8)
        assert close(betw[i], [bt.x(), bt.y(), bt.theta()], 1e-8)
        assert np.allclose(logs[i], gtsam.Pose2.Logmap(pa), atol=1e-8)
        assert np.allclose(ads[i], pa.AdjointMap(), atol=1e-9)
        e = gtsam.Pose2.Expmap(logs[i])
        assert close(se2.exp(logs[i]), [e.x(), e.y(), e.theta()], 1e-8)


def test_cumulative_compose_chains_deltas():
    deltas = np.array([[1.0, 0.0, np.pi / 2], [1.0, 0.0, 0.0]])
    out = se2.cumulative_compose(deltas)
    assert np.allclose(out[-1], [1.0, 1.0, np.pi / 2])


wide = st.floats(-1e4, 1e4, allow_nan=False)
edge = st.sampled_from([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, 0.0, -0.0, np.nextafter(np.pi, 4.0),
                        np.nextafter(-np.pi, -4.0), 1e-300])
any_angle = st.one_of(wide, edge)
any_pose = st.tuples(wide, wide, any_angle).map(lambda p: np.array(p, dtype=np.float64))


@settings(max_examples=400)
@given(any_pose, any_pose)
def test_single_pose_path_is_the_batched_path_bit_for_bit(a, b):
    # one (3,) pose takes the plain-float path (fusion.se2._single); a (1, 3) batch the numpy one
    one = lambda f, *p: f(*p)  # noqa: E731
    batch = lambda f, *p: f(*(q[None] for q in p))[0]  # noqa: E731
    for f, args in ((se2.compose, (a, b)), (se2.inverse, (a,)), (se2.between, (a, b)), (se2.adjoint, (a,))):
        assert np.array_equal(one(f, *args), batch(f, *args)), f.__name__
    assert se2._wrap(float(a[2])) == float(se2.wrap_angle(a[2]))
