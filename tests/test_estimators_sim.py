"""Classical estimators on the simulator's ``small`` dataset (made once per test session).

Informative sequences: textured objects for the tactile estimators, objects that stay in view
for the camera; uninformative ones (smooth box/can for tactile) must say so by their health
flag and covariance. Full per-object table: ``python bench/estimators_accuracy.py``.
"""

from __future__ import annotations


import numpy as np
import pytest
from scipy.stats import chi2

from estimators.runner import build_classical, normalised_errors, run


@pytest.fixture(scope="module")
def dataset(small_dataset):
    from eval.store import Dataset

    return Dataset.open(small_dataset)


INFORMATIVE = [  # (estimator, sequence, paper-metric bounds mm / deg)
    ("optical_flow", "box_a_combined_00", 1.0, 3.0),
    ("tactile_slip", "tape_a_combined_00", 0.3, 1.0),
    ("tactile_icp", "wood_block_rotation_00", 0.3, 1.0),
]


@pytest.mark.parametrize("kind,name,tol_mm,tol_deg", INFORMATIVE)
def test_accurate_and_consistent_where_informative(dataset, kind, name, tol_mm, tol_deg):
    if name not in dataset.names:
        pytest.skip(f"{name} not in this dataset")
    seq = dataset.load(name)
    poses, ms = run(build_classical(kind, seq.meta["sensor"]), stamps=seq.stamps,
                    camera=seq.camera, tactile=seq.tactile)
    err = np.abs(poses - seq.ground_truth)
    assert np.mean(err[:, 0] + err[:, 1]) < tol_mm
    assert np.rad2deg(np.mean(err[:, 2])) < tol_deg
    nees = normalised_errors(ms, seq.ground_truth)
    assert np.mean(nees > chi2.ppf(0.99, 3)) <= 0.2, f"NEES quantiles {np.percentile(nees, [50, 90])}"


def test_smooth_object_is_uninformative_for_tactile(dataset):
    name = "can_b_rotation_00"
    if name not in dataset.names:
        pytest.skip(f"{name} not in this dataset")
    seq = dataset.load(name)
    _, ms = run(build_classical("tactile_slip", seq.meta["sensor"]), stamps=seq.stamps[:20],
                tactile=seq.tactile[:20])
    assert np.mean([m.extras["health_ok"] for m in ms]) < 0.2
    assert np.median([np.sqrt(m.covariance[0, 0]) for m in ms]) > 1.0
