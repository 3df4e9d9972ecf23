"""Chained (grasp-span) calibration: a biased estimator with correlated errors is honest over
its chain after the fit, its single measurements stay as they were; shared-input correlation;
withholding a confidently wrong measurement by a quality signal; the file round trip; a bias
that fades over long chains (its persistence fitted); one odd grasp does not set a term; a file
written before the persistence loads as a lasting bias."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators import calibration as cal
from estimators import chain_calibration as chain
from fusion import se2
from fusion.consistency import chain_factor, informative
from fusion.types import Measurement

SD = np.array([0.02, 0.02, 0.002])   # per-step claimed std (mm, mm, rad), honest per step


def _grasp(rng, steps: int = 60, rho: float = 0.7, bias: float = 0.5):
    """True motion (T, 3) and 1-step measurements whose errors are AR(1) (``rho``) plus a
    per-grasp bias of ``bias`` sigma per step, each claiming the honest per-step ``SD``: every
    single measurement is right on average (NEES ~3 over many grasps), the chain is not."""
    step = rng.normal(0, [0.3, 0.3, 0.01], (steps, 3))
    truth = np.vstack([np.zeros(3), np.cumsum(step, axis=0)])   # small angles: additive
    b = rng.normal(0, bias, 3) * SD
    white = np.sqrt(1 - rho**2) * np.sqrt(np.maximum(SD**2 - b**2, 1e-12))
    e, ms = np.zeros(3), []
    for i in range(steps):
        e = rho * e + rng.normal(0, 1, 3) * white
        mean = step[i] + b + e
        ms.append(Measurement(mean=mean, covariance=np.diag(SD**2), i0=i, i1=i + 1, t0=i,
                              t1=i + 1, source="tactile_slip"))
    return truth, ms


def _motion(truth):
    from fusion import se2

    # the synthetic "truth" is additive; re-express it as SE(2) poses consistent with the means
    out = np.zeros_like(truth)
    for i in range(1, len(truth)):
        out[i] = se2.compose(out[i - 1], truth[i] - truth[i - 1])
    return out


def _chained_nees(grasps, term=None):
    """Mean NEES of the graph tracker's motion since contact, and of the single measurements."""
    from eval.experiments.tracker_adapters import available_trackers
    from eval.experiments.robustness_stats import change_nees
    from fusion.types import PoseEstimate

    graph = available_trackers()[0]["graph"]
    prior = PoseEstimate(np.zeros(3), np.diag([1e-6, 1e-6, 1e-10]), 0.0)
    chained = []
    for truth, ms in grasps:
        ms = [chain.with_chain(m, term) for m in ms]
        track = graph(prior=prior, measurements=ms, stamps=np.arange(len(truth), dtype=float))
        chained.append(change_nees(track, truth))
    return float(np.mean(np.concatenate(chained)))


def _grasps(seed, n):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        step_truth, ms = _grasp(rng)
        out.append((_motion(step_truth), ms))
    return out


@pytest.mark.slow
def test_biased_correlated_estimator_is_honest_over_its_chain_after_the_fit():
    fit = _grasps(0, 24)
    rows = chain.stack(chain.chain_rows(ms, truth, grasp=k) for k, (truth, ms) in enumerate(fit))
    term = chain.fit_chain(rows, target=0.95)
    test = _grasps(1, 10)
    before, after = _chained_nees(test), _chained_nees(test, term)
    assert before > 10.0                       # chained: over-confident many times
    assert 1.5 <= after <= 6.0, (term, after)  # ~3 once calibrated
    # the single measurements are left as they were (the term lives in the tracker)
    from fusion import se2

    e = np.array([m.mean - se2.between(t[m.i0], t[m.i1]) for t, ms in test for m in ms])
    assert 2.0 < float(np.mean(np.sum((e / SD) ** 2, axis=1))) < 4.0


def test_chain_rows_add_up_a_chain_and_restart_after_a_gap():
    truth = np.zeros((6, 3))
    ms = [Measurement(mean=np.array([0.1, 0, 0]), covariance=np.eye(3) * 0.01, i0=i0, i1=i1,
                      t0=i0, t1=i1, source="s") for i0, i1 in ((0, 1), (0, 2), (2, 3), (4, 5))]
    rows = chain.chain_rows(ms, truth)
    # keyframe 0 -> 1, 0 -> 2 (one hop), then 2 -> 3 closes the 0 -> 2 segment, then a gap
    assert np.allclose(rows.e[:, 0], [0.1, 0.1, 0.2, 0.1])
    assert np.allclose(rows.s0[:, 0], [0.01, 0.01, 0.02, 0.01])
    assert np.allclose(rows.s1[:, 0], [0.0, 0.0, 0.01, 0.0])   # hop index 1 for 2 -> 3


@settings(max_examples=30, deadline=None)
@given(a=st.floats(1.0, 20.0), b=st.floats(0.0, 2.0), n=st.integers(1, 200))
def test_hop_factors_give_the_white_plus_bias_growth(a, b, n):
    extras = chain.ChainTerm(a=(a,) * 3, b=(b,) * 3).extras()
    total = sum(chain_factor(extras, j)[0] for j in range(n))
    assert total == pytest.approx(n * (a + b * (n - 1)), rel=1e-9)


def _hop_variances(term: chain.ChainTerm, hops: int):
    """A graph tracker fed ``hops`` consecutive 0.01-variance measurements of one source carrying
    ``term``: the tracker and the (3,) variances it committed, one per hop."""
    from fusion.trackers.base import exact_start
    from fusion.trackers.graph import FactorGraphTracker

    tr = FactorGraphTracker()
    tr.start(prior=exact_start(0.0), index=0)
    seen = []
    tr._commit = lambda m, originals, nis: seen.append(np.diag(m.covariance).copy())  # noqa: E731
    for i in range(1, hops + 1):
        tr.advance(index=i, stamp=float(i))
        m = Measurement(mean=np.zeros(3), covariance=np.eye(3) * 0.01, i0=i - 1, i1=i,
                        t0=i - 1, t1=i, source="tactile_slip")
        tr.add(measurement=chain.with_chain(m, term))
        tr._resolve()
    return tr, np.array(seen)


def test_tracker_scales_each_hop_and_leaves_lost_measurements():
    term = chain.ChainTerm(a=(2.0, 2.0, 2.0), b=(0.5, 0.5, 0.5))
    tr, seen = _hop_variances(term, 3)
    assert seen[:, 0] == pytest.approx([0.02, 0.03, 0.04])   # (2 + 2 * 0.5 * j) * 0.01, j = 0, 1, 2
    lost = Measurement(mean=np.zeros(3), covariance=np.diag([1e6, 1e6, 9.0]), i0=0, i1=1, t0=0,
                       t1=1, source="x", extras=term.extras())
    assert tr._chained(lost) is lost and not informative(lost)


def test_sources_reading_the_same_image_share_their_information():
    from fusion.trackers.robust_step import shared_input_scaled

    def m(source, rho):
        return Measurement(mean=np.zeros(3), covariance=np.eye(3), i0=0, i1=1, t0=0, t1=1,
                           source=source, extras={"shared_rho": rho})

    out = shared_input_scaled([m("tactile_slip", 0.6), m("tactile_icp", 0.6), m("optical_flow", 0.6)])
    assert [o.covariance[0, 0] for o in out] == pytest.approx([1.6, 1.6, 1.0])
    # two fully correlated copies then claim what one of them does
    full = shared_input_scaled([m("tactile_slip", 1.0), m("tactile_icp", 1.0)])
    info = sum(np.linalg.inv(o.covariance) for o in full)
    assert np.allclose(np.linalg.inv(info), np.eye(3))


def test_withholding_flags_and_drops_the_confidently_wrong_measurements():
    rng = np.random.default_rng(0)
    relief = rng.uniform(0.01, 0.1, 400)
    nees = np.where(relief < 0.02, rng.uniform(200, 3000, 400), rng.chisquare(3, 400))
    t = cal.fit_withhold(relief, nees)
    assert t is not None and 0.018 < t < 0.022
    assert cal.fit_withhold(relief, rng.chisquare(3, 400)) is None
    model = cal.CovarianceModel(estimator="tactile_icp", withhold_below={"relief_mm": t})
    floor = cal.Floor(std=(0.001, 0.001, 1e-5))
    base = Measurement(mean=np.ones(3) * 0.1, covariance=np.eye(3) * 1e-6, i0=0, i1=1, t0=0,
                       t1=1, source="tactile_icp", extras={"relief_mm": 0.012})
    out = cal.calibrate(base, model, floor, healthy=True)
    assert not informative(out) and cal.WITHHELD_FLAG in out.health
    import dataclasses

    ok = cal.calibrate(dataclasses.replace(base, extras={"relief_mm": 0.05}), model, floor,
                       healthy=True)
    assert informative(ok) and not ok.health


def test_chain_and_withholding_round_trip_through_the_calibration_file():
    term = chain.ChainTerm(a=(1.5, 1.0, 2.0), b=(0.1, 0.0, 0.3), rho=0.6)
    model = cal.CovarianceModel(estimator="tactile_icp", signals=("residual_ratio",),
                                coef=((0.1, 0.2), (0.3, 0.4), (0.5, 0.6)),
                                withhold_below={"relief_mm": 0.015}, chain=term)
    back = cal.models_from_json(cal.models_to_json({"tactile_icp": model}), where="test")
    assert back["tactile_icp"] == model
    m = Measurement(mean=np.zeros(3), covariance=np.eye(3) * 1e-4, i0=0, i1=1, t0=0, t1=1,
                    source="tactile_icp", extras={"residual_ratio": 0.2, "relief_mm": 0.05})
    extras = cal.calibrate(m, back["tactile_icp"], cal.Floor(std=(0, 0, 0)), healthy=True).extras
    assert {k: extras[k] for k in chain.EXTRA_KEYS if k in extras} == term.extras()
    with pytest.raises(Exception, match="ChainTerm"):
        chain.ChainTerm(a=(0.5, 1, 1))


def test_shipped_sim_calibration_carries_chain_terms_and_icp_withholding():
    models = cal.load_models("sim")
    assert dict(models["tactile_icp"].withhold_below).get("relief_mm", 0) > 0.01
    for k in ("optical_flow", "tactile_slip", "tactile_icp"):
        assert models[k].chain is not None
    assert models["tactile_slip"].chain.rho == models["tactile_icp"].chain.rho > 0


def test_fit_terms_withholds_fits_chains_and_the_shared_rho():
    import dataclasses

    from eval.pipelines.calibrate_chain import fit_terms

    rng = np.random.default_rng(3)
    grasps = []
    for truth, ms in _grasps(4, 8):
        slip = [dataclasses.replace(m, extras={"relief_mm": 0.05}) for m in ms]
        # ICP: the same errors plus its own, and a few flat-imprint steps far off
        icp = []
        for m in ms:
            flat = rng.random() < 0.1
            mean = m.mean + (rng.normal(0, 50, 3) * SD if flat else rng.normal(0, 0.3, 3) * SD)
            icp.append(dataclasses.replace(m, mean=mean, source="tactile_icp",
                                           extras={"relief_mm": 0.012 if flat else 0.05}))
        grasps.append({"truth": truth, "meas": {"tactile_slip": slip, "tactile_icp": icp}})
    models = {k: cal.CovarianceModel(estimator=k) for k in ("tactile_slip", "tactile_icp")}
    out, record = fit_terms(grasps, models, target=0.95)
    assert 0.012 < dict(out["tactile_icp"].withhold_below)["relief_mm"] < 0.05
    assert out["tactile_slip"].chain.rho == out["tactile_icp"].chain.rho > 0.5
    assert max(out["tactile_slip"].chain.a + out["tactile_slip"].chain.b) > 1.0  # correlated: inflated
    assert record["tactile_icp"]["chain_rows"] > 0


def test_learned_chain_comes_from_the_sequences_shipped_calibration():
    sim = cal.learned_chain({"source": "sim", "sensor": {"tactile": {}, "camera": {}}})
    assert sim is not None and max(sim.b) > 0
    assert cal.learned_chain({"sensor": {"tactile": {}}}) is None   # real: gelsight.json, none
    assert cal.learned_chain({}) is None


# ----------------------------------------------------------------- persistence, robust fit (issue 15)
def _fading_bias_chain(rng, steps: int, persist: float, sd: float = 0.02, share: float = 0.3):
    """True motion (T, 3) and 1-step measurements with honest per-step sd ``sd``: white error
    plus a bias (``share`` of the variance) redrawn at Poisson times of mean gap ``persist``
    steps (correlation ``exp(-k / persist)``): constant within a short chain, not over a long one."""
    step = rng.normal(0, [0.3, 0.3, 0.01], (steps, 3))
    truth = np.vstack([np.zeros(3), np.cumsum(step, axis=0)])
    bias_sd, white_sd = sd * np.sqrt(share), sd * np.sqrt(1 - share)
    bias, ms = rng.normal(0, bias_sd, 3), []
    for i in range(steps):
        if rng.random() < 1.0 / persist:
            bias = rng.normal(0, bias_sd, 3)
        mean = step[i] + bias + rng.normal(0, white_sd, 3)
        ms.append(Measurement(mean=mean, covariance=np.eye(3) * sd**2, i0=i, i1=i + 1, t0=i,
                              t1=i + 1, source="tactile_slip"))
    return _motion(truth), ms


def _rows(chains):
    return chain.stack(chain.chain_rows(ms, t, grasp=k) for k, (t, ms) in enumerate(chains))


def _chained_z2(rows, a, b, length, axis=0):
    """Per-row 1-D chained NEES ``e^2 / claimed`` of one axis."""
    return rows.e[:, axis] ** 2 / rows.claimed(np.full(3, a), np.full(3, b), length)[:, axis]


@pytest.mark.slow
def test_a_fading_bias_is_fitted_with_its_persistence_and_long_chains_stay_honest():
    rng = np.random.default_rng(5)
    fit = [_fading_bias_chain(rng, 100, 150.0) for _ in range(16)]
    fit += [_fading_bias_chain(rng, 1500, 150.0) for _ in range(4)]
    a, b, length = chain.fit_axis(_rows(fit), 0, target=0.95, trim=0.0)
    assert np.isfinite(length) and 20 < length < 2000, (a, b, length)
    test = _rows([_fading_bias_chain(rng, 1500, 150.0) for _ in range(6)])
    late = test.hop >= 500
    z2 = _chained_z2(test, a, b, length)[late]
    assert 0.4 < float(np.mean(z2)) < 2.5, (a, b, length)             # nominal: 1
    assert 0.85 < float(np.mean(z2 <= chain.CHI2_1_95)) <= 1.0
    # the same level and bias held for the whole grasp (the model before) claims far too much
    assert float(np.mean(_chained_z2(test, a, b, np.inf)[late])) < 0.5 * float(np.mean(z2))


def test_fit_without_long_chains_keeps_a_lasting_bias():
    # chains of 60 hops cannot tell a bias fading over 1000 hops from a lasting one: the fit
    # may only pick a persistence inside the hop range it has seen
    rng = np.random.default_rng(6)
    rows = _rows([_fading_bias_chain(rng, 60, 1e6) for _ in range(12)])
    a, b, length = chain.fit_axis(rows, 0, target=0.95, trim=0.0)
    assert length == np.inf or length < 60


def test_one_outlier_grasp_does_not_set_the_term():
    rng = np.random.default_rng(7)
    honest = [_fading_bias_chain(rng, 40, 1e6, share=0.0) for _ in range(30)]
    truth, ms = _fading_bias_chain(rng, 40, 1e6, share=0.0)
    # one grasp unlike the rest: its errors are 8x what it claims (cf. 8-9-inlier optical flow)
    odd = [dataclasses.replace(m, mean=se2.compose(se2.between(truth[m.i0], truth[m.i1]),
                                                   8.0 * se2.log(se2.between(se2.between(
                                                       truth[m.i0], truth[m.i1]), m.mean))))
           for m in ms]
    rows = _rows(honest + [(truth, odd)])
    # at the shipped 99 % target one grasp in 31 (3 %) is more than the 1 % a fit may miss
    a_trim, _, _ = chain.fit_axis(rows, 0)
    a_all, _, _ = chain.fit_axis(rows, 0, trim=0.0)
    assert a_trim < 3.0 < 10.0 < a_all, (a_trim, a_all)
    assert chain.fit_axis(_rows(honest), 0)[0] == pytest.approx(a_trim, rel=0.5)


def test_a_file_written_before_the_persistence_loads_as_a_lasting_bias():
    old = ('{"models": {"tactile_slip": {"estimator": "tactile_slip", "chain": '
           '{"a": [1.2, 2.0, 2.4], "b": [0.37, 0.06, 2.4], "rho": 0.68}}}}')
    term = cal.models_from_json(old, where="old.json")["tactile_slip"].chain
    assert term.length == (np.inf,) * 3 and term.rho == 0.68
    assert not set(chain.CHAIN_L) & set(term.extras())               # extras as before
    assert chain_factor(term.extras(), 10)[0] == pytest.approx(1.2 + 2 * 0.37 * 10)
    assert "length" not in term.to_dict()                            # and writes as before
    new = chain.ChainTerm(a=(1.2, 1, 1), b=(0.4, 0, 0), length=(50.0, np.inf, 8.0))
    assert chain.ChainTerm.from_dict(new.to_dict()) == new
    assert new.to_dict()["length"] == [50.0, None, 8.0]


@settings(max_examples=30, deadline=None)
@given(a=st.floats(1.0, 20.0), b=st.floats(0.0, 2.0), length=st.floats(1.0, 1e4),
       n=st.integers(1, 400))
def test_a_fading_bias_grows_like_a_lasting_one_then_linearly(a, b, length, n):
    extras = chain.ChainTerm(a=(a,) * 3, b=(b,) * 3, length=(length,) * 3).extras()
    f = np.array([chain_factor(extras, j)[0] for j in range(n)])
    lasting = chain.ChainTerm(a=(a,) * 3, b=(b,) * 3).extras()
    assert np.all(f <= np.array([chain_factor(lasting, j)[0] for j in range(n)]) + 1e-9)
    assert np.all(np.diff(f) >= -1e-12) and f[-1] <= max(a + 2 * b * length, 1.0) + 1e-9
    if n < 0.01 * length:                                            # well within L: as before
        assert f[-1] == pytest.approx(max(a + 2 * b * (n - 1), 1.0), rel=0.02)


def test_tracker_applies_the_persistence_of_a_fading_bias():
    term = chain.ChainTerm(a=(2.0,) * 3, b=(0.5,) * 3, length=(1.0, np.inf, 1.0))
    _, seen = _hop_variances(term, 4)
    j = np.arange(4)
    assert np.allclose(seen[:, 0], 0.01 * (2 + 2 * 0.5 * (1 - np.exp(-j))))
    assert np.allclose(seen[:, 1], 0.01 * (2 + 2 * 0.5 * j))     # y: lasting bias


class _Store:
    """The few Dataset methods :func:`known_long` reads."""

    def __init__(self, objects: dict[str, str], splits: dict[str, list[str]] | None = None):
        self.objects, self.splits, self.names = objects, splits or {}, list(objects)

    def meta(self, name):
        return {"object": self.objects[name]}

    def split(self, name):
        return self.splits[name]


def test_long_fit_grasps_must_show_known_objects():
    from eval.pipelines.calibrate_chain import known_long

    ds = _Store({"a_0": "can_a", "b_0": "box_b", "u_0": "cup_b"},
                {"train": ["a_0"], "eval_known": ["b_0"], "eval_unknown": ["u_0"]})
    assert known_long(ds, ["train", "eval_known"], _Store({"l0": "can_a", "l1": "box_b"})) == ["l0", "l1"]
    with pytest.raises(SystemExit, match="cup_b"):
        known_long(ds, ["train", "eval_known"], _Store({"l0": "can_a", "l1": "cup_b"}))


def test_the_writer_keeps_keys_it_does_not_know_of_existing_entries():
    import json

    from eval.pipelines.calibrate_chain import kept_unknown_keys

    text = cal.models_to_json({"dgml": cal.CovarianceModel(estimator="dgml", chain=chain.ChainTerm())})
    out = json.loads(kept_unknown_keys(text, {"dgml": {"checkpoint_sha256": "ab12", "chain": None}}))
    assert out["models"]["dgml"]["checkpoint_sha256"] == "ab12"
    assert out["models"]["dgml"]["chain"] is not None                  # the new fit wins


def test_tracker_restarts_a_sources_chain_after_a_gap_as_the_fit_does():
    from fusion.trackers.base import exact_start
    from fusion.trackers.graph import FactorGraphTracker

    tr = FactorGraphTracker()
    tr.start(prior=exact_start(0.0), index=0)
    term = chain.ChainTerm(a=(1.0,) * 3, b=(1.0,) * 3)
    seen = []
    tr._commit = lambda m, originals, nis: seen.append(m.covariance[0, 0])  # noqa: E731
    spans = ((0, 1), (1, 2), (3, 4), (4, 5))               # steps 2 -> 3 missing: a gap
    for i0, i1 in spans:
        tr.advance(index=i1, stamp=float(i1))
        m = Measurement(mean=np.zeros(3), covariance=np.eye(3), i0=i0, i1=i1, t0=i0, t1=i1,
                        source="tactile_slip")
        tr.add(measurement=chain.with_chain(m, term))
        tr._resolve()
    rows = chain.chain_rows([chain.with_chain(Measurement(mean=np.zeros(3), covariance=np.eye(3),
                             i0=a, i1=b, t0=a, t1=b, source="s"), term) for a, b in spans],
                            np.zeros((6, 3)))
    assert seen == pytest.approx([1.0, 3.0, 1.0, 3.0])      # 1 + 2 j, j = 0, 1 | 0, 1
    assert list(rows.hop) == [0, 1, 0, 1]


def test_only_refits_the_named_source_and_keeps_every_other_model_and_record(tmp_path):
    """calibrate_chain --only optical_flow: flow's term is refitted (recorded under ``refits``),
    every other model entry and the classical record of the other sources are as they were; a
    tactile source without its image mate, or an unknown name, is one line."""
    import json

    from conftest import simulate_combined
    from eval.pipelines.calibrate_chain import main
    from eval.store import Dataset

    data = simulate_combined(tmp_path / "d", ["tape_a", "box_a"], 30)
    ds = Dataset.open(data)
    ds.set_splits({"train": list(ds.names)})
    shipped = Path(__file__).resolve().parents[1] / "estimators" / "calibration" / "sim.json"
    out = tmp_path / "cal.json"
    args = [str(data), "--calibration", str(shipped), "--fit-splits", "train", "--sequences", "2", "--out", str(out)]
    assert main([*args, "--only", "optical_flow"]) == 0
    before, after = json.loads(shipped.read_text()), json.loads(out.read_text())
    assert set(after["models"]) == set(before["models"])
    for name in set(before["models"]) - {"optical_flow"}:
        assert after["models"][name] == before["models"][name]
        if name in before["chain_fit"]["estimators"]:
            assert after["chain_fit"]["estimators"][name] == before["chain_fit"]["estimators"][name]
    refit = after["chain_fit"]["refits"]["optical_flow"]
    assert refit["sequences"] == 2 and set(refit["estimators"]) == {"optical_flow"}
    assert after["chain_fit"]["estimators"]["optical_flow"] == refit["estimators"]["optical_flow"]
    refused = tmp_path / "refused.json"
    bad_args = [a if a != str(out) else str(refused) for a in args]
    for bad, says in (("tactile_slip", "refit them together"), ("optical_flo", "unknown source")):
        with pytest.raises(SystemExit, match=says):
            main([*bad_args, "--only", bad])
        assert not refused.exists()   # refused before anything is written
