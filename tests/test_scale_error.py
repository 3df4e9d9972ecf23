"""A source's scale error (one factor shared by every hop of a grasp): the variance a tracker adds
per measurement sums to ``sigma^2 |D|^2`` along a straight slide and never less on any path; its
tangent direction is the measured translation's; both trackers make a chain with a shared scale
error honest; sources reading the same image keep it whole when fused; the fit recovers the
scale spread of synthetic grasps; the term round-trips through the calibration file."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators import calibration as cal
from estimators import chain_calibration as chain
from fusion import se2
from fusion.consistency import SCALE_SIGMA, SCALE_VAR, scale_covariance, scale_variance
from fusion.types import Measurement

SD = np.array([0.003, 0.003, 1e-4])   # per-step claimed std (mm, mm, rad)


def _chain_increments(sigma: float, steps: np.ndarray) -> tuple[float, np.ndarray]:
    """Sum of the per-hop scale variances along 1-step hops ``steps`` (n, 3), and the end pose."""
    pose, total = np.zeros(3), 0.0
    for z in steps:
        total += scale_variance(sigma, pose, z)
        pose = se2.compose(pose, z)
    return total, pose


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 40), length=st.floats(0.01, 5.0), heading=st.floats(-3.0, 3.0),
       sigma=st.floats(1e-4, 0.05))
def test_straight_slide_claims_the_shared_scale_variance_exactly(n, length, heading, sigma):
    z = np.array([length * np.cos(heading), length * np.sin(heading), 0.0])
    total, end = _chain_increments(sigma, np.tile(z, (n, 1)))
    assert total == pytest.approx(sigma**2 * float(end[:2] @ end[:2]), rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 30))
def test_any_path_claims_at_least_the_shared_scale_variance(seed, n):
    rng = np.random.default_rng(seed)
    steps = np.column_stack([rng.normal(0, 1.0, (n, 2)), rng.normal(0, 0.2, n)])
    total, end = _chain_increments(0.01, steps)
    assert total >= 0.01**2 * float(end[:2] @ end[:2]) * (1 - 1e-9)


def test_scale_covariance_lies_along_the_measured_translation_in_the_tangent():
    z = np.array([3.0, -1.0, 0.4])
    d = 1e-6
    scaled = np.array([z[0] * (1 + d), z[1] * (1 + d), z[2]])
    xi = se2.log(se2.between(z, scaled)) / d        # the tangent of a pure scale error
    cov = scale_covariance(z, var=float(z[:2] @ z[:2]))
    assert np.allclose(cov, np.outer(xi, xi), atol=1e-5)
    assert np.all(scale_covariance(np.array([0.0, 0.0, 0.3]), 1.0) == 0.0)


def _slide(rng, scale: float, steps: int = 80):
    """A straight 1-step slide of ~0.3 mm per step, read ``(1 + delta)`` long with one
    ``delta ~ N(0, scale)`` for the grasp, each step with honest white noise ``SD``."""
    delta = rng.normal(0.0, scale)
    true = np.array([0.5, 0.1, 0.002])
    truth = np.zeros((steps + 1, 3))
    ms = []
    for i in range(steps):
        truth[i + 1] = se2.compose(truth[i], true)
        mean = np.array([true[0] * (1 + delta), true[1] * (1 + delta), true[2]]) + rng.normal(0, SD)
        ms.append(Measurement(mean=mean, covariance=np.diag(SD**2), i0=i, i1=i + 1, t0=i,
                              t1=i + 1, source="tactile_slip", extras={SCALE_SIGMA: scale}))
    return truth, ms


@pytest.mark.parametrize("tracker", ["graph", "ekf"])
def test_both_trackers_make_a_shared_scale_error_honest(tracker):
    from eval.experiments.robustness_stats import change_nees
    from eval.experiments.tracker_adapters import available_trackers
    from fusion.types import PoseEstimate

    run = available_trackers()[0][tracker]
    prior = PoseEstimate(np.zeros(3), np.diag([1e-6, 1e-6, 1e-10]), 0.0)
    rng = np.random.default_rng(3)
    with_term, without = [], []
    for _ in range(24):
        truth, ms = _slide(rng, 0.004)
        stamps = np.arange(len(truth), dtype=float)
        with_term.append(change_nees(run(prior=prior, measurements=ms, stamps=stamps), truth)[-1])
        bare = [Measurement(mean=m.mean, covariance=m.covariance, i0=m.i0, i1=m.i1, t0=m.t0,
                            t1=m.t1, source=m.source) for m in ms]
        without.append(change_nees(run(prior=prior, measurements=bare, stamps=stamps), truth)[-1])
    assert np.mean(without) > 20.0              # white noise alone: many times over-confident
    assert 1.5 <= np.mean(with_term) <= 6.0, np.mean(with_term)


def test_the_tracker_records_the_scale_share_it_added():
    from fusion.trackers.base import exact_start
    from fusion.trackers.graph import FactorGraphTracker

    tr = FactorGraphTracker()
    tr.start(prior=exact_start(0.0), index=0)
    tr.advance(index=1, stamp=1.0)
    m = Measurement(mean=np.array([2.0, 0.0, 0.0]), covariance=np.diag(SD**2), i0=0, i1=1,
                    t0=0, t1=1, source="tactile_slip", extras={SCALE_SIGMA: 0.01})
    out = tr._chained(m)
    assert out.extras[SCALE_VAR] == pytest.approx(0.01**2 * 4.0)
    assert out.covariance[0, 0] == pytest.approx(SD[0] ** 2 + 4e-4)
    assert out.covariance[1, 1] == pytest.approx(SD[1] ** 2)
    assert tr._chained(Measurement(mean=m.mean, covariance=m.covariance, i0=0, i1=1, t0=0,
                                   t1=1, source="x")).covariance[0, 0] == pytest.approx(SD[0] ** 2)


def test_sources_reading_the_same_image_keep_the_scale_share_whole():
    from fusion.trackers.robust_step import shared_input_scaled

    mean = np.array([2.0, 0.0, 0.0])
    own, var = np.diag([1e-4, 1e-4, 1e-8]), 4e-4

    def m(source):
        return Measurement(mean=mean, covariance=own + scale_covariance(mean, var), i0=0, i1=1,
                           t0=0, t1=1, source=source, extras={"shared_rho": 0.0, SCALE_VAR: var})

    out = shared_input_scaled([m("tactile_slip"), m("tactile_icp")])
    fused = np.linalg.inv(sum(np.linalg.inv(o.covariance) for o in out))
    # own parts independent (rho 0): halved; the scale share, one factor for both: whole
    assert fused[0, 0] == pytest.approx(own[0, 0] / 2 + var, rel=1e-9)
    assert fused[1, 1] == pytest.approx(own[1, 1] / 2, rel=1e-9)


def test_fit_scale_recovers_the_spread_of_the_grasps_scale_errors():
    rng = np.random.default_rng(0)
    shares = [chain.scale_share(*reversed(_slide(rng, 0.003, steps=40))) for _ in range(200)]
    # 1-step hops of 0.51 mm are below SCALE_MIN_MM: nothing to fit on
    assert all(s is None for s in shares)
    grasps = [_keyframe_grasp(rng, 0.003) for _ in range(200)]
    shares = [chain.scale_share(g["meas"]["tactile_slip"], g["truth"]) for g in grasps]
    assert chain.fit_scale(shares) == pytest.approx(0.003, rel=0.15)
    assert chain.fit_scale(shares[:4]) == 0.0   # too few grasps to tell a scale from noise


def _keyframe_grasp(rng, scale: float) -> dict:
    """One slide seen by a keyframe source (anchor 0, every step from 8 on), as fit_terms takes it."""
    truth, ms = _slide(rng, scale, steps=40)
    keyframe = [Measurement(mean=_chain_mean(ms[:k]), covariance=np.diag(SD**2), i0=0, i1=k,
                            t0=0, t1=k, source="tactile_slip") for k in range(8, 41)]
    return {"truth": truth, "meas": {"tactile_slip": keyframe}}


def test_the_scale_only_pass_keeps_the_terms_and_fit_terms_fits_the_named_sources():
    from eval.pipelines.calibrate_chain import fit_scales, fit_terms

    rng = np.random.default_rng(1)
    grasps = [_keyframe_grasp(rng, 0.004) for _ in range(40)]
    term = chain.ChainTerm(a=(2.0, 3.0, 4.0), b=(0.1, 0.2, 0.3), rho=0.5)
    models = {"tactile_slip": cal.CovarianceModel(estimator="tactile_slip", chain=term)}
    out, record = fit_scales(grasps, models)
    kept = out["tactile_slip"].chain
    assert (kept.a, kept.b, kept.rho) == (term.a, term.b, term.rho)
    assert kept.scale == record["tactile_slip"]["scale"] == pytest.approx(0.004, rel=0.3)
    assert record["tactile_slip"]["scale_grasps"] == 40
    assert fit_scales(grasps, models, sources=["optical_flow"])[0]["tactile_slip"].chain == term
    full, _ = fit_terms(grasps, models, target=0.95)
    assert full["tactile_slip"].chain.scale == pytest.approx(kept.scale)
    assert fit_terms(grasps, models, target=0.95, scale_sources=[])[0]["tactile_slip"].chain.scale == 0.0


def _chain_mean(ms):
    pose = np.zeros(3)
    for m in ms:
        pose = se2.compose(pose, m.mean)
    return pose


def test_chain_rows_carry_the_scale_variance_the_tracker_adds():
    truth = np.zeros((4, 3))
    truth[1:, 0] = [1.0, 2.0, 3.0]
    ms = [Measurement(mean=np.array([1.0, 0, 0]), covariance=np.eye(3) * 1e-4, i0=i, i1=i + 1,
                      t0=i, t1=i + 1, source="s") for i in range(3)]
    rows = chain.chain_rows(ms, truth, scale=0.01)
    assert rows.sc[:, 0] == pytest.approx([1e-4, 4e-4, 9e-4])     # sigma^2 |D|^2
    assert np.all(rows.sc[:, 1:] == 0.0)
    assert np.all(chain.chain_rows(ms, truth).sc == 0.0)


def test_scale_round_trips_through_the_calibration_file_and_old_files_mean_none():
    term = chain.ChainTerm(a=(1.5, 1.0, 2.0), b=(0.1, 0.0, 0.3), rho=0.6, scale=0.002)
    model = cal.CovarianceModel(estimator="tactile_slip", chain=term)
    back = cal.models_from_json(cal.models_to_json({"tactile_slip": model}), where="test")
    assert back["tactile_slip"].chain == term
    assert term.extras()[SCALE_SIGMA] == 0.002
    old = chain.ChainTerm.from_dict({"a": [1, 1, 1], "b": [0, 0, 0], "rho": 0.0})
    assert old.scale == 0.0 and SCALE_SIGMA not in old.extras() and "scale" not in old.to_dict()
    with pytest.raises(Exception, match="scale"):
        chain.ChainTerm(scale=-0.1)


def test_shipped_sim_calibration_carries_the_fitted_scale_errors():
    models = cal.load_models("sim")
    for k in ("tactile_slip", "tactile_icp", "optical_flow"):
        assert 0.0 < models[k].chain.scale < 0.1, k
    # tactile slip and ICP read the same gel image through one mm-per-pixel scale: same size
    assert models["tactile_slip"].chain.scale == pytest.approx(models["tactile_icp"].chain.scale, rel=0.5)
    # real rigs: no pose ground truth to fit chain or scale terms on
    assert all(m.chain is None for m in cal.load_models("gelsight").values())


def test_an_unknown_scale_source_is_refused_before_anything_is_read(tmp_path):
    from eval.pipelines.calibrate_chain import main

    out = tmp_path / "out.json"
    with pytest.raises(SystemExit, match=r"--scale-sources: unknown source\(s\) \['optical_flo'\]"):
        main([str(tmp_path / "nowhere"), "--calibration", str(tmp_path / "none.json"),
              "--scale-sources", "optical_flo,tactile_slip", "--scale-only", "--out", str(out)])
    assert not out.exists()
