"""The streaming step's fast helpers against the straightforward code they replaced
(issue 13: the speed work must not change outputs): block means, the frame-statistics memo,
the closed-form damped 3x3 solve, the value Jacobian, the partition median."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from estimators import geometry as geo
from estimators import quality as ql
from estimators.tactile_direct import _solve3


def _loop_block_means(g: np.ndarray, blocks: int) -> np.ndarray:
    """The loop over blocks that ``quality.block_means`` replaced."""
    h, w = g.shape
    vs = np.linspace(0, h, blocks + 1).astype(int)
    us = np.linspace(0, w, blocks + 1).astype(int)
    out = np.zeros((blocks, blocks))
    for i in range(blocks):
        for j in range(blocks):
            out[i, j] = g[vs[i]:max(vs[i + 1], vs[i] + 1), us[j]:max(us[j + 1], us[j] + 1)].mean()
    return out


@settings(max_examples=60, deadline=None)
@given(h=st.integers(1, 70), w=st.integers(1, 70), blocks=st.integers(1, 10), seed=st.integers(0, 2**31))
def test_block_means_equal_the_loop_bit_for_bit_on_integer_images(h, w, blocks, seed):
    g = np.random.default_rng(seed).integers(0, 256, (h, w)).astype(np.float64)
    assert np.array_equal(ql.block_means(g, blocks), _loop_block_means(g, blocks))
    f = np.random.default_rng(seed).normal(size=(h, w))
    np.testing.assert_allclose(ql.block_means(f, blocks), _loop_block_means(f, blocks), rtol=0, atol=1e-12)
    _, std = ql.block_stats(f, blocks)
    assert std.shape == (blocks, blocks) and np.all(std >= 0)


def _direct_stats(img: np.ndarray, blocks: int) -> tuple:
    g = ql.gray(img)
    return (float(g.std()), ql.lag1_correlation(g), ql.spectral_flatness(g),
            _loop_block_means(g, blocks))


def test_frame_stats_are_the_direct_statistics_and_follow_the_content():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (40, 60), dtype=np.uint8)
    first = ql.frame_stats(img, 8)
    assert ql.frame_stats(img, 8) is first  # the same frame again: computed once
    assert ql.frame_stats(img.copy(), 8) is first  # same content, another buffer
    std, corr, flat, means = _direct_stats(img, 8)
    assert (first.std, first.correlation, first.flatness) == (std, corr, flat)
    assert np.array_equal(first.means, means) and not first.means.flags.writeable
    img[:20] = 0  # a caller reusing its buffer for the next frame gets that frame's statistics
    again = ql.frame_stats(img, 8)
    assert again is not first and again.std == float(ql.gray(img).std())
    assert ql.frame_stats(img, 4).means.shape == (4, 4)  # another grid: its own entry


def test_shared_statistics_leave_each_detector_its_own_state():
    """Two detectors on one stream (tactile slip and tactile ICP) report what one alone does."""
    import cv2

    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.normal(128, 40, (48, 64)), (0, 0), 3)
    frames = np.stack([np.clip(base + rng.normal(0, 2, base.shape), 0, 255) for _ in range(6)]).astype(np.uint8)
    frames[3, 10:30, 10:30] = 0  # an occluder
    frames[5] = frames[4]  # frozen
    one, a, b = (ql.FrameQuality(modality="tactile") for _ in range(3))
    alone = [one.reset(first=frames[0])] + [one.check(f) for f in frames[1:]]
    ra, rb = [a.reset(first=frames[0])], [b.reset(first=frames[0])]
    for f in frames[1:]:
        ra.append(a.check(f))
        rb.append(b.check(f))
    assert [r.flags for r in ra] == [r.flags for r in rb] == [r.flags for r in alone]
    assert [r.signals for r in ra] == [r.signals for r in alone]
    assert alone[3].flags == (ql.TACTILE_OCCLUDED,) and alone[5].flags == (ql.TACTILE_FROZEN,)


finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(j=arrays(np.float64, (6, 3), elements=finite), b=arrays(np.float64, 3, elements=finite))
def test_solve3_is_the_damped_lapack_solve(j, b):
    hess = j.T @ j
    damped = hess + 1e-9 * np.trace(hess) * np.eye(3)
    if np.linalg.cond(damped) > 1e8:
        return  # near-singular: both are ill-posed; _solve3 only has to stay finite
    if np.abs(hess).max() < 1e-100:  # found by hypothesis: entries ~1e-310 (subnormal), the
        # cofactors underflow, _solve3 gives the singular system's zero step, LAPACK inf / nan
        assert np.all(np.isfinite(_solve3(hess, b)))
        return
    ref = np.linalg.solve(damped, b)
    np.testing.assert_allclose(_solve3(hess, b), ref, rtol=1e-6,
                               atol=1e-9 * max(1.0, float(np.abs(ref).max())))


def test_solve3_of_a_singular_system_is_a_zero_step():
    assert np.array_equal(_solve3(np.zeros((3, 3)), np.ones(3)), np.zeros(3))


def test_value_jacobian_is_the_einsum_with_the_point_jacobian():
    rng = np.random.default_rng(2)
    g, x, lin_inv = rng.normal(size=(50, 2)), rng.normal(size=(50, 2)) * 10, rng.normal(size=(2, 2))
    ref = np.einsum("ni,ij,njk->nk", g, lin_inv, geo.point_jacobian(x))
    np.testing.assert_allclose(geo.value_jacobian(g @ lin_inv, x), ref, rtol=1e-12, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(a=arrays(st.sampled_from([np.float32, np.float64]), st.integers(1, 300),
                elements=st.floats(-1e4, 1e4, allow_nan=False, width=32)))
def test_partition_median_is_numpy_median(a):
    assert ql.median(a) == float(np.median(a))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int32])
def test_gray_of_integer_frames_is_the_float_conversion(dtype):
    img = np.random.default_rng(3).integers(0, 200, (5, 7, 3)).astype(dtype)
    assert np.array_equal(ql.gray(img), img.astype(np.float64).mean(axis=2))
    bad = np.full((4, 4), np.nan)
    assert np.array_equal(ql.gray(bad), np.zeros((4, 4)))


def test_blind_flags_are_the_blind_part_of_check():
    """DGML's cheap blindness test decides as the full check on clean, noise, blackout, dim,
    frozen and occluded frames."""
    import cv2

    rng = np.random.default_rng(4)
    base = cv2.GaussianBlur(rng.normal(128, 40, (20, 30)), (0, 0), 1.5)
    frames = [np.clip(base + rng.normal(0, 2, base.shape), 0, 255).astype(np.uint8) for _ in range(8)]
    frames[2] = rng.integers(0, 256, base.shape, dtype=np.uint8)  # noise
    frames[3] = np.zeros(base.shape, np.uint8)  # blackout
    frames[4] = (frames[1] * 0.05).astype(np.uint8)  # dim
    frames[5] = frames[1].copy()
    frames[5][5:12, 5:15] = 0  # occluder
    frames[6] = frames[5]  # frozen
    full, cheap = ql.FrameQuality(modality="camera"), ql.FrameQuality(modality="camera")
    full.reset(first=frames[0])
    cheap.reset(first=frames[0])
    for f in frames[1:]:
        report = full.check(f)
        assert cheap.blind_flags(f) == (report.flags if report.blind else ())
    assert cheap.blind_flags(frames[2]) == (ql.CAMERA_NOISE,)
    assert cheap.blind_flags(frames[3]) == cheap.blind_flags(frames[4]) == (ql.CAMERA_BLACKOUT,)


def test_slip_reference_stats_keep_two_references():
    """Tactile slip's reference statistics (std, half-size image) are the direct ones, and a
    contact-frame try between keyframe steps (two references in turn) hits the cache."""
    import cv2

    import estimators_synth as S
    from estimators.tactile_slip import TactileSlipEstimator

    est = TactileSlipEstimator(tactile=S.TACTILE)
    rng = np.random.default_rng(3)
    key, anchor = (rng.random((60, 80)).astype(np.float32) for _ in range(2))
    first = est._reference_stats(key)
    assert first[0] == float(key.std()) and np.array_equal(first[1], cv2.pyrDown(key))
    for _ in range(2):   # keyframe, contact frame, keyframe, ...: the same objects back
        assert est._reference_stats(anchor)[1] is est._reference_stats(anchor)[1]
        assert est._reference_stats(key)[1] is first[1]
    third = rng.random((60, 80)).astype(np.float32)   # a third reference evicts the oldest
    est._reference_stats(third)
    assert est._reference_stats(key)[1] is first[1]
    assert est._reference_stats(anchor)[0] == float(anchor.std())


def test_integer_frames_prepare_as_their_float_copies():
    """Tactile slip and ICP skip ``nan_to_num`` on integer frames: the same images as the
    float frame of the same values, and a float frame's NaN still becomes 0."""
    import estimators_synth as S
    from estimators.tactile_icp import TactileICPEstimator
    from estimators.tactile_slip import TactileSlipEstimator
    from fusion.protocols import Frame

    raw = np.random.default_rng(4).integers(0, 256, (S.TACTILE["height"], S.TACTILE["width"]), dtype=np.uint8)
    as_float = raw.astype(np.float64)
    frame = lambda img: Frame(index=1, stamp=0.1, camera=None, tactile=img)  # noqa: E731
    slip, icp = TactileSlipEstimator(tactile=S.TACTILE), TactileICPEstimator(tactile=S.TACTILE)
    for a, b in zip(slip.prepare(frame(raw)), slip.prepare(frame(as_float))):
        assert np.array_equal(a, b)
    assert np.array_equal(icp.depth(frame(raw)), icp.depth(frame(as_float)))
    as_float[3, 4] = np.nan
    assert np.isfinite(slip.prepare(frame(as_float))[0]).all()


def test_identity_memo_computes_once_per_object_and_keeps_the_last_used():
    from common.memo import IdentityMemo

    calls = []
    memo = IdentityMemo(lambda a: calls.append(a) or float(a.sum()), size=2)
    a, b, c, same_as_a = np.ones(3), np.zeros(3), np.full(3, 2.0), np.ones(3)
    assert [memo.get(x) for x in (a, b, a, b)] == [3.0, 0.0, 3.0, 0.0] and len(calls) == 2
    assert memo.get(same_as_a) == 3.0 and calls[-1] is same_as_a   # keyed by identity, not content
    memo.get(c)   # the least recently used (b) goes
    memo.get(same_as_a)
    n = len(calls)
    memo.get(b)
    assert len(calls) == n + 1 and calls[-1] is b
