"""eval.experiments.motion_error: a source's rotation error binned by the true motion."""

import numpy as np
import pytest

from eval.experiments.motion_error import by_motion, window_rows
from eval.experiments.tracking import reference_poses
from fusion import se2
from fusion.types import Measurement
from tests.conftest import make_sequence


class _OneSequence:
    """The one method of ``Dataset`` that :func:`window_rows` uses."""

    def __init__(self, seq):
        self.seq = seq

    def load(self, name):
        assert name == self.seq.name
        return self.seq


def _shrunk_source(gain: float, std: float, span: int = 4):
    """Windows of ``span`` steps whose rotation is ``gain`` x the true one, claiming ``std`` rad."""
    def source(seq):
        ref = reference_poses(seq)
        out = []
        for i0 in range(0, seq.length - span, span):
            true = se2.between(ref[i0], ref[i0 + span])
            mean = np.array([true[0], true[1], gain * true[2]])
            out.append(Measurement(mean, np.diag([1.0, 1.0, std ** 2]), i0, i0 + span,
                                   seq.stamps[i0], seq.stamps[i0 + span], "shrunk"))
        return out
    return source


def test_window_rows_measure_the_error_and_the_shrinkage():
    seq = make_sequence(length=41, seed=3)
    rows = window_rows(_OneSequence(seq), [seq.name], _shrunk_source(0.5, 0.01))
    assert rows.shape == (10, 4)
    # error = (0.5 - 1) x true rotation: its magnitude is half the true rotation
    np.testing.assert_allclose(np.abs(rows[:, 1]), 0.5 * rows[:, 0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rows[:, 2], np.degrees(0.01))
    np.testing.assert_allclose(rows[:, 3], 0.5 * rows[:, 0], rtol=1e-9, atol=1e-12)


def test_by_motion_bins_and_an_honest_source_has_nees_one():
    rng = np.random.default_rng(0)
    true = rng.uniform(0.0, 30.0, 20000)
    std = np.full_like(true, 2.0)
    err = rng.normal(0.0, 2.0, true.size)
    rows = np.stack([true, err, std, true], axis=1)
    bins = by_motion(rows, edges=(0.0, 10.0, 20.0, 30.0))
    assert [b["n"] for b in bins] == [int(np.sum((true >= lo) & (true < lo + 10))) for lo in (0, 10, 20)]
    for b in bins:
        assert b["nees_rot"] == pytest.approx(1.0, abs=0.06)
        assert b["rms_claimed_std_deg"] == pytest.approx(2.0)
        assert b["predicted_over_true"] == pytest.approx(1.0)
    # a source whose error grows with the motion while its claim stays flat: NEES rises by bin
    grow = np.stack([true, 0.3 * true * rng.choice([-1.0, 1.0], true.size), std, 0.7 * true], axis=1)
    nees = [b["nees_rot"] for b in by_motion(grow, edges=(0.0, 10.0, 20.0, 30.0))]
    assert nees == sorted(nees) and nees[-1] > 10 * nees[0]
    assert by_motion(grow)[0]["predicted_over_true"] == pytest.approx(0.7)


def test_by_motion_leaves_empty_bins_out():
    rows = np.array([[1.0, 0.1, 1.0, 1.0], [25.0, 3.0, 1.0, 20.0]])
    assert [(b["lo_deg"], b["n"]) for b in by_motion(rows)] == [(0.0, 1), (15.0, 1)]


def test_fit_motion_term_finds_a_motion_proportional_error_and_none_where_there_is_none():
    from eval.experiments.motion_error import fit_motion_term

    rng = np.random.default_rng(0)
    n = 4000
    pred = np.abs(rng.normal(0.0, 3.0, (n, 3)))
    var = np.full((n, 3), 0.25)
    err = rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(np.stack([0.25 + (0.4 * pred[:, 0]) ** 2,
                                                           np.full(n, 0.25), np.full(n, 0.25)], 1))
    fit = fit_motion_term(err, var, pred)
    assert fit[0]["k"] == pytest.approx(0.4, rel=0.1) and fit[0]["s2"] == pytest.approx(1.0, rel=0.2)
    assert fit[0]["nees_top10_before"] > 5 * fit[0]["nees_top10_after"]
    assert fit[1]["k"] < 0.05 and fit[1]["s2"] == pytest.approx(1.0, rel=0.1)


def test_with_term_widens_the_claim_by_the_true_rotation():
    from eval.experiments.motion_error import with_term

    rows = np.array([[0.0, 0.1, 2.0, 0.0], [20.0, 5.0, 2.0, 15.0]])
    out = with_term(rows, 1.0, 0.2)
    np.testing.assert_allclose(out[:, 2], [2.0, np.hypot(2.0, 4.0)])
    np.testing.assert_array_equal(out[:, [0, 1, 3]], rows[:, [0, 1, 3]])
    assert rows[1, 2] == 2.0                      # a copy


def test_gains_tell_a_biased_reading_from_a_noisy_one():
    """A reading that is a fixed share of the motion is corrected by the gain; an unbiased but
    noisy one is attenuated (slope of measured on true below 1) while its gain stays ~1."""
    from eval.experiments.motion_error import gains

    rng = np.random.default_rng(1)
    true = rng.normal(0.0, 2.0, (6000, 3))
    short = gains(0.7 * true, true)
    assert all(r["attenuation"] == pytest.approx(0.7) and r["gain"] == pytest.approx(1 / 0.7) for r in short)
    assert all(r["rms_error_with_gain"] < 1e-9 < r["rms_error"] for r in short)
    # measured = a noisy reading of a quantity that is itself a shrunk estimate of the truth:
    # the truth regressed on it has slope ~1, it on the truth ~0.5
    reading = rng.normal(0.0, 2.0, (6000, 3))
    truth = reading + rng.normal(0.0, 2.0, (6000, 3))
    noisy = gains(reading, truth)
    assert all(r["attenuation"] == pytest.approx(0.5, abs=0.05) for r in noisy)
    assert all(r["gain"] == pytest.approx(1.0, abs=0.05) for r in noisy)
    assert all(r["rms_error_with_gain"] >= r["rms_error"] - 0.01 for r in noisy)
