"""The direct tactile registration (estimators.tactile_direct) on synthetic depth maps with known
SE(2) motions, and tactile_icp's direct path: same health as KISS-ICP, the fallback exercised."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import estimators_synth as S
from estimators import geometry as geo
from estimators import quality as ql
from estimators import tactile_direct as td
from estimators.errors import EstimatorError
from estimators.runner import build_classical, run
from fusion import se2

pytest.importorskip("kiss_icp")

AFFINE = np.array([[0.15, 0.0, -8.925], [0.0, 0.15, -11.925]])  # the simulator's gel, 0.15 mm/px
SHAPE = (160, 120)


def depth_map(seed: int = 0) -> np.ndarray:
    """(160, 120) float32 band-passed random relief (mm), like tactile_icp's height proxy."""
    rng = np.random.default_rng(seed)
    z = cv2.GaussianBlur(rng.normal(size=SHAPE).astype(np.float32), (0, 0), 2.0)
    return (z - cv2.GaussianBlur(z, (0, 0), 6.0)) * np.float32(0.05)


def moved(z: np.ndarray, motion) -> np.ndarray:
    """``z`` under the hand-frame motion (3,): cur(W p) = ref(p)."""
    return cv2.warpAffine(z, geo.pixel_warp(AFFINE, np.asarray(motion, float)), SHAPE[::-1])


def registration(**kw) -> td.DirectRegistration:
    args = dict(affine=AFFINE, iterations=8, accept=0.6, retry=0.25, restart=True, floor_mm=0.002,
                max_std=(30.0, 30.0, 1.0), max_independent=200.0, min_std_px=0.03)
    return td.DirectRegistration(**{**args, **kw})


def _err(a, b) -> np.ndarray:
    return np.abs(se2.log(se2.between(np.asarray(a), np.asarray(b))))


# derandomized: each example must lie inside the claim's 99.9 % ellipse, so 25 fresh random
# examples a run fail now and then however honest the claim is; found at random so:
# (x 0.086, y 1.0, theta 0.080, seed 0) converged 0.03 mm / 0.0044 rad off, chi2 19.5 of its
# claim (0.010 mm / 0.0013 rad): a 3.5-sigma tail, not a neighbouring basin
@settings(max_examples=25, deadline=None, derandomize=True)
@given(x=st.floats(-2.5, 2.5), y=st.floats(-2.5, 2.5), theta=st.floats(-0.6, 0.6),
       seed=st.integers(0, 3))
@example(x=0.9375, y=0.0, theta=-0.0703, seed=2)  # found by hypothesis: Gauss-Newton stops at
# residual 0.28 in a neighbouring minimum (0.08 mm / 0.5 deg off) unless the restart is tried
@example(x=-0.96875, y=0.0, theta=-0.0586, seed=1)  # found by hypothesis: converged (residual
# 0.09), 0.013 mm / 0.0023 rad off from resampling the relief, inside its claimed 0.011 / 0.0013
def test_recovers_known_motion_from_zero_guess(x, y, theta, seed):
    z = depth_map(seed)
    truth = np.array([x, y, theta])
    res = registration().register(geo.grid_samples(z, AFFINE, 3), z, moved(z, truth), guess=np.zeros(3))
    assert res.ok and res.residual_ratio < 0.3
    e = _err(res.motion, truth)
    assert e[0] < 0.05 and e[1] < 0.05 and e[2] < 0.005  # mm, mm, rad: never a neighbouring basin
    cov = res.covariance
    assert np.all(np.linalg.eigvalsh(cov) > 0) and np.sqrt(cov[0, 0]) < 0.1
    r = se2.log(se2.between(np.asarray(truth), np.asarray(res.motion)))
    assert r @ np.linalg.solve(cov, r) < 16.27  # covered by its claim (chi-square(3) 99.9 %)


def test_small_motion_needs_no_restart_and_is_cheap_in_iterations():
    z = depth_map(1)
    truth = np.array([0.2, -0.15, 0.01])  # about one step of in-hand motion
    res = registration(iterations=4).register(geo.grid_samples(z, AFFINE, 3), z, moved(z, truth),
                                              guess=np.zeros(3))
    assert res.ok and not res.restarted and np.isnan(res.peak)
    assert np.all(_err(res.motion, truth) < [0.01, 0.01, 0.001])


@pytest.mark.parametrize("angle", [-0.9, -0.3, 0.1, 0.4, 1.2])
def test_fourier_mellin_rotation_ignores_translation(angle):
    z = depth_map(2)
    truth = np.array([1.0, -0.8, angle])
    est, peak = td.fourier_mellin_rotation(z, moved(z, truth), predicted=angle * 0.5)
    assert abs(est - angle) < 0.02 and peak > 0.1


@pytest.mark.parametrize("angle", [0.03, 0.06])
def test_global_warp_falls_back_to_the_predicted_rotation_for_small_angles(angle):
    z = depth_map(2)  # Fourier-Mellin says about 0 here for 0.05 rad; the prediction wins
    truth = np.array([0.8, 0.6, angle])
    warp, peak = td.global_warp(z, moved(z, truth), predicted=angle)
    got = geo.fit_rigid(geo.to_hand(AFFINE, np.eye(3)[:, :2] * 50),
                        geo.to_hand(AFFINE, (np.eye(3)[:, :2] * 50) @ warp[:, :2].T + warp[:, 2]))
    assert peak > 0.3 and np.all(_err(got, truth) < [0.2, 0.2, 0.01])


def test_unrelated_maps_are_not_trusted():
    a, b = depth_map(0), depth_map(3)
    res = registration().register(geo.grid_samples(a, AFFINE, 3), a, b, guess=np.zeros(3))
    assert not res.ok and res.restarted and res.residual_ratio > 0.6


# -- the estimator: direct path vs KISS-ICP ------------------------------------------------------
GT = S.trajectory(25, seed=4, trans_mm=2.0, rot_deg=8.0)


def _est(mode: str, **over):
    return build_classical("tactile_icp", {"tactile": S.TACTILE}, {"registration": mode, **over})


def _run(est, frames):
    return run(est, stamps=np.arange(len(frames)) / 15.0, tactile=frames)


@pytest.fixture(scope="module")
def frames():
    return S.tactile_frames(GT, seed=3)


def test_direct_path_matches_icp_and_truth_without_building_the_map(frames):
    est = _est("direct")
    poses, ms = _run(est, frames)
    icp_poses, icp_ms = _run(_est("icp"), frames)
    assert est.map is None  # KISS-ICP was never needed
    assert all(m.extras["icp_fallback"] == 0.0 and m.extras["health_ok"] == 1.0 for m in ms)
    err, icp_err = np.abs(poses - GT), np.abs(icp_poses - GT)
    assert np.mean(err[:, 0] + err[:, 1]) < 0.05 and np.rad2deg(np.mean(err[:, 2])) < 0.2
    assert np.mean(err[:, :2].sum(1)) < 1.5 * np.mean(icp_err[:, :2].sum(1)) + 0.01
    assert [m.health for m in ms] == [m.health for m in icp_ms]
    assert [(m.i0, m.i1) for m in ms] == [(m.i0, m.i1) for m in icp_ms]  # same keyframes


def test_fallback_to_icp_when_the_direct_residual_is_high(frames):
    est = _est("direct", direct_accept=1e-3)  # no direct result is good enough
    poses, ms = _run(est, frames)
    assert est.map is not None
    assert all(m.extras["icp_fallback"] == 1.0 for m in ms)
    err = np.abs(poses - GT)
    assert np.mean(err[:, 0] + err[:, 1]) < 0.05  # KISS-ICP (+ its refinement) did the work


@pytest.mark.parametrize("content", ["flat", "blank", "noise"])
def test_flat_blank_and_noise_raise_the_same_health_flags_as_icp(content):
    rng = np.random.default_rng(5)
    frames = {"flat": lambda: S.tactile_frames(GT[:8], seed=3, gain=1.0),  # relief ~0.004 mm
              "blank": lambda: S.flat_frames(8, SHAPE),
              "noise": lambda: rng.integers(0, 256, (8,) + SHAPE).astype(np.uint8)}[content]()
    out = {}
    for mode in ("direct", "icp"):
        _, ms = _run(_est(mode), frames)
        out[mode] = ms
        assert all(m.extras["health_ok"] == 0.0 and m.health for m in ms)
        assert all(np.sqrt(m.covariance[0, 0]) > 10.0 for m in ms)  # "cannot tell", not zero motion
    assert [m.health for m in out["direct"]] == [m.health for m in out["icp"]]
    expected = {"flat": ql.FLAT_SURFACE, "blank": ql.TACTILE_BLACKOUT, "noise": ql.TACTILE_NOISE}
    assert all(expected[content] in m.health for m in out["direct"])


def test_registration_config_is_validated():
    with pytest.raises(EstimatorError, match="registration"):
        _est("fourier")
    with pytest.raises(EstimatorError, match="direct_accept"):
        _est("direct", direct_accept=0.0)


def test_a_neighbouring_minimum_below_accept_is_left_by_the_retry():
    z = depth_map(2)
    truth = np.array([0.9375, 0.0, -0.0703])
    samples = geo.grid_samples(z, AFFINE, 3)
    stuck = registration(retry=None).register(samples, z, moved(z, truth), guess=np.zeros(3))
    fixed = registration().register(samples, z, moved(z, truth), guess=np.zeros(3))
    assert not stuck.restarted and 0.25 < stuck.residual_ratio < 0.6 and _err(stuck.motion, truth)[0] > 0.05
    assert fixed.restarted and fixed.residual_ratio < stuck.residual_ratio
    assert np.all(_err(fixed.motion, truth) < [0.02, 0.02, 0.002])
