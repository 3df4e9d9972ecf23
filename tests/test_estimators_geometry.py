"""Math of the classical estimators: rigid fits, the reference chain's frame conversion and its
covariance Jacobian, pixel warps, Frankot-Chellappa integration."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators import depth as dep
from estimators import geometry as geo
from estimators.errors import EstimatorError
from estimators.keyframe import Observation, ReferenceChain
from fusion import se2

poses = st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-3.0, 3.0)).map(np.array)


@settings(max_examples=40, deadline=None)
@given(poses, st.integers(0, 2**31 - 1))
def test_fit_rigid_recovers_motion(motion, seed):
    p = np.random.default_rng(seed).uniform(-10, 10, (20, 2))
    est = geo.fit_rigid(p, geo.apply(motion, p))
    assert np.allclose(est[:2], motion[:2], atol=1e-8)
    assert abs(se2.wrap_angle(est[2] - motion[2])) < 1e-9


@settings(max_examples=40, deadline=None)
@given(poses)
def test_apply_matches_se2_compose(motion):
    p = np.array([[1.0, 2.0], [-3.0, 0.5]])
    as_pose = np.column_stack([p, np.zeros(2)])
    assert np.allclose(geo.apply(motion, p), se2.compose(motion[None], as_pose)[:, :2])


def test_ransac_rejects_outliers():
    rng = np.random.default_rng(0)
    p = rng.uniform(-10, 10, (60, 2))
    motion = np.array([1.0, -2.0, 0.2])
    q = geo.apply(motion, p)
    q[:15] += rng.uniform(3, 6, (15, 2))  # a quarter gross outliers
    est, inl = geo.ransac_rigid(p, q, threshold=0.5)
    assert np.allclose(est, motion, atol=1e-6)
    assert not inl[:15].any() and inl[15:].all()


@settings(max_examples=25, deadline=None)
@given(poses, poses)
def test_chain_conjugates_hand_motion_into_ground_truth_convention(gt_k, step):
    """A hand-frame motion M from k to t must come out as between(gt[k], M . gt[k])."""
    chain = ReferenceChain(source="t", reference="keyframe", min_overlap=0.0, lost_std=(1, 1, 1))
    chain.reset(index=0, stamp=0.0)
    chain.ref_pose = gt_k
    gt_t = se2.compose(step, gt_k)
    obs = Observation(motion=step, covariance=np.eye(3) * 1e-2, ok=True, overlap=1.0, extras={})
    m = chain.measurement(obs, index=1, stamp=0.1)
    assert np.allclose(se2.log(se2.between(se2.between(gt_k, gt_t), m.mean)), 0, atol=1e-9)
    assert np.allclose(se2.log(se2.between(chain.pose, gt_t)), 0, atol=1e-9)


def test_chain_covariance_jacobian_against_finite_differences():
    """m = gt_k^-1 exp(xi) M gt_k and m = m_hat exp(J xi): check J numerically."""
    gt_k, motion = np.array([3.0, -1.0, 0.7]), np.array([0.5, 2.0, -0.3])
    m_hat = se2.compose(se2.compose(se2.inverse(gt_k), motion), gt_k)
    jac = se2.adjoint(se2.inverse(se2.compose(motion, gt_k)))
    eps = 1e-6
    for i in range(3):
        xi = np.zeros(3)
        xi[i] = eps
        m = se2.compose(se2.compose(se2.inverse(gt_k), se2.compose(se2.exp(xi), motion)), gt_k)
        assert np.allclose(se2.log(se2.between(m_hat, m)) / eps, jac[:, i], atol=1e-5)


def test_pixel_warp_is_hand_motion_in_pixels():
    affine = np.array([[0.0, 0.3, -12.0], [-0.3, 0.0, 18.0]])
    motion = np.array([1.0, -0.5, 0.3])
    uv = np.array([[10.0, 20.0], [70.0, 5.0]])
    warp = geo.pixel_warp(affine, motion).astype(np.float64)
    moved_px = uv @ warp[:, :2].T + warp[:, 2]
    assert np.allclose(geo.to_hand(affine, moved_px), geo.apply(motion, geo.to_hand(affine, uv)), atol=1e-4)


def test_flat_evidence_gives_capped_large_covariance():
    cov = geo.information_covariance(np.zeros((3, 3)), max_std=(30.0, 30.0, 1.0))
    assert np.allclose(np.sqrt(np.diag(cov)), [30.0, 30.0, 1.0])


def test_affine_validation_names_the_field():
    with pytest.raises(EstimatorError, match="sensor.camera.hand_from_image"):
        geo.affine_2x3("sensor.camera.hand_from_image", [[1, 0], [0, 1]])


def test_frankot_chellappa_integrates_a_gaussian_bump():
    v, u = np.mgrid[0:96, 0:128].astype(float)
    z = 5.0 * np.exp(-((u - 60) ** 2 + (v - 50) ** 2) / (2 * 12.0**2))
    gy, gx = np.gradient(z)
    rec = dep.frankot_chellappa(gx, gy)
    rec += z.mean() - rec.mean()
    assert np.sqrt(np.mean((rec - z) ** 2)) < 0.02 * z.max()


def test_photometric_fit_recovers_a_synthetic_linear_sensor():
    """A sensor whose colour change is linear in the gradient is inverted by the ball fit."""
    shape, r_px, s = (120, 160), 30.0, 0.05
    mix = np.array([[40.0, 5.0], [-10.0, 35.0], [-25.0, -30.0]])  # RGB per (gx, gy)
    bg = np.full(shape + (3,), 120, np.uint8)

    def render(center):
        _, gx, gy, _ = dep.sphere_cap(shape, center, r_px, ball_radius_mm=2.0, mm_per_px=s)
        img = 120.0 + np.stack([gx, gy], -1) @ mix.T
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)

    model = dep.fit_photometric([render((60, 50)), render((100, 70))], bg, [(60, 50), (100, 70)],
                                [r_px, r_px], ball_radius_mm=2.0, mm_per_px=s, blur_px=0.0)
    depth = dep.photometric_depth(render((80, 60)), bg, model, mm_per_px=s, blur_px=0.0)
    true, _, _, inside = dep.sphere_cap(shape, (80, 60), r_px, ball_radius_mm=2.0, mm_per_px=s)
    assert np.sqrt(np.mean((depth[inside] - true[inside]) ** 2)) < 0.15 * true.max()
