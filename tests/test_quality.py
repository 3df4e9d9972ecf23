"""Input-quality detectors on synthetic corruptions at two resolutions and on real frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from estimators import quality as q

SIZES = ((80, 120), (240, 320))


def scene(shape, seed=0, frames=6, shift=1.0):
    """(T, H, W) uint8: a smooth random texture drifting ``shift`` px per frame, sensor noise 2."""
    rng = np.random.default_rng(seed)
    h, w = shape
    big = cv2.GaussianBlur(rng.normal(0, 1, (h + 64, w + 64)), (0, 0), max(h, w) / 40)
    big = 128 + 50 * big / big.std()
    out = []
    for t in range(frames):
        m = np.float32([[1, 0, -t * shift], [0, 1, 0]])
        img = cv2.warpAffine(big, m, (w + 64, h + 64))[32:32 + h, 32:32 + w]
        out.append(np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8))
    return np.stack(out)


def run(frames, modality="camera"):
    det = q.FrameQuality(modality=modality)
    first = det.reset(first=frames[0])
    return [first] + [det.check(f) for f in frames[1:]]


@pytest.mark.parametrize("shape", SIZES)
def test_clean_frames_raise_no_flag(shape):
    assert all(r.flags == () for r in run(scene(shape)))


@pytest.mark.parametrize("shape", SIZES)
def test_uniform_and_strong_gaussian_noise_are_noise(shape):
    frames = scene(shape)
    rng = np.random.default_rng(1)
    frames[3:] = rng.integers(0, 256, frames[3:].shape, dtype=np.uint8)
    reports = run(frames)
    assert all(r.flags == () for r in reports[:3])
    assert all(r.flags == (q.CAMERA_NOISE,) for r in reports[3:])
    # a tactile stream replaced by noise from the start is noise as well (no clean reference)
    noise = rng.integers(0, 256, (3, *shape), dtype=np.uint8)
    assert all(q.TACTILE_NOISE in r.flags for r in run(noise, "tactile"))


@pytest.mark.parametrize("shape", SIZES)
@pytest.mark.parametrize("value", (0, 255))
def test_blackout_and_dropout(shape, value):
    frames = scene(shape)
    frames[2] = value  # a dropped frame
    frames[4:] = value  # dead from step 4
    flags = [r.flags for r in run(frames)]
    assert flags[2] == (q.CAMERA_BLACKOUT,) and flags[4] == flags[5] == (q.CAMERA_BLACKOUT,)
    assert flags[1] == flags[3] == ()


@pytest.mark.parametrize("shape", SIZES)
def test_low_light_is_a_blackout(shape):
    frames = scene(shape)
    frames[3:] = (frames[3:] * 0.05).astype(np.uint8)  # contrast at 5 %
    assert [r.flags for r in run(frames)][3:] == [(q.CAMERA_BLACKOUT,)] * 3


@pytest.mark.parametrize("shape", SIZES)
def test_frozen_frames(shape):
    frames = scene(shape)
    frames[3:] = frames[2]
    flags = [r.flags for r in run(frames)]
    assert flags[:3] == [()] * 3 and flags[3:] == [(q.CAMERA_FROZEN,)] * 3


@pytest.mark.parametrize("shape", SIZES)
def test_occlusion_burst_flagged_and_cleared(shape):
    frames = scene(shape, frames=10)
    h, w = shape
    frames[3:7, h // 4:h // 4 + int(0.4 * h), w // 3:w // 3 + int(0.4 * w)] = 0  # the registry's box
    flags = [r.flags for r in run(frames)]
    assert flags[:3] == [()] * 3
    assert flags[3:7] == [(q.CAMERA_OCCLUDED,)] * 4
    assert flags[7:] == [()] * 3


def test_statistics_on_reference_patterns():
    rng = np.random.default_rng(2)
    white = rng.normal(0, 1, (200, 200))
    assert abs(q.lag1_correlation(white)) < 0.05 and 0.5 < q.spectral_flatness(white) < 0.62
    smooth = cv2.GaussianBlur(white, (0, 0), 4)
    assert q.lag1_correlation(smooth) > 0.9 and q.spectral_flatness(smooth) < 0.05
    assert q.lag1_correlation(np.ones((10, 10))) == 0.0 and q.spectral_flatness(np.ones((10, 10))) == 0.0
    assert q.contact_fade(2.0, 10.0) == pytest.approx(0.8) and q.contact_fade(20.0, 10.0) == 0.0
    assert q.imprint_strength(white * 3.0, 3.0) < 0.5  # pure noise: no imprint


def test_spectrum_only_where_the_noise_test_needs_it():
    """A clean frame's correlation decides the noise test alone: its spectrum is never
    computed (nor reported); a noise frame's is, and equals spectral_flatness's."""
    frames = scene((80, 120), seed=4)
    det = q.FrameQuality(modality="camera")
    det.reset(first=frames[0])
    clean = det.check(frames[1])
    assert "flatness" not in clean.signals
    assert "flatness" not in vars(q.frame_stats(frames[1], det.config.blocks))
    noise = np.random.default_rng(5).integers(0, 256, frames[2].shape, dtype=np.uint8)
    bad = det.check(noise)
    assert bad.flags == (q.CAMERA_NOISE,)
    g = noise.astype(np.float64)
    assert bad.signals["flatness"] == q.spectral_flatness(g, centred=g - g.mean())


def test_nan_frames_do_not_crash():
    frames = scene((40, 60)).astype(np.float64)
    frames[3] = np.nan
    reports = run(frames)
    assert q.CAMERA_BLACKOUT in reports[3].flags


def _no_false_alarm(root, grasps, size):
    from eval.importers.folder import FolderOptions, load_grasp

    opt = FolderOptions(camera_prefix="external_img", tactile_prefix="gelsight_img",
                        camera_size=size, tactile_size=size, tactile_channels=3)
    for grasp in grasps:
        seq = load_grasp(grasp, opt)
        for modality, frames in (("camera", seq.camera), ("tactile", seq.tactile)):
            bad = [(i, r.flags) for i, r in enumerate(run(frames, modality)) if r.flags]
            assert bad == [], f"{grasp.name} {modality} {size}: {bad}"
            noisy = frames.copy()
            noisy[5:] = np.random.default_rng(0).integers(0, 256, noisy[5:].shape, dtype=np.uint8)
            assert all(q.flag(modality, q.NOISE) in r.flags for r in run(noisy, modality)[5:])


@pytest.mark.real
def test_no_false_alarm_on_two_real_grasps(real_data):
    root = real_data / "gelsight_camera_slip"
    _no_false_alarm(root, [root / "object002_065_40", root / "object002_065_50"], (120, 160))


@pytest.mark.real
@pytest.mark.slow
@pytest.mark.parametrize("size", ((80, 120), (240, 320)))
def test_no_false_alarm_on_all_real_grasps(real_data, size):
    root = real_data / "gelsight_camera_slip"
    _no_false_alarm(root, sorted(p for p in root.iterdir() if p.is_dir()), size)
