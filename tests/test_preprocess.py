"""Preprocessing shared by every source: resampling by time, grayscale, resize."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.errors import InputError
from common.preprocess import resample_indices, resize, to_gray


def test_30hz_to_15hz_keeps_every_second_frame():
    stamps = np.arange(300) / 30.0
    idx = resample_indices(stamps, 15.0)
    assert np.array_equal(idx, np.arange(0, 300, 2))


@given(st.lists(st.floats(0.001, 0.2), min_size=2, max_size=80), st.floats(2.0, 60.0))
def test_resampled_frames_are_nearest_and_monotone(gaps, rate):
    stamps = np.concatenate([[0.0], np.cumsum(gaps)])
    idx = resample_indices(stamps, rate)
    assert np.all(np.diff(idx) >= 0)
    grid = stamps[0] + np.arange(idx.size) / rate
    assert grid[-1] <= stamps[-1] + 1e-6
    err = np.abs(stamps[idx] - grid)
    best = np.min(np.abs(stamps[None, :] - grid[:, None]), axis=1)
    assert np.allclose(err, best)


def test_resample_rejects_bad_stamps():
    with pytest.raises(InputError, match="strictly increasing"):
        resample_indices(np.array([0.0, 0.1, 0.1]), 15.0)
    with pytest.raises(InputError, match="positive"):
        resample_indices(np.array([0.0, 0.1]), 0.0)


def test_gray_and_resize():
    rgb = np.zeros((2, 8, 6, 3), np.uint8)
    rgb[..., 1] = 200
    gray = to_gray(rgb)
    assert gray.shape == (2, 8, 6) and gray.dtype == np.uint8 and int(gray[0, 0, 0]) == round(0.587 * 200)
    assert to_gray(gray) is gray
    with pytest.raises(InputError, match="uint8"):
        to_gray(rgb.astype(np.float32))
    small = resize(np.full((3, 160, 120), 7, np.uint8), (80, 60))
    assert small.shape == (3, 80, 60) and np.all(small == 7)
    assert resize(rgb, (4, 3)).shape == (2, 4, 3, 3)
