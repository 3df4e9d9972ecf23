"""The fault matrix (eval.experiments.robustness): new corruptions, the drifted source, shared
source cache, setups, summary, metrics.json / report / figure through run_evaluation, the CLI
option, and (slow) the real estimators and trackers on a tiny simulated set."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval.corruptions import corrupt_sequence, parse
from eval.errors import EvalError
from eval.experiments import robustness as rb
from eval.experiments import robustness_stats as rs
from eval.experiments.base import chain_measurements
from eval.experiments.runner import EvalConfig, check_metrics_schema, run_evaluation
from eval.experiments.tracking import Track
from eval.sequence import Sequence
from eval.store import Dataset
from fusion import se2
from fusion.frames import pose_changes
from fusion.types import Measurement


def _sequence(name: str, rng: np.random.Generator, t: int = 30) -> Sequence:
    steps = rng.normal(0, 1, (t - 1, 3)) * np.array([0.3, 0.3, 0.01])
    g0 = np.array([400.0, 10.0, 0.3])
    grippers = se2.compose(g0[None], se2.inverse(se2.cumulative_compose(steps)))
    p_true = se2.compose(g0, np.array([5.0, -2.0, 0.1]))
    return Sequence(name=name, stamps=np.arange(t) / 15.0,
                    camera=rng.integers(90, 170, (t, 8, 12), dtype=np.uint8),
                    tactile=rng.integers(90, 170, (t, 16, 12), dtype=np.uint8),
                    gripper_poses=grippers, ground_truth=pose_changes(grippers),
                    pregrasp_pose=p_true, pregrasp_cov=np.diag([1e-2, 1e-2, 1e-6]),
                    meta={"object": "o", "known": False, "motion": "combined", "source": "synthetic",
                          "generator": {"pregrasp_true": p_true.tolist()}})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Dataset:
    rng = np.random.default_rng(3)
    ds = Dataset.create(tmp_path_factory.mktemp("rob"))
    for i in range(2):
        ds.add(_sequence(f"u{i}", rng))
    ds.set_splits({"eval_unknown": ["u0", "u1"], "eval": ["u0", "u1"]})
    return ds


def truth_source(name: str, reads: str, scale: float):
    """Per-step true change plus noise; 20x the noise when its modality is corrupted."""
    def source(seq: Sequence) -> list[Measurement]:
        rng = np.random.default_rng(len(seq.name))
        bad = any(l.startswith(reads) for l in seq.meta.get("corruption", ()))
        s = scale * (20 if bad else 1)
        gt, out = seq.ground_truth, []
        for t in range(1, seq.length):
            mean = se2.between(gt[t - 1], gt[t]) + rng.normal(0, s, 3) * [1, 1, 0.01]
            out.append(Measurement(mean, np.diag([scale**2, scale**2, (0.01 * scale) ** 2]),
                                   t - 1, t, seq.stamps[t - 1], seq.stamps[t], name))
        return out
    return source


def chain(*, prior, measurements, stamps) -> Track:
    """Stand-in tracker: inverse-covariance average per step, chained onto the prior."""
    n = len(stamps)
    by_end: dict[int, list[Measurement]] = {}
    for m in measurements:
        by_end.setdefault(m.i1, []).append(m)
    fused = []
    for t, ms in sorted(by_end.items()):
        w = [np.linalg.inv(m.covariance) for m in ms]
        cov = np.linalg.inv(sum(w))
        mean = cov @ sum(wi @ m.mean for wi, m in zip(w, ms))
        fused.append(Measurement(mean, cov, t - 1, t, 0.0, 1.0, "fused"))
    dp, _, _ = chain_measurements(n, fused)
    cov = np.repeat(np.asarray(prior.covariance)[None], n, axis=0)
    for m in fused:
        cov[m.i1:] += m.covariance
    return Track(se2.compose(dp, prior.pose[None]), cov)


SOURCES = {"dgml": truth_source("dgml", "", 0.2), "optical_flow": truth_source("optical_flow", "camera", 0.1),
           "tactile_slip": truth_source("tactile_slip", "tactile", 0.05)}
TRACKERS = {"dead_reckoning": chain, "graph": chain, "ekf": chain}


def test_new_corruptions_start_mid_grasp_and_keep_shape(sequence):
    for spec in ("camera:blackout(at=0.5)", "tactile:contact_lost(at=0.5)"):
        out = corrupt_sequence(sequence, parse(spec), seed=0)
        mod = spec.split(":")[0]
        a, b = getattr(sequence, mod), getattr(out, mod)
        half = len(a) // 2
        assert b.shape == a.shape and b.dtype == np.uint8
        assert np.array_equal(a[:half], b[:half]) and not np.array_equal(a[half:], b[half:])
        assert np.all(b[half:] == b[half])  # one constant frame from the onset on
    lost = corrupt_sequence(sequence, parse("tactile:contact_lost"), seed=0).tactile[-1]
    assert lost.astype(float).std() < 0.5 * sequence.tactile[-1].astype(float).std()
    with pytest.raises(EvalError, match="fraction"):
        corrupt_sequence(sequence, parse("camera:blackout(at=2)"), seed=0)


def test_drifted_source_adds_drift_and_keeps_covariance(dataset):
    seq = dataset.load("u0")
    clean = SOURCES["tactile_slip"](seq)
    bad = rb.drifted(SOURCES["tactile_slip"], (0.1, 0.0, 0.01))(seq)
    for c, b in zip(clean, bad):
        np.testing.assert_allclose(b.mean, se2.compose(c.mean, np.array([0.1, 0.0, 0.01]) * (c.i1 - c.i0)))
        np.testing.assert_array_equal(b.covariance, c.covariance)


def test_shared_cache_runs_a_source_once_per_visible_corruption(dataset):
    calls = []
    src = lambda seq: calls.append(seq.meta.get("corruption")) or []  # noqa: E731
    shared = rb.shared_cache({"optical_flow": src}, {"optical_flow": frozenset({"camera"})})
    seq = dataset.load("u0")
    for spec in ("", "tactile:uniform_noise", "camera:uniform_noise", ""):
        shared["optical_flow"](corrupt_sequence(seq, parse(spec), seed=0))
    assert len(calls) == 2  # clean (also for the tactile corruption) and camera noise


def test_setups_and_summary():
    setups = rb.robustness_setups(SOURCES, TRACKERS)
    names = [s.name for s in setups]
    assert names == ["graph/dgml", "graph/optical_flow", "graph/tactile_slip",
                     "graph/optical_flow+tactile_slip", "graph/dgml+optical_flow+tactile_slip",
                     "ekf/dgml+optical_flow+tactile_slip"]
    rows = {"normal": {n: {"ate_trans_mm": v, "ate_rot_deg": 0.0, "anees": 3.0, "coverage95": 0.95}
                       for n, v in zip(names, (3.0, 2.0, 1.0, 1.5, 1.2, 1.1))}}
    s = rb.summarise(rows, setups)["normal"]
    assert s["best_single"] == "graph/tactile_slip" and s["best_single_ate_trans_mm"] == 1.0
    assert s["fused_ate_trans_mm"] == 1.2 and s["ratio"] == pytest.approx(1.2)
    assert s["classical_graph_ate_trans_mm"] == 1.5
    assert [x.name for x in rb.robustness_setups(["optical_flow"], ["graph"])] == \
        ["graph/optical_flow"]


def test_change_nees_takes_the_prior_out_and_is_chi2_3_for_an_honest_track():
    from eval.experiments.tracker_adapters import compose_prior
    from fusion.types import PoseEstimate

    rng = np.random.default_rng(5)
    T, p_dp = 4000, np.diag([0.04, 0.09, 1e-4])
    dp_true = se2.cumulative_compose(rng.normal(0, 0.2, (T - 1, 3)) * [1, 1, 0.01])
    assert dp_true.shape == (T, 3) and np.allclose(dp_true[0], 0.0)
    noise = rng.multivariate_normal(np.zeros(3), p_dp, T)
    noise[0] = 0.0
    dp_est = se2.compose(dp_true, se2.exp(noise))
    cov = np.repeat(p_dp[None], T, 0)
    cov[0] = np.diag([1e-6, 1e-6, 1e-10])
    q0_true = np.array([9.0, -3.0, 0.1])
    prior = PoseEstimate(q0_true + [3.0, -2.0, 0.05], np.diag([4.0, 4.0, 1e-3]), 0.0)  # 3.6 mm off
    poses, covs = compose_prior(dp_est, cov, prior)
    ref = se2.compose(dp_true, q0_true[None])
    d2 = rs.change_nees(Track(poses, covs), ref)
    assert d2.shape == (T - 1,) and 2.7 < d2.mean() < 3.3
    assert 0.93 < np.mean(d2 <= 7.815) < 0.97


def test_paired_bootstrap_interval_excludes_zero_only_for_a_real_difference():
    rng = np.random.default_rng(0)
    grasps = [f"g{i}" for i in range(40)]
    classical = {g: 3.0 + rng.normal(0, 0.5) for g in grasps}
    better = {g: v - 0.4 + rng.normal(0, 0.2) for g, v in classical.items()}   # fused 0.4 mm better
    same = {g: v + rng.normal(0, 0.2) for g, v in classical.items()}
    b = rs.paired_bootstrap(classical, better)
    assert b["ci95_mm"][0] > 0 and b["excludes_zero"] and b["grasps"] == 40
    assert b["mean_diff_mm"] == pytest.approx(np.mean([classical[g] - better[g] for g in grasps]))
    assert b == rs.paired_bootstrap(classical, better)                    # seeded
    n = rs.paired_bootstrap(classical, same)
    assert n["ci95_mm"][0] < 0 < n["ci95_mm"][1] and not n["excludes_zero"]
    assert rs.paired_bootstrap({"a": 1.0}, {"a": 2.0, "b": 1.0}) is None    # one common grasp


def test_summary_carries_the_bootstrap_and_the_report_row():
    setups = rb.robustness_setups(SOURCES, TRACKERS)
    names = [s.name for s in setups]
    rows = {"normal": {n: {"ate_trans_mm": 1.0, "ate_rot_deg": 1.0, "anees": 3.0, "coverage95": 0.95}
                       for n in names}}
    fused, classical = "graph/dgml+optical_flow+tactile_slip", "graph/optical_flow+tactile_slip"
    per = {"normal": {classical: {"a": 2.0, "b": 2.1, "c": 1.9}, fused: {"a": 1.0, "b": 1.2, "c": 1.1}}}
    s = rb.summarise(rows, setups, per)["normal"]
    assert s["paired_bootstrap"]["excludes_zero"] and s["paired_bootstrap"]["grasps"] == 3
    assert s["fused_ate_rot_deg"] == 1.0 and s["best_single_ate_rot_deg"] == 1.0
    head, body = rs.bootstrap_rows({"normal": s})
    assert body[0][0] == "normal" and body[0][-1] == "yes" and len(body[0]) == len(head)


def test_run_robustness_matrix(dataset):
    res = rb.run_robustness(dataset, ["u0", "u1"], SOURCES, TRACKERS,
                            inputs={"optical_flow": frozenset({"camera"}),
                                    "tactile_slip": frozenset({"tactile"})},
                            scenarios=("normal", "camera_noise", "tactile_dropout30"),
                            long_ds=dataset, long_names=["u0"], drift_per_step=(0.5, 0.0, 0.01))
    rob, summ = res["robustness"], res["robustness_summary"]
    assert set(rob) == {"normal", "camera_noise", "tactile_dropout30", "drift_tactile_slip", "long"}
    assert all(set(m) == set(rb.KEYS) for rows in rob.values() for m in rows.values())
    flow = "graph/optical_flow"
    assert rob["camera_noise"][flow]["ate_trans_mm"] > 3 * rob["normal"][flow]["ate_trans_mm"]
    assert "hold/prior" in rob["normal"]
    slip = "graph/tactile_slip"
    assert rob["drift_tactile_slip"][slip]["ate_trans_mm"] > 3 * rob["normal"][slip]["ate_trans_mm"]
    assert rob["drift_tactile_slip"][flow] == rob["normal"][flow]  # the others are untouched
    for v in summ.values():
        assert v["ratio"] == pytest.approx(v["fused_ate_trans_mm"] / v["best_single_ate_trans_mm"])
    mc = summ["normal"]["measurement_consistency"]
    assert set(mc) == set(SOURCES) and all(0.0 < v["nees"] < 100 and v["n"] > 0 for v in mc.values())
    assert summ["long"]["paired_bootstrap"] is None          # one grasp: no interval
    early = summ["long"]["first_steps"]
    assert early["steps"] == rs.LONG_EARLY_STEPS and flow in early["ate"]
    assert early["ate"][flow]["ate_trans_mm"] >= 0.0
    assert summ["normal"]["paired_bootstrap"]["grasps"] == 2


def test_run_evaluation_with_robustness_writes_metrics_report_figure(dataset, tmp_path):
    cfg = EvalConfig(data=dataset.root, out=tmp_path / "o", robustness=("normal", "camera_noise"))
    m = run_evaluation(cfg, predictors={}, sources=SOURCES, trackers=TRACKERS, echo=lambda s: None)
    on_disk = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert check_metrics_schema(on_disk) == []
    assert set(on_disk["robustness"]) == {"normal", "camera_noise", "drift_tactile_slip"}
    assert set(on_disk["robustness_summary"]["normal"]) >= {"fused_ate_trans_mm",
                                                             "best_single_ate_trans_mm", "ratio"}
    report = (tmp_path / "o" / "report.md").read_text()
    assert "Fault matrix" in report and "figures/robustness.png" in report
    assert (tmp_path / "o" / "figures" / "robustness.png").stat().st_size > 1000
    assert m["robustness_summary"] == on_disk["robustness_summary"]
    bad = dict(on_disk, robustness={"normal": {"x": {"ate_trans_mm": 1.0}}})
    assert any("robustness/normal/x" in p for p in check_metrics_schema(bad))


def test_cli_rejects_unknown_scenario(tmp_path):
    from eval.cli import main

    rc = main(["eval", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--robustness",
               "--robustness-scenarios", "normal,snow"])
    assert rc != 0 and not (tmp_path / "o").exists()


@pytest.mark.slow
def test_fault_matrix_with_real_estimators_on_tiny_sim(small_dataset):
    """Real classical sources and trackers, small simulated preset, 2 unknown grasps."""
    from eval.experiments import components

    ds = Dataset.open(small_dataset)
    names = ds.split("eval_unknown")[:2]
    sources, _ = components.classical_sources(("optical_flow", "tactile_slip"))
    trackers, _ = components.trackers()
    if not sources or "graph" not in trackers:
        pytest.skip("classical estimators or the factor graph not available")
    res = rb.run_robustness(ds, names, sources, trackers, inputs=components.SOURCE_INPUTS,
                            scenarios=("normal", "camera_noise"))
    rob = res["robustness"]
    assert set(rob) == {"normal", "camera_noise", "drift_tactile_slip"}
    slip = "graph/tactile_slip"
    assert rob["drift_tactile_slip"][slip]["ate_trans_mm"] > rob["normal"][slip]["ate_trans_mm"]
    assert all(np.isfinite(m["ate_trans_mm"]) for rows in rob.values() for m in rows.values())


def test_report_verdict_follows_the_issues_rule():
    from eval.report import robustness_summary_rows

    def row(f, b, c):
        return {"fused_ate_trans_mm": f, "best_single_ate_trans_mm": b, "ratio": f / b,
                "best_single": "s", "classical_graph_ate_trans_mm": c}

    _, rows = robustness_summary_rows({"tie": row(3.4143, 8.0, 3.4139), "worse": row(9.0, 8.0, 10.0),
                                       "above_classical": row(4.0, 8.0, 3.0)})
    assert [r[-1] for r in rows] == ["yes", "NO", "NO"]


def test_an_unknown_scenario_is_a_usage_error_naming_the_choices(tmp_path, capsys):
    from eval.experiments import robustness

    with pytest.raises(SystemExit) as exc:
        robustness.main(["--data", str(tmp_path), "--out", str(tmp_path / "out"),
                         "--scenarios", "normal,drift_tactile_slip"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "drift_tactile_slip" in err and "camera_noise" in err
    assert not (tmp_path / "out").exists()
