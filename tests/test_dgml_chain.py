"""One window chainer (dgml.chain): the experiments' predictor and the streaming estimator
agree on how windowed DGML outputs become changes since the grasp start."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dgml.chain import chain_window, overlapping_windows
from fusion import se2


@given(st.integers(2, 120), st.integers(2, 30))
def test_windows_cover_every_step_and_overlap_by_one(length, window):
    spans = overlapping_windows(length, window)
    assert spans[0][0] == 0 and spans[-1][1] == length
    for (_, e0), (s1, _) in zip(spans, spans[1:]):
        assert s1 == e0 - 1  # the next window re-reads the previous window's last step
    assert all(e - s <= window for s, e in spans)


@settings(max_examples=50)
@given(st.integers(2, 80), st.integers(2, 25), st.integers(0, 2**31 - 1))
def test_chaining_true_window_changes_rebuilds_the_trajectory(length, window, seed):
    rng = np.random.default_rng(seed)
    gt = se2.cumulative_compose(rng.normal(0, 1, (length - 1, 3)) * [1, 1, 0.05])
    changes = np.zeros((length, 3))
    for s, e in overlapping_windows(length, window):
        chain_window(changes, s, se2.between(gt[s], gt[s:e]))
    np.testing.assert_allclose(se2.between(gt, changes), 0, atol=1e-9)


def test_predictor_and_streaming_estimator_chain_alike():
    """A tiny windowed model: ``predict_changes`` equals the streaming estimator's partial
    measurements composed onto the chained window ends (same network, eager step), at every
    step but the overlap steps. There the predictor stores the next window's first output
    composed on (the change from a step to itself: about 0 for a trained model, not for this
    random one); the estimator's window end is the reference of the next window."""
    torch = pytest.importorskip("torch")
    from dgml.evaluate import predict_changes
    from dgml.model import ModelConfig, build_model
    from dgml.presets import get_preset
    from estimators.dgml import DGMLEstimator
    from fusion.protocols import Frame

    torch.manual_seed(0)
    torch.set_num_threads(1)
    preset, window, n = get_preset("tiny"), 6, 17
    model = build_model(ModelConfig(preset=preset, variant="dgml", mode="windowed",
                                    window=window)).eval()
    rng = np.random.default_rng(0)
    cam = rng.integers(0, 256, (n, *preset.camera_hw), dtype=np.uint8)
    tac = rng.integers(0, 256, (n, *preset.tactile_hw), dtype=np.uint8)
    changes, _, _ = predict_changes(model, camera=cam, tactile=tac, length=n)
    est = DGMLEstimator(model=model, fast=False, emit="partial")
    est.reset(first_frame=Frame(index=0, stamp=0.0, camera=cam[0], tactile=tac[0]))
    starts = {s for s, _ in overlapping_windows(n, window)}
    base, compared = np.zeros(3), 0
    for t in range(1, n):
        m = est.update(frame=Frame(index=t, stamp=t / 15.0, camera=cam[t], tactile=tac[t]))
        pose = se2.compose(base, m.mean)
        if t not in starts:
            np.testing.assert_allclose(pose, changes[t], atol=1e-5)
            compared += 1
        if t - m.i0 == window - 1:  # a window end: the next window's reference
            base = pose
    assert compared == n - len(starts)
