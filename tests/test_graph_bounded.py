"""The fixed-lag graph stays bounded over long grasps: iSAM2 holds a bounded number of variables
and factor slots (marginalised factors' slots are reused), no keyframe measurement is dropped as
stale, and the estimates equal those of the graph as it was before (bench/tracker_speed.py's
``GraphLagBefore``: slots left empty, one joint-marginal query per projected measurement)."""

from __future__ import annotations

import runpy
from pathlib import Path

import gtsam
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fusion.trackers import FactorGraphTracker, exact_start
from fusion.pose1 import eigenvalues_above_one
from fusion.trackers.graph import _floored

BENCH = runpy.run_path(str(Path(__file__).resolve().parents[1] / "bench" / "tracker_speed.py"))
LAG = 10


def _stream(steps: int, seed: int = 0):
    """Odometry, a 20-step window and three keyframe estimators whose keyframes live 20-60 steps
    (older than the lag), along a seeded random motion."""
    return BENCH["keyframe_grasp"](steps, (20, 60), seed=seed)


def _run(tr, stream, probe=None):
    tr.start(prior=exact_start(), index=0)
    poses, covs = [], []
    for k, ms in enumerate(stream):
        tr.advance(index=k + 1, stamp=float(k + 1))
        for m in ms:
            assert tr.add(measurement=m)
        pose, cov = tr.current()
        poses.append(pose)
        covs.append(cov)
        if probe is not None:
            probe(k + 1, tr)
    return np.array(poses), np.array(covs)


def _sizes(tr) -> tuple[int, int]:
    isam = tr._sm.getISAM2()
    return isam.getLinearizationPoint().size(), isam.getFactorsUnsafe().size()


def test_the_smoother_holds_a_bounded_number_of_variables_and_factor_slots():
    sizes: dict[int, tuple[int, int]] = {}
    tr = FactorGraphTracker(lag=LAG, keep_history=False)
    stream = _stream(300)
    _run(tr, stream, probe=lambda t, tr: sizes.__setitem__(t, _sizes(tr)))
    variables = np.array([v for v, _ in sizes.values()])
    slots = np.array([s for _, s in sizes.values()])
    assert variables.max() <= LAG + 2
    # 6 factors per step: without slot reuse the list would hold ~1800 slots at step 300
    assert slots.max() <= 12 * (LAG + 2)
    assert slots[-100:].max() <= slots[50:150].max()   # no growth after the window filled
    c = tr.health.counters()
    assert c.rejected_stale == 0 and c.accepted == sum(map(len, stream))


def test_the_graph_before_grows_its_factor_list():
    """The cause of the growing cost, measured: without slot reuse the factor list grows by one
    slot per factor ever added while the live factors stay bounded."""
    tr = BENCH["GraphLagBefore"](lag=LAG, keep_history=False)
    _run(tr, _stream(100))
    f = tr._sm.getISAM2().getFactorsUnsafe()
    live = sum(1 for j in range(f.size()) if f.exists(j))
    assert f.size() >= 6 * 100 and live <= 12 * (LAG + 2)


def test_same_estimates_as_the_graph_before_on_a_seeded_stream():
    stream = _stream(150, seed=3)
    new = FactorGraphTracker(lag=LAG, keep_history=False)
    old = BENCH["GraphLagBefore"](lag=LAG, keep_history=False)
    p1, c1 = _run(new, stream)
    p0, c0 = _run(old, stream)
    # elimination orders differ with the reused slots: rounding only
    np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-5)
    scale = np.abs(c0).max(axis=(1, 2))[:, None, None]
    assert np.all(np.abs(c1 - c0) <= 1e-6 * scale)
    assert new.health.counters() == old.health.counters()


def test_prefetched_joint_equals_pairwise_joint_queries():
    """The per-step prefetch is only a cache: each pair read from it equals its own query."""
    stream = _stream(80, seed=1)
    tr = FactorGraphTracker(lag=LAG, keep_history=False)
    _run(tr, stream[:-1])
    t = len(stream)
    tr.advance(index=t, stamp=float(t))
    for m in stream[-1]:
        tr.add(measurement=m)
    tr._prefetch_joint()
    assert tr._joint is not None
    keys = sorted(tr._joint[0])
    assert len(keys) >= 2
    isam = tr._sm.getISAM2()
    for i in keys:
        for j in keys:
            if i != j:
                own = isam.jointMarginalCovariance(gtsam.KeyVector([i, j])).fullMatrix()
                np.testing.assert_allclose(tr._joint_of(i, j), own, rtol=1e-9, atol=1e-15)
    tr.current()
    assert tr._joint is None   # dropped with the update it was read from


def test_lag_longer_than_the_grasp_equals_full_isam2():
    """Cross-check against GTSAM's own iSAM2: a window that never marginalises (slot reuse and
    the prefetch on) gives the full smoother's filtered estimates."""
    stream = _stream(60, seed=2)
    p1, c1 = _run(FactorGraphTracker(lag=200, keep_history=False), stream)
    p0, c0 = _run(FactorGraphTracker(keep_history=False), stream)
    np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-7)
    scale = np.abs(c0).max(axis=(1, 2))[:, None, None]
    assert np.all(np.abs(c1 - c0) <= 1e-6 * scale)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=9, max_size=9), st.floats(-12, 12))
@example(entries=[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0], log_scale=12.0)  # condition 5e12
@example(entries=[1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 0.001953125, 0.0], log_scale=11.0)  # eigh path, nothing raised
def test_floor_shortcut_agrees_with_the_eigendecomposition(entries, log_scale):
    a = np.array(entries).reshape(3, 3)
    cov = 10.0 ** log_scale * (a @ a.T) * np.outer([1e-3, 1e-3, 1e-5], [1e-3, 1e-3, 1e-5])
    scaled = cov / np.outer([1e-3, 1e-3, 1e-5], [1e-3, 1e-3, 1e-5])
    if eigenvalues_above_one(scaled):   # never claims it when an eigenvalue is at or below the floor
        assert np.linalg.eigvalsh(scaled).min() > 1.0
    out = _floored(cov)
    w = np.linalg.eigvalsh(out / np.outer([1e-3, 1e-3, 1e-5], [1e-3, 1e-3, 1e-5]))
    # the floored matrix is rebuilt from its eigenvectors: its rounding scales with the
    # largest eigenvalue (condition up to 1e13 here), not with the floor
    assert w.min() >= 1.0 - 1e-6 - 64 * np.finfo(float).eps * w.max()
    if np.linalg.eigvalsh(scaled).min() > 1.0 + 1e-6:
        np.testing.assert_allclose(out, cov, rtol=1e-9, atol=0)


@pytest.mark.parametrize("steps", [300])
def test_the_bench_reports_flat_windows_and_the_same_trajectory(steps, capsys, monkeypatch):
    monkeypatch.setattr("sys.argv", ["tracker_speed.py", "--stream", "keyframes", "--steps", str(steps),
                                     "--lag", str(LAG), "--trackers", "graph_lag,graph_lag_before,ekf"])
    BENCH["main"]()
    import json

    res = json.loads(capsys.readouterr().out)
    for name in ("graph_lag", "graph_lag_before", "ekf"):
        assert res[name]["rejected_stale"] == 0
        assert {"cpu_ms_around_100", f"cpu_ms_around_{steps}"} <= set(res[name]["windows"])
    assert max(res["same_trajectory"]["graph_lag_vs_graph_lag_before_max_abs"]) < 1e-4
    assert "graph_lag_vs_graph_lag_before_cpu_median" in res["speedup"]


def test_the_clocked_graph_is_the_same_tracker_and_splits_its_cost():
    """GraphLagSplit only clocks GTSAM's calls: the same estimates as the plain graph, and a
    back-end share that is positive and below the step's total."""
    stream = _stream(120)
    plain, _ = _run(FactorGraphTracker(lag=LAG, keep_history=False), stream)
    split_tr = BENCH["GraphLagSplit"](lag=LAG, keep_history=False)
    split, _ = _run(split_tr, stream)
    np.testing.assert_array_equal(plain, split)
    assert split_tr.backend_ns[0] > 0
    res = BENCH["run"]({"graph_lag_split": BENCH["GraphLagSplit"](lag=LAG, keep_history=False)}, stream,
                       {"graph_lag_split": len(stream)})
    share = res["graph_lag_split"]["backend"]
    assert 0 < share["gtsam_cpu_ms_all"]["median"] < res["graph_lag_split"]["cpu_ms"]["median"]
    assert share["python_cpu_ms_all"]["median"] > 0
