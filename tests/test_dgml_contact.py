"""Loss of tactile contact, detected from the gel frames (estimators.quality.ContactMonitor), and
DGML's window inflation for it (estimators.dgml.CONTACT_INFLATION).

Synthetic gels: smooth illumination and vignetting (what a gel without contact keeps) plus an
imprint (fine detail) scaled by ``depth`` and seeded pixel noise. The DGML part reuses the tiny
model trained once by tests/test_dgml_stream.py's module fixtures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators import quality as ql

torch = pytest.importorskip("torch")

from estimators.dgml import CONTACT_INFLATION, DGMLEstimator  # noqa: E402
from estimators.errors import EstimatorError  # noqa: E402
from eval.corruptions import parse  # noqa: E402
from eval.store import Dataset  # noqa: E402
from fusion.protocols import Frame  # noqa: E402
from tests.test_dgml_stream import _frames, _one_thread, dataset, run  # noqa: E402,F401


def gel(*, depth: float, shape=(160, 120), seed: int = 0, noise: float = 1.0) -> np.ndarray:
    """(H, W) uint8 gel: vignetted illumination + ``depth`` x a contact imprint (blobs of a few
    px) + Gaussian pixel noise of ``noise`` grey levels."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w] / max(h, w)
    base = 140.0 + 40.0 * np.exp(-((u - 0.4) ** 2 + (v - 0.6) ** 2) / 0.3)
    rng = np.random.default_rng(seed)
    blobs = np.zeros(shape)
    for cy, cx in rng.integers(0, [h, w], size=(60, 2)):
        blobs += np.exp(-((np.arange(h)[:, None] - cy) ** 2 + (np.arange(w)[None] - cx) ** 2)
                        / (2 * (0.02 * max(h, w)) ** 2))
    img = base + depth * 60.0 * blobs + rng.normal(0.0, noise, shape)
    return np.clip(img.round(), 0, 255).astype(np.uint8)


def monitor(first: np.ndarray) -> ql.ContactMonitor:
    m = ql.ContactMonitor()
    m.reset(first=first)
    return m


def test_contact_frames_are_not_flagged_and_a_gel_without_contact_is():
    mon = monitor(gel(depth=1.0, seed=0))
    contact = gel(depth=1.0, seed=0, noise=1.0)  # same imprint, fresh noise draw irrelevant
    assert mon.fade(contact) == pytest.approx(0.0, abs=0.02) and not mon.lost(contact)
    released = gel(depth=0.0, seed=0)
    assert mon.fade(released) > 0.8 and mon.lost(released)
    # another imprint of the same strength (the object moved or rotated): still contact
    assert not mon.lost(gel(depth=1.0, seed=5))


def test_fading_imprint_fades_monotonically_and_flags_only_past_the_threshold():
    mon = monitor(gel(depth=1.0))
    depths = np.linspace(1.0, 0.0, 11)
    fades = np.array([mon.fade(gel(depth=d)) for d in depths])
    assert np.all(np.diff(fades) >= -1e-3) and fades[0] < 0.05 and fades[-1] > 0.8
    flagged = np.array([mon.lost(gel(depth=d)) for d in depths])
    np.testing.assert_array_equal(flagged, fades > ql.QualityConfig().contact_lost_fade)
    assert flagged[-1] and not flagged[:4].any()   # 70 % of the imprint left: in contact


@settings(max_examples=20, deadline=None)
@given(scale=st.sampled_from([(40, 30), (80, 60), (160, 120), (480, 360)]), seed=st.integers(0, 50))
def test_contrast_is_scale_free(scale, seed):
    """The same gel rendered at another size keeps its fade (the blocks are a share of the side)."""
    import cv2

    big_c, big_n = gel(depth=1.0, seed=seed, noise=0.0), gel(depth=0.0, seed=seed, noise=0.0)
    h, w = scale
    small = [cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA) for g in (big_c, big_n)]
    assert monitor(small[0]).lost(small[1]) and not monitor(small[0]).lost(small[0])


def test_no_imprint_at_the_start_never_flags():
    """A grasp that starts without an imprint (contrast below ``blank_std``) has none to lose."""
    flat = np.full((40, 30), 120, np.uint8)
    mon = monitor(flat)
    assert mon.fade(flat) == 0.0 and not mon.lost(np.zeros((40, 30), np.uint8))
    assert ql.imprint_contrast(flat) == 0.0


def _real_gel_frames():
    root = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
    import os

    root = Path(os.environ.get("INHAND_REAL_DATA", root)) / "gelsight_camera_slip"
    if not root.is_dir():
        pytest.skip(f"real recordings not found at {root}")
    return root


def test_real_gelsight_grasps_in_contact_are_never_flagged():
    """The 9 real grasps stay in contact throughout (at DGML's 40x30 input and at full size)."""
    import cv2

    from common.preprocess import resize

    root = _real_gel_frames()
    grasps = sorted(p for p in root.glob("object002_*") if list(p.glob("gelsight_img*.jpg")))
    assert grasps
    for g in grasps:
        files = sorted(g.glob("gelsight_img*.jpg"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
        frames = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2GRAY) for f in files]
        for fs in (frames, list(resize(np.stack(frames), (40, 30)))):
            mon = monitor(fs[0])
            assert not any(mon.lost(f) for f in fs[1:]), g.name


# -- DGML ---------------------------------------------------------------------------------------
def _stream(est, frames):
    est.reset(first_frame=frames[0])
    return [m for m in (est.update(frame=f) for f in frames[1:]) if m is not None]


def _lost_frames(seq, at=0.5):
    """The sequence's frames with the gel's contact lost from ``at`` (eval.corruptions)."""
    spec = parse(f"tactile:contact_lost(at={at})")[0]
    tac = spec.apply(seq.tactile, rng=np.random.default_rng(0))
    return [Frame(index=f.index, stamp=f.stamp, camera=f.camera, tactile=tac[f.index])
            for f in _frames(seq)], int(round(at * len(seq.stamps)))


def test_clean_frames_give_bit_identical_measurements(dataset, run):
    seq = Dataset.open(dataset).load("s06")
    est = DGMLEstimator.from_checkpoint(run)
    on = _stream(est, _frames(seq))
    off = _stream(DGMLEstimator.from_checkpoint(run, contact_inflation=0.0), _frames(seq))
    assert len(on) == len(off) > 1 and est.health["contact_lost_frames"] == 0
    for a, b in zip(on, off):
        np.testing.assert_array_equal(a.mean, b.mean)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        assert a.extras == b.extras and a.health == b.health
        assert ql.CONTACT_LOST not in a.health and "contact_lost_steps" not in a.extras


def test_windows_without_contact_are_inflated_by_their_share_and_flagged(dataset, run):
    seq = Dataset.open(dataset).load("s06")
    frames, t_lost = _lost_frames(seq)
    est = DGMLEstimator.from_checkpoint(run)
    on = _stream(est, frames)
    off = _stream(DGMLEstimator.from_checkpoint(run, contact_inflation=0.0), frames)
    assert len(on) == len(off) > 2 and est.health["contact_lost_frames"] > 0
    seen_lost = seen_clean = False
    for a, b in zip(on, off):
        np.testing.assert_array_equal(a.mean, b.mean)   # the network's input is untouched
        lost = sum(1 for t in range(a.i0, a.i1 + 1) if t >= t_lost)
        n = a.i1 - a.i0   # steps read after the window's reference step
        if lost == 0:
            seen_clean = True
            np.testing.assert_array_equal(a.covariance, b.covariance)
            assert ql.CONTACT_LOST not in a.health
            continue
        seen_lost = True
        assert ql.CONTACT_LOST in a.health and a.extras["contact_lost_steps"] == lost
        factor = 1.0 + CONTACT_INFLATION * min(lost, n) / n
        np.testing.assert_allclose(a.covariance, b.covariance * factor, rtol=1e-12)
    assert seen_lost and seen_clean


def test_contact_inflation_must_be_a_finite_non_negative_number(run):
    for bad in (float("nan"), -1.0, float("inf")):
        with pytest.raises(EstimatorError, match="contact_inflation"):
            DGMLEstimator.from_checkpoint(run, contact_inflation=bad)
