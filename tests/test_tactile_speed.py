"""The tactile estimators' speed helpers against the code they replaced (issue 13: the speed
work must not change outputs): the shared high-pass memo, the half-size images shared by phase
correlation and ECC, the per-map std cache, the restart's basin test."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators import geometry as geo
from estimators import tactile_direct as td
from estimators import tactile_slip as ts
from fusion.protocols import Frame

AFFINE = np.array([[0.15, 0.0, -8.925], [0.0, 0.15, -11.925]])  # the simulator's gel, 0.15 mm/px
SENSOR = {"height": 160, "width": 120, "channels": 1, "mm_per_px": 0.15,
          "hand_from_image": AFFINE.tolist(), "markers": False}


def _gel(seed: int, shift: float = 0.0) -> np.ndarray:
    """(160, 120) uint8 textured gel image, the texture moved by ``shift`` px along x."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (160, 120)).astype(np.float32), (0, 0), 2.0)
    m = np.float32([[1, 0, shift], [0, 1, 0.5 * shift]])
    tex = cv2.warpAffine(tex, m, (120, 160), borderMode=cv2.BORDER_REFLECT)
    return np.clip(128 + 400 * tex + rng.normal(0, 1.0, tex.shape), 0, 255).astype(np.uint8)


def _old_highpass(gray: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """What tactile slip's ``prepare`` and tactile ICP's ``depth`` each computed before."""
    hp = gray - ts.lowpass(gray, sigma)
    return hp, cv2.GaussianBlur(hp, (0, 0), 1.0)


def test_highpass_memo_is_the_direct_computation_and_follows_the_content():
    img = _gel(0).astype(np.float32)
    hp, blurred = ts.gel_highpass(img, 6.0)
    ref_hp, ref_blurred = _old_highpass(img, 6.0)
    assert np.array_equal(hp, ref_hp) and np.array_equal(blurred, ref_blurred)
    assert not hp.flags.writeable and not blurred.flags.writeable  # shared: read-only
    again = ts.gel_highpass(img.copy(), 6.0)  # same content, another buffer: the same arrays
    assert again[0] is hp and again[1] is blurred
    assert ts.gel_highpass(img, 3.0)[0] is not hp  # another sigma: its own entry
    img[:40] = 0.0  # a caller reusing its buffer gets that content's images
    new_hp, new_blurred = ts.gel_highpass(img, 6.0)
    assert np.array_equal(new_blurred, _old_highpass(img, 6.0)[1]) and new_hp is not hp


def _old_slip_prepare(est: ts.TactileSlipEstimator, frame: Frame):
    """tactile slip's ``prepare`` before the memo (one-channel gel without markers)."""
    gray = np.nan_to_num(np.asarray(frame.tactile).astype(np.float32))
    hp = gray - ts.lowpass(gray, est.config.highpass_sigma_px)
    fine = gray[::2, ::2] - cv2.GaussianBlur(gray, (0, 0), 1.0)[::2, ::2]
    noise = 1.4826 * float(np.median(np.abs(fine - np.median(fine))))
    return cv2.GaussianBlur(hp, (0, 0), 1.0), hp, noise


def test_slip_imprint_and_icp_depth_are_what_they_were_and_share_one_highpass():
    pytest.importorskip("kiss_icp")
    from estimators.tactile_icp import TactileICPEstimator

    slip, icp = ts.TactileSlipEstimator(tactile=SENSOR), TactileICPEstimator(tactile=SENSOR)
    frame = Frame(index=1, stamp=0.1, tactile=_gel(1))
    imprint, marker_hp, noise = slip.prepare(frame)
    old = _old_slip_prepare(slip, frame)
    assert np.array_equal(imprint, old[0]) and np.array_equal(marker_hp, old[1]) and noise == old[2]
    z = icp.depth(frame)
    assert np.array_equal(z, old[0] * np.float32(icp.config.mm_per_level))
    assert ts.gel_highpass(frame.tactile.astype(np.float32), 6.0)[1] is imprint  # one computation


def test_phase_search_with_the_callers_half_size_images_is_the_same_warp():
    ref, cur = (ts.gel_highpass(_gel(2, s).astype(np.float32), 6.0)[1] for s in (0.0, 3.0))
    half = (cv2.pyrDown(ref), cv2.pyrDown(cur))
    for kw in (dict(accept=0.0, search=0.0, step=1.0), dict(accept=np.inf, search=0.3, step=0.1)):
        assert np.array_equal(geo.phase_search(ref, cur, predicted=0.02, **kw),
                              geo.phase_search(ref, cur, predicted=0.02, half=half, **kw))


def _run(est, frames):
    est.reset(first_frame=Frame(index=0, stamp=0.0, tactile=frames[0]))
    out = []
    for i, f in enumerate(frames[1:], 1):
        m = est.update(frame=Frame(index=i, stamp=0.1 * i, tactile=f))
        out.append((m.mean.copy(), m.covariance.copy(), m.i0, m.health, dict(m.extras)))
    return out


def test_estimators_with_the_memo_give_what_they_give_without_it(monkeypatch):
    """Tactile slip and ICP on one stream, the high-pass memo on and replaced by the direct
    computation: identical measurements (means, covariances, keyframes, flags, extras)."""
    pytest.importorskip("kiss_icp")
    from estimators.tactile_icp import TactileICPEstimator

    frames = [_gel(3, 0.7 * i) for i in range(8)]
    frames[5] = frames[4]  # a repeated frame: a memo hit across steps

    def both():
        slip, icp = ts.TactileSlipEstimator(tactile=SENSOR), TactileICPEstimator(tactile=SENSOR)
        return _run(slip, frames), _run(icp, frames)

    memo = both()
    monkeypatch.setattr(ts, "gel_highpass", lambda g, s: _old_highpass(np.asarray(g, np.float32), s))
    monkeypatch.setattr("estimators.tactile_icp.gel_highpass",
                        lambda g, s: _old_highpass(np.asarray(g, np.float32), s))
    direct = both()
    for a_run, b_run in zip(memo, direct):
        for a, b in zip(a_run, b_run):
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
            assert a[2:] == b[2:]


def test_icp_std_cache_is_numpy_std_per_map():
    pytest.importorskip("kiss_icp")
    from estimators.tactile_icp import TactileICPEstimator

    icp = TactileICPEstimator(tactile=SENSOR)
    icp.reset(first_frame=Frame(index=0, stamp=0.0, tactile=_gel(4)))
    maps = [icp.depth(Frame(index=i, stamp=0.0, tactile=_gel(4, i))) for i in range(5)]
    for z in maps + maps[::-1]:  # evicted and recomputed, or hit: always the map's own std
        assert icp._std(z) == float(z.std())
    z = maps[0].copy()
    assert icp._std(z) == float(maps[0].std())  # keyed by the array: a copy is computed anew


motion = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-np.pi, np.pi))


@settings(max_examples=100, deadline=None)
@given(a=motion, b=motion, seed=st.integers(0, 2**31))
def test_max_displacement_is_the_largest_over_the_points(a, b, seed):
    """The corner formula against brute force over the points and a dense grid of their box."""
    a, b = np.array(a), np.array(b)
    pts = np.random.default_rng(seed).uniform(-12, 12, (40, 2))
    lo, hi = pts.min(0), pts.max(0)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 25), np.linspace(lo[1], hi[1], 25))
    dense = np.vstack([pts, np.column_stack([gx.ravel(), gy.ravel()])])
    brute = np.linalg.norm(geo.apply(a, dense) - geo.apply(b, dense), axis=1).max()
    got = td.max_displacement(a, b, pts)
    assert got == pytest.approx(brute, rel=1e-9, abs=1e-9)  # the box's corners are in the grid
    assert got >= np.linalg.norm(geo.apply(a, pts) - geo.apply(b, pts), axis=1).max() - 1e-9


def _depth(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = cv2.GaussianBlur(rng.normal(size=(160, 120)).astype(np.float32), (0, 0), 2.0)
    return (z - cv2.GaussianBlur(z, (0, 0), 6.0)) * np.float32(0.05)


def _registration(**kw) -> td.DirectRegistration:
    args = dict(affine=AFFINE, iterations=8, accept=0.6, retry=0.25, restart=True, floor_mm=0.002,
                max_std=(30.0, 30.0, 1.0), max_independent=200.0, min_std_px=0.03)
    return td.DirectRegistration(**{**args, **kw})


@pytest.mark.parametrize("truth,noise,skipped", [((0.3, -0.2, 0.02), 0.4, True),
                                                 ((0.3, -0.2, 0.02), 0.8, False),
                                                 ((1.5, -1.0, 0.3), 0.0, False)])
def test_basin_skip_ends_where_the_restarts_solve_does(truth, noise, skipped):
    """A restart (forced by noise, or by a far guess) with the basin test on ends within 1e-4
    of the full restart; a weak first result (ratio above the bound) or a far guess is solved.
    (Here the global guess lies about 2 px off, so the bound is 2.5 px.)"""
    z = _depth(5)
    cur = cv2.warpAffine(z, geo.pixel_warp(AFFINE, np.array(truth)), (120, 160))
    cur = cur + np.random.default_rng(6).normal(0, noise * float(z.std()), cur.shape).astype(np.float32)
    samples = geo.grid_samples(z, AFFINE, 3)
    full = _registration().register(samples, z, cur, guess=np.zeros(3))
    fast = _registration(basin_px=2.5, basin_ratio=0.4)
    solves = []
    refine = fast._refine
    fast._refine = lambda *a: solves.append(1) or refine(*a)
    res = fast.register(samples, z, cur, guess=np.zeros(3))
    assert res.restarted and full.restarted and len(solves) == (1 if skipped else 2)
    assert np.abs(res.motion - full.motion).max() < 1e-4
    assert res.residual_ratio == pytest.approx(full.residual_ratio, abs=1e-4)
    assert res.ok == full.ok


def test_basin_test_needs_both_a_good_first_result_and_a_near_guess():
    reg = _registration(basin_px=1.5, basin_ratio=0.4)
    pts = geo.grid_samples(_depth(7), AFFINE, 3)[1]
    first, near = np.array([0.1, 0.2, 0.01]), np.array([0.12, 0.19, 0.011])
    far = np.array([0.1, 0.2, 0.05])  # 0.04 rad: about 4 px at the gel's corners
    assert reg._same_basin(0.3, near, first, pts)
    assert not reg._same_basin(0.45, near, first, pts)  # weak alignment: flat minima, solve
    assert not reg._same_basin(0.3, far, first, pts)
    assert not _registration()._same_basin(0.3, first, first, pts)  # off by default


def test_icp_cloud_values_are_grid_samples_without_gradients():
    pytest.importorskip("kiss_icp")
    from estimators.tactile_icp import _grid_values

    z = _depth(8)
    for step in (1, 3, 4):
        _, p_hand, _, vals = geo.grid_samples(z, AFFINE, step)
        got_hand, got_vals = _grid_values(z, AFFINE, step)
        assert np.array_equal(got_hand, p_hand) and np.array_equal(got_vals, vals)


@settings(max_examples=20, deadline=None)
@given(m=motion)
def test_icp_overlap_is_the_share_of_the_keyframe_cloud_in_the_box(m):
    """The per-column bounds test against ``np.mean(np.all(..., axis=1))`` it replaced."""
    pytest.importorskip("kiss_icp")
    from estimators.tactile_icp import TactileICPEstimator

    icp = TactileICPEstimator(tactile=SENSOR)
    icp.reset(first_frame=Frame(index=0, stamp=0.0, tactile=_gel(9)))
    obs = icp._observation(np.array(m), np.eye(3), 0.1, 0.05, points=1, fallback=0.0)
    moved = geo.apply(np.array(m), icp.ref_cloud[:, :2])
    lo, hi = icp._hand_box()
    assert obs.overlap == float(np.mean(np.all((moved >= lo) & (moved <= hi), axis=1)))


def _old_direct_fit(samples, cur, warp, affine, *, floor, max_std, max_independent, min_std_px,
                    fit_gain):
    """``geo.direct_fit`` as it was (boolean-masked gathers on every call)."""
    h, w = cur.shape
    p_px, p_hand, grad, ref_vals = samples
    q_px = p_px @ warp[:, :2].T.astype(np.float64) + warp[:, 2]
    inside = (q_px[:, 0] >= 0) & (q_px[:, 1] >= 0) & (q_px[:, 0] <= w - 1) & (q_px[:, 1] <= h - 1)
    motion = geo.fit_rigid(p_hand, geo.to_hand(affine, q_px))
    back = cv2.warpAffine(cur, warp.astype(np.float32), (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    a = ref_vals[inside]
    b = back[p_px[inside, 1].astype(int), p_px[inside, 0].astype(int)].astype(np.float64)
    gain = float(a @ b) / max(float(b @ b), 1e-9) if fit_gain else 1.0
    lin_inv = np.linalg.inv(affine[:, :2])
    cov = geo.image_alignment_covariance(grad[inside], geo.apply(motion, p_hand[inside]), a - gain * b,
                                         lin_inv, floor=floor, max_std=max_std)
    scale = geo.mm_per_px(affine)
    floor_mm = min_std_px * scale
    radius = 0.5 * min(h, w) * scale
    floor_cov = np.diag([floor_mm**2, floor_mm**2, (floor_mm / radius) ** 2])
    rel = float(np.sqrt(np.mean((a - gain * b) ** 2) / max(np.mean((a - a.mean()) ** 2), 1e-12))) \
        if a.size else 1.0
    return motion, cov * max(1.0, int(inside.sum()) / max_independent) + floor_cov, rel


@pytest.mark.parametrize("m,gain", [((0.0, 0.0, 0.0), False), ((0.01, -0.02, 0.001), True),
                                    ((1.0, 0.5, 0.1), False), ((-3.0, 2.0, 0.4), True)])
def test_direct_fit_is_the_masked_computation_bit_for_bit(m, gain):
    """direct_fit's views (every sample inside) and flat gather against the code it replaced;
    the larger motions take samples out of the frame (the masked path)."""
    z = _depth(10)
    samples = geo.grid_samples(z, AFFINE, 4)
    args = dict(floor=0.002, max_std=(30.0, 30.0, 1.0), max_independent=200.0, min_std_px=0.03,
                fit_gain=gain)
    warp = geo.pixel_warp(AFFINE, np.array(m))
    cur = cv2.warpAffine(z, warp, (120, 160))
    got, old = geo.direct_fit(samples, cur, warp, AFFINE, **args), _old_direct_fit(samples, cur, warp, AFFINE, **args)
    assert np.array_equal(got[0], old[0]) and np.array_equal(got[1], old[1]) and got[2] == old[2]


def test_restart_follows_a_jump_not_slow_growth():
    """With ``retry_jump`` a first result above ``retry`` is restarted on a reference's first
    step, on a jump over the previous ratio and above ``accept``; not while the ratio grows
    slowly in between."""
    reg, a, b = _registration(retry_jump=1.1), object(), object()
    assert not reg._restart_needed(a, 0.2)  # below retry: never
    assert reg._restart_needed(a, 0.3)  # no previous result
    reg._last = (a, 0.3)
    assert not reg._restart_needed(a, 0.32)  # +7 %: the same minimum as the keyframe ages
    assert reg._restart_needed(a, 0.34)  # +13 %: a jump
    assert reg._restart_needed(b, 0.32)  # a new reference
    reg._last = (a, 0.58)
    assert reg._restart_needed(a, 0.61)  # above accept: always (else KISS-ICP would run)
    off = _registration()
    off._last = (a, 0.3)
    assert off._restart_needed(a, 0.3)  # retry_jump 0: every step above retry


def test_a_tracked_keyframe_skips_the_restart_until_a_jump():
    """Steps against one keyframe at the same residual level: only the first is restarted; a
    far guess (the basin lost, the ratio jumps) is, and ends where ``retry_jump`` 0 ends."""
    z = _depth(5)
    samples = geo.grid_samples(z, AFFINE, 3)
    noisy = np.random.default_rng(6).normal(0, 0.4 * float(z.std()), z.shape).astype(np.float32)
    reg = _registration(retry_jump=1.1)
    cur = [cv2.warpAffine(z, geo.pixel_warp(AFFINE, np.array(t)), (120, 160)) + noisy
           for t in ((0.3, -0.2, 0.02), (0.31, -0.205, 0.0205), (0.32, -0.21, 0.021))]
    res = [reg.register(samples, z, cur[0], guess=np.zeros(3))]
    for c in cur[1:]:
        res.append(reg.register(samples, z, c, guess=res[-1].motion))
    assert [r.restarted for r in res] == [True, False, False] and all(r.ok for r in res)
    assert _registration().register(samples, z, cur[1], guess=res[0].motion).restarted  # rule 0
    far = cv2.warpAffine(z, geo.pixel_warp(AFFINE, np.array((1.5, -1.0, 0.3))), (120, 160))
    got = reg.register(samples, z, far, guess=res[-1].motion)
    want = _registration().register(samples, z, far, guess=res[-1].motion)
    assert got.restarted and np.abs(got.motion - want.motion).max() < 1e-9


def test_a_forced_restart_ends_where_the_rule_before_ends():
    """A first result the jump rule left alone is reported as a skipped restart; given the
    restart (``restart_skipped``) it ends where ``retry_jump`` 0 ends, bit for bit."""
    z = _depth(5)
    samples = geo.grid_samples(z, AFFINE, 3)
    noisy = np.random.default_rng(6).normal(0, 0.4 * float(z.std()), z.shape).astype(np.float32)
    cur = [cv2.warpAffine(z, geo.pixel_warp(AFFINE, np.array(t)), (120, 160)) + noisy
           for t in ((0.3, -0.2, 0.02), (0.31, -0.205, 0.0205))]
    reg = _registration(retry_jump=1.1)
    first = reg.register(samples, z, cur[0], guess=np.zeros(3))
    second = reg.register(samples, z, cur[1], guess=first.motion)
    assert not reg.skipped_restart(first) and reg.skipped_restart(second)
    forced = reg.restart_skipped(samples, z, cur[1], guess=first.motion, result=second)
    want = _registration().register(samples, z, cur[1], guess=first.motion)
    assert forced.restarted and not reg.skipped_restart(forced)
    assert np.array_equal(forced.motion, want.motion) and forced.residual_ratio == want.residual_ratio
    assert not _registration().skipped_restart(want)  # retry_jump 0 never skips


def test_icp_restarts_every_step_that_renews_the_reference():
    """Tactile ICP with ``direct_retry_jump``: a step whose result becomes the next keyframe
    (its error would carry into every later step) is restarted as with ``direct_retry_jump``
    0, registered a second time where the rule had skipped it; other steps may skip."""
    pytest.importorskip("kiss_icp")
    from estimators.tactile_icp import TactileICPConfig, TactileICPEstimator

    rng = np.random.default_rng(11)
    frames = [np.clip(_gel(3, 0.6 * i).astype(np.float32) + rng.normal(0, 60, (160, 120)), 0, 255)
              .astype(np.uint8) for i in range(16)]
    est = TactileICPEstimator(tactile=SENSOR, config=TactileICPConfig(direct_retry_jump=1.1,
                                                                      min_overlap=0.97))
    calls: list = []

    def spy(method):
        def call(*a, **k):
            calls.append(method(*a, **k))
            return calls[-1]
        return call

    est.direct.register = spy(est.direct.register)
    est.direct.restart_skipped = spy(est.direct.restart_skipped)
    est.reset(first_frame=Frame(index=0, stamp=0.0, tactile=frames[0]))
    renewing, skipping = [], []
    for i, f in enumerate(frames[1:], 1):
        calls.clear()
        est.update(frame=Frame(index=i, stamp=0.1 * i, tactile=f))
        last = calls[-1]
        (renewing if est.chain.renewed else skipping).append((len(calls), last))
    assert renewing and all(c.restarted or c.residual_ratio < 0.25 for _, c in renewing)
    assert any(n == 2 for n, _ in renewing)  # skipped by the rule, then given the restart
    assert any(not c.restarted and c.residual_ratio >= 0.25 for _, c in skipping)
