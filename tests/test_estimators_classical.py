"""The classical estimators on seeded synthetic sequences with known rigid in-hand motion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

import estimators_synth as S
from estimators.flow import OpticalFlowConfig, OpticalFlowEstimator
from estimators.runner import build_classical, normalised_errors, run
from estimators.tactile_icp import TactileICPConfig, TactileICPEstimator
from estimators.tactile_slip import TactileSlipConfig, TactileSlipEstimator
from fusion import se2
from fusion.protocols import Estimator, Frame

MARKER_GEL = dict(S.TACTILE, markers=True)


def _flow(ref="keyframe"):
    return OpticalFlowEstimator(camera=S.CAMERA, config=OpticalFlowConfig(reference=ref))


def _slip(ref="keyframe"):
    return TactileSlipEstimator(tactile=S.TACTILE, config=TactileSlipConfig(reference=ref))


def _markers(ref="keyframe"):
    return TactileSlipEstimator(tactile=MARKER_GEL, config=TactileSlipConfig(reference=ref, method="markers"))


def _icp(ref="keyframe"):
    return TactileICPEstimator(tactile=S.TACTILE, config=TactileICPConfig(reference=ref))


CASES = {  # estimator factory, frames of a trajectory, frame field, L1 bounds (mm, deg)
    "optical_flow": (_flow, lambda gt: S.camera_frames(gt, seed=1), "camera", (0.1, 0.8)),
    "tactile_slip": (_slip, lambda gt: S.tactile_frames(gt, seed=1), "tactile", (0.02, 0.1)),
    "tactile_markers": (_markers, lambda gt: S.marker_frames(gt, seed=1), "tactile", (0.05, 0.1)),
    "tactile_icp": (_icp, lambda gt: S.tactile_frames(gt, seed=1), "tactile", (0.05, 0.2)),
}
GT = S.trajectory(30, seed=2, trans_mm=2.0, rot_deg=10.0)


def _run(make, frames, field, ref="keyframe"):
    return run(make(ref), stamps=np.arange(len(frames)) / 15.0, **{field: frames})


@pytest.fixture(scope="module")
def frames():
    return {k: c[1](GT) for k, c in CASES.items()}


@pytest.mark.parametrize("kind", list(CASES))
def test_accurate_with_ground_truth_convention(kind, frames):
    make, _, field, (tol_mm, tol_deg) = CASES[kind]
    poses, ms = _run(make, frames[kind], field)
    err = np.abs(poses - GT)
    assert np.mean(err[:, 0] + err[:, 1]) < tol_mm
    assert np.rad2deg(np.mean(err[:, 2])) < tol_deg
    m = ms[-1]  # a measurement i0 -> i1 means between(gt[i0], gt[i1])
    assert np.allclose(m.mean, se2.between(GT[m.i0], GT[m.i1]), atol=max(tol_mm, 0.02) * 3)
    assert isinstance(make(), Estimator) and all(x.extras["health_ok"] == 1.0 for x in ms)


@pytest.mark.parametrize("kind", ["optical_flow", "tactile_slip", "tactile_icp"])
def test_keyframe_drifts_less_than_previous_frame(kind, frames):
    make, _, field, _ = CASES[kind]
    end = {}
    for ref in ("previous", "keyframe"):
        poses, _ = _run(make, frames[kind], field, ref)
        end[ref] = np.linalg.norm(poses[-1, :2] - GT[-1, :2])
    assert end["keyframe"] < end["previous"]


@pytest.mark.parametrize("kind", list(CASES))
def test_normalised_error_within_chi_square_bound(kind, frames):
    """At most a fifth of the measurements beyond the 99 % chi-square(3) quantile."""
    make, _, field, _ = CASES[kind]
    _, ms = _run(make, frames[kind], field)
    nees = normalised_errors(ms, GT)
    assert np.mean(nees > chi2.ppf(0.99, 3)) <= 0.2, np.round(nees, 1)


@pytest.mark.parametrize("kind,field,shape", [("optical_flow", "camera", (80, 120)),
                                               ("tactile_slip", "tactile", (160, 120)),
                                               ("tactile_icp", "tactile", (160, 120))])
def test_flat_input_gives_large_covariance_not_confident_zero(kind, field, shape):
    make = CASES[kind][0]
    _, ms = _run(make, S.flat_frames(6, shape, noise=2.0), field)
    for m in ms:
        assert m.extras["health_ok"] == 0.0
        assert np.all(np.sqrt(np.diag(m.covariance))[:2] >= 5.0)


def test_markers_track_the_gel_and_imprint_sees_a_flat_gel(frames):
    """On a marker-only gel the imprint method (markers removed) finds no texture."""
    est = TactileSlipEstimator(tactile=MARKER_GEL)
    _, ms = run(est, stamps=np.arange(6) / 15.0, tactile=frames["tactile_markers"][:6])
    assert all(m.extras["health_ok"] == 0.0 for m in ms)


@pytest.mark.parametrize("kind", list(CASES))
def test_bad_sensor_content_never_crashes(kind, frames):
    make, _, field, _ = CASES[kind]
    good = frames[kind]
    bad = [good[0], good[1], np.zeros_like(good[2]), None, good[4].astype(np.float64) * np.nan,
           np.random.default_rng(0).integers(0, 256, good[5].shape).astype(np.uint8), good[6]]
    est = make()
    est.reset(first_frame=Frame(0, 0.0, **{field: bad[0]}))
    for t, img in enumerate(bad[1:], start=1):
        m = est.update(frame=Frame(t, t / 15.0, **{field: img}))
        assert m is None or (np.all(np.isfinite(m.mean)) and np.all(np.isfinite(m.covariance)))
    assert m.extras["health_ok"] in (0.0, 1.0)


def test_blackout_raises_the_health_flag_and_the_covariance():
    gt = GT[:8]
    frames = S.camera_frames(gt, seed=1)
    frames[4:] = 0
    _, ms = run(_flow(), stamps=np.arange(8) / 15.0, camera=frames)
    assert [m.extras["health_ok"] for m in ms][:3] == [1.0, 1.0, 1.0]
    assert ms[-1].extras["health_ok"] == 0.0
    assert [m.health for m in ms][3:] == [("camera_blackout",)] * 4  # named, from the frames
    # the good steps claim at least the one-pixel floor, the blacked-out ones "cannot tell"
    assert np.sqrt(ms[-1].covariance[0, 0]) > 50 * np.sqrt(ms[0].covariance[0, 0])


def test_build_classical_maps_config_and_rejects_bad_fields():
    from estimators.errors import EstimatorError

    sensor = {"camera": S.CAMERA, "tactile": S.TACTILE}
    est = build_classical("tactile_markers", sensor, {"reference": "previous"})
    assert est.name == "tactile_markers" and est.config.reference == "previous"
    with pytest.raises(EstimatorError, match="max_corners"):
        build_classical("optical_flow", sensor, {"max_corners": 1})
    with pytest.raises(EstimatorError, match="no 'camera' section"):
        build_classical("optical_flow", {"tactile": S.TACTILE})


def test_contact_frame_anchor_closes_the_loop_when_the_object_returns():
    """Rotate out by 25 deg and back: re-registering to the contact frame at keyframe renewals
    removes the accumulated drift (measured: final error 0.0001 mm vs 0.007 mm without)."""
    t = np.linspace(0, 2 * np.pi, 60)
    gt = np.stack([0.8 * np.sin(t), 0.5 * np.sin(t), np.deg2rad(25) * np.sin(t)], 1)
    noise = np.random.default_rng(0).normal(0, 4, (60, 160, 120))
    frames = np.clip(S.tactile_frames(gt, seed=4) + noise, 0, 255).astype(np.uint8)
    end = {}
    for anchor in (1.0, 0.9):
        est = TactileSlipEstimator(tactile=S.TACTILE, config=TactileSlipConfig(anchor_correlation=anchor))
        poses, ms = run(est, stamps=np.arange(60) / 15.0, tactile=frames)
        end[anchor] = np.linalg.norm(poses[-1, :2] - gt[-1, :2])
        anchored = sum(m.i0 == 0 for m in ms)
    assert end[0.9] < 0.3 * end[1.0] and anchored > 4


def test_out_of_plane_is_zero_for_rigid_motion_and_measures_foreshortening():
    from estimators.flow import out_of_plane

    rng = np.random.default_rng(0)
    p = rng.uniform(-10, 10, (60, 2))
    c, s = np.cos(0.2), np.sin(0.2)
    q = p @ np.array([[c, -s], [s, c]]).T + [1.0, -0.5]
    stretch, nonrigid = out_of_plane(p, q)
    assert stretch < 1e-6 and nonrigid < 1e-5
    # a face turning about the x axis by 30 deg, seen orthographically: y shrinks by cos 30
    squeezed = p * [1.0, np.cos(np.deg2rad(30))]
    stretch, nonrigid = out_of_plane(p, squeezed)
    assert stretch == pytest.approx(1 - np.cos(np.deg2rad(30)), rel=1e-4)
    expected = np.sqrt(np.mean(((p[:, 1] - p[:, 1].mean()) * (1 - np.cos(np.deg2rad(30)))) ** 2))
    assert nonrigid == pytest.approx(expected, rel=1e-3)


def test_foreshortened_object_inflates_the_flow_covariance(frames):
    """The same textured object, its image squeezed along v (out-of-plane turn): the planar
    fit's covariance grows by the motion it cannot represent and extras report it."""
    import cv2

    still = frames["optical_flow"][0]
    est = _flow()
    est.reset(first_frame=Frame(index=0, stamp=0.0, camera=still))
    # the same view again, with a grey level of sensor noise (a bit-identical frame is "frozen")
    again = np.clip(still.astype(int) + np.random.default_rng(0).integers(-1, 2, still.shape), 0, 255)
    flat = est.update(frame=Frame(index=1, stamp=0.1, camera=again.astype(np.uint8)))
    assert flat.health == ()
    h, w = still.shape
    warp = np.array([[1.0, 0.0, 0.0], [0.0, 0.85, 0.15 * h / 2]])
    squeezed = cv2.warpAffine(still, warp, (w, h), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    m = est.update(frame=Frame(index=2, stamp=0.2, camera=squeezed))
    assert flat.extras["stretch"] < 0.01
    # (reported whether the rigid fit still holds or the squeeze cost it its inliers)
    assert m is not None and m.extras["stretch"] > 0.1 and m.extras["nonrigid_mm"] > 0.3
    assert np.trace(m.covariance[:2, :2]) > 10 * np.trace(flat.covariance[:2, :2])


def test_marker_nonrigid_is_zero_for_a_rigid_field_and_measures_shear():
    """The markers' rigid fit reports the field's non-rigid RMS residual (each marker's
    residual clipped at the matching radius) and its RMS radius; a rigid field gives 0."""
    from estimators.marker_field import marker_nonrigid

    rng = np.random.default_rng(0)
    p = rng.uniform(-6, 6, (80, 2))
    motion = np.array([0.4, -0.2, 0.05])
    q = se2.compose(motion, np.c_[p, np.zeros(len(p))])[:, :2]
    rms, radius = marker_nonrigid(p, q, motion, bound_mm=0.6)
    assert rms < 1e-9 and radius == pytest.approx(np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, 1))))
    # partial slip: the annulus beyond 4 mm lags by 0.3 mm along x (the centre sticks)
    lag = np.where(np.linalg.norm(p, axis=1) > 4.0, 0.3, 0.0)
    sheared = q - np.c_[lag, np.zeros(len(p))]
    rms, _ = marker_nonrigid(p, sheared, motion, bound_mm=0.6)
    assert rms == pytest.approx(np.sqrt(np.mean(lag**2)), rel=1e-9)
    # a mismatched marker counts at most the matching radius
    wild = sheared.copy()
    wild[0] += 50.0
    assert marker_nonrigid(p, wild, motion, bound_mm=0.6)[0] <= np.sqrt(rms**2 + 0.6**2 / len(p)) + 1e-9


def test_sheared_marker_field_inflates_the_markers_covariance():
    """A marker field whose outer part lags the centre (partial slip) cannot be one rigid
    motion: the claimed covariance grows by the non-rigid residual, which the rigid fit's own
    Gauss-Newton covariance (residuals inside the RANSAC threshold) would average away."""
    import cv2

    gel = S.marker_frames(np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]), seed=3)  # rigid: 0.5 mm
    still = gel[0]
    h, w = still.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.hypot(u - w / 2, v - h / 2) / (0.5 * np.hypot(w, h))
    sheared = cv2.remap(still, (u - 8.0 + 6.0 * r).astype(np.float32), v, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=170)   # 8 px at the centre, 2 outside
    out = {}
    for name, moved in (("rigid", gel[1]), ("shear", sheared)):
        est = _markers()
        est.reset(first_frame=Frame(index=0, stamp=0.0, tactile=still))
        out[name] = est.update(frame=Frame(index=1, stamp=0.1, tactile=moved))
    rigid, shear = out["rigid"], out["shear"]
    assert rigid.health == () and shear.health == ()
    assert rigid.extras["nonrigid_mm"] < 0.5 * shear.extras["nonrigid_mm"]
    assert shear.covariance[0, 0] > 1.5 * rigid.covariance[0, 0]
