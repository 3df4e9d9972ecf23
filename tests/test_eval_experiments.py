"""The evaluation harness on seeded synthetic stand-ins: paper tables, noise sweep, gate per
object, tracking comparison, metrics.json schema, report, and the ``eval`` CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eval.experiments import paper
from eval.experiments.base import (Prediction, chain_measurements, eval_groups,
                                   predictor_from_estimator, run_conditions)
from eval.experiments.runner import EvalConfig, check_metrics_schema, run_evaluation
from eval.experiments.tracking import Setup, Track, reference_poses, run_tracking
from eval.metrics import paper_accuracy
from eval.sequence import Sequence
from eval.store import Dataset
from fusion import se2
from fusion.frames import pose_changes
from fusion.types import Measurement

OBJECTS = {"tape": (True, 40.0), "box": (True, 5.0), "cup": (False, 30.0), "can": (False, 8.0)}
SURFACE = {"tape": "flat", "box": "ridges", "cup": "flat", "can": "rings"}  # labels for the finding


def make_sequence(name: str, obj: str, rng: np.random.Generator, t: int = 40) -> Sequence:
    """A grasp whose gripper slides against a fixed object; tactile texture set by the object."""
    known, texture = OBJECTS[obj]
    steps = rng.normal(0, 1, (t - 1, 3)) * np.array([0.3, 0.3, 0.01])
    g0 = np.array([400.0, 10.0, 0.3])
    grippers = se2.compose(g0[None], se2.inverse(se2.cumulative_compose(steps)))
    p_true = se2.compose(g0, np.array([5.0, -2.0, 0.1]))
    cam = rng.integers(90, 170, (t, 8, 12), dtype=np.uint8)
    tac = np.clip(128 + rng.normal(0, texture, (t, 16, 12)), 0, 255).astype(np.uint8)
    return Sequence(name=name, stamps=np.arange(t) / 15.0, camera=cam, tactile=tac,
                    gripper_poses=grippers, ground_truth=pose_changes(grippers),
                    pregrasp_pose=p_true + np.array([1.0, -1.0, 0.02]), pregrasp_cov=np.diag([4.0, 4.0, 1e-3]),
                    meta={"object": obj, "known": known, "motion": "combined", "source": "synthetic",
                          "generator": {"pregrasp_true": p_true.tolist(), "surface": SURFACE[obj]}})


def make_dataset(root: Path, per_object: int = 2, t: int = 40) -> Dataset:
    rng = np.random.default_rng(7)
    ds = Dataset.create(root)
    names = {"known": [], "unknown": []}
    for obj, (known, _) in OBJECTS.items():
        for i in range(per_object):
            seq = make_sequence(f"{obj}_{i}", obj, rng, t)
            ds.add(seq)
            names["known" if known else "unknown"].append(seq.name)
    ds.set_splits({"eval_known": names["known"], "eval_unknown": names["unknown"],
                   "eval": names["known"] + names["unknown"]})
    return ds


class StandIn:
    """A predictor stand-in: truth plus noise that grows when a modality it uses is noisy; its gate
    alpha is the tactile frames' high-frequency energy share (noisy tactile -> trust the camera)."""

    def __init__(self, variant: str, scale: float):
        self.variant, self.scale = variant, scale

    def __call__(self, *, sequence: Sequence) -> Prediction:
        rng = np.random.default_rng(len(sequence.name))
        rough = lambda x: float(np.abs(np.diff(x.astype(float), axis=-1)).mean())  # noqa: E731
        cam_bad, tac_bad = rough(sequence.camera) > 75, rough(sequence.tactile) > 75
        bad = {"image": cam_bad, "tactile": tac_bad, "nogate": cam_bad or tac_bad,
               "dgml": cam_bad and tac_bad}[self.variant]
        noise = rng.normal(0, self.scale * (10 if bad else 1), (sequence.length, 3)) * [1, 1, 0.01]
        tex = np.array([rough(f) for f in sequence.tactile])
        alpha = np.clip(tex / 90.0, 0.01, 0.99)
        return Prediction(sequence.ground_truth + noise, alpha, 1 - alpha)


PREDICTORS = {"image": StandIn("image", 2.0), "tactile": StandIn("tactile", 0.6),
              "nogate": StandIn("nogate", 0.7), "dgml": StandIn("dgml", 0.7)}


def truth_source(scale: float):
    def source(seq: Sequence) -> list[Measurement]:
        rng = np.random.default_rng(1)
        gt, out = seq.ground_truth, []
        for t in range(1, seq.length):
            mean = se2.between(gt[t - 1], gt[t]) + rng.normal(0, scale, 3) * [1, 1, 0.01]
            out.append(Measurement(mean, np.diag([scale**2, scale**2, (0.01 * scale) ** 2]), t - 1, t,
                                   seq.stamps[t - 1], seq.stamps[t], "truth"))
        return out
    return source


def dead_reckoning(*, prior, measurements, stamps) -> Track:
    """Stand-in tracker: chain changes, apply them on the left of the in-hand prior."""
    n = len(stamps)
    dp, _, _ = chain_measurements(n, measurements)
    cov = np.repeat(np.asarray(prior.covariance)[None], n, axis=0)
    by_end = {m.i1: m for m in measurements}
    for t in range(1, n):
        cov[t] = cov[t - 1] + (by_end[t].covariance if t in by_end else 0)
    return Track(se2.compose(dp, prior.pose[None]), cov)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Dataset:
    return make_dataset(tmp_path_factory.mktemp("synthetic"))


def test_groups_and_run_conditions(dataset):
    groups = eval_groups(dataset)
    assert len(groups["known"]) == 4 and len(groups["unknown"]) == 4
    res = run_conditions(dataset, groups["known"] + groups["unknown"], PREDICTORS,
                         paper.paper_conditions(), seed=0)
    assert set(res) == {(v, c) for v in PREDICTORS for c in ("normal", "no_image", "no_tactile")}
    t1 = paper.table1(res)
    assert set(t1) == set(paper.VARIANTS)
    # recomputed by hand from the per-step results: acc pooled over all steps
    rows = [r for r in res[("dgml", "normal")] if r.known]
    expect = paper_accuracy((r.prediction.changes, r.truth) for r in rows)
    assert t1["dgml"]["normal"]["known"]["trans_mm"] == pytest.approx(expect.trans_mm)
    # the stand-in's gateless model is hurt by either noise, the gated one is not
    assert t1["nogate"]["no_image"]["known"]["trans_mm"] > 3 * t1["dgml"]["no_image"]["known"]["trans_mm"]
    t2 = paper.table2(res)
    assert t2["no_tactile"]["known"]["alpha"] > 0.85  # noisy tactile -> alpha up
    assert t2["normal"]["known"]["alpha"] + t2["normal"]["known"]["beta"] == pytest.approx(1.0)
    per, values = paper.gate_per_object(res)
    assert per["box"]["alpha_mean"] < per["tape"]["alpha_mean"]
    assert list(per)[:2] == ["box", "tape"]  # known objects first
    assert values["cup"].size == 2 * 40
    assert per["box"]["surface"] == "ridges"
    (claim,) = paper.surface_finding(per)
    assert claim[1] is True
    per["box"]["alpha_mean"] = 0.9
    assert paper.surface_finding(per)[0][1] is False


def test_noise_sweep_alpha_rises_and_findings(dataset):
    names = dataset.names
    res = run_conditions(dataset, names, {"dgml": PREDICTORS["dgml"]}, paper.noise_conditions(), seed=0)
    sweep, values = paper.noise_sweep(res)
    assert list(sweep) == ["0", "400", "450", "500"]
    means = [sweep[k]["alpha_mean"] for k in sweep]
    assert np.all(np.diff(means) > 0)
    claims = paper.findings({}, {}, sweep)
    assert claims == [("mean alpha rises with the tactile noise variance", True, claims[0][2])]


def test_reference_poses_match_the_simulators_in_hand_pose(dataset):
    seq = dataset.load(dataset.names[0])
    p_true = np.array(seq.meta["generator"]["pregrasp_true"])
    direct = se2.compose(se2.inverse(seq.gripper_poses), p_true[None])  # q_t = inv(G_t) . P
    np.testing.assert_allclose(reference_poses(seq), direct, atol=1e-9)


def test_tracking_comparison(dataset):
    sources = {"good": truth_source(0.05), "bad": truth_source(1.0)}
    setups = [Setup("dr", ("good",)), Setup("dr", ("bad",)), Setup("missing", ("good",))]
    metrics, kept = run_tracking(dataset, {"normal": (dataset.names, ())}, sources,
                                 {"dr": dead_reckoning}, setups, keep=lambda s, n: True)
    assert set(metrics) == {"dr/good", "dr/bad"}  # setups whose tracker is absent are skipped
    good, bad = metrics["dr/good"]["normal"], metrics["dr/bad"]["normal"]
    assert good["steps"] == 8 * 40
    assert good["rpe_trans_mm"] < bad["rpe_trans_mm"]
    # the prior is off by (1, -1) mm: no alignment, so the ATE cannot fall below that
    assert good["ate_trans_mm"] > 1.0
    assert 0 <= good["coverage95"] <= 1 and good["anees"] > 0
    assert len(kept) == 2 * 8


class StepEstimator:
    """A stand-in streaming estimator: keyframe every 3 steps, reports the true change."""

    name, inputs = "stub", frozenset({"camera"})

    def __init__(self, gt):
        self.gt = gt

    def reset(self, *, first_frame):
        self.key = first_frame.index

    def update(self, *, frame):
        m = Measurement(se2.between(self.gt[self.key], self.gt[frame.index]), np.eye(3), self.key,
                        frame.index, 0.0, 1.0, "stub", {"alpha": 0.3, "beta": 0.7})
        if frame.index % 3 == 0:
            self.key = frame.index
        return m


def test_predictor_from_estimator_chains_keyframe_measurements(dataset):
    seq = dataset.load(dataset.names[0])
    pred = predictor_from_estimator(lambda s: StepEstimator(s.ground_truth))(sequence=seq)
    np.testing.assert_allclose(pred.changes, seq.ground_truth, atol=1e-9)
    assert pred.alpha[1] == 0.3 and np.isnan(pred.alpha[0])
    poses, _, _ = chain_measurements(5, [])  # no measurement: zero-motion fallback
    assert not poses.any()


def test_run_evaluation_writes_schema_report_and_figures(dataset, tmp_path):
    cfg = EvalConfig(data=dataset.root, out=tmp_path / "out", long_data=dataset.root, max_long=2)
    printed = []
    metrics = run_evaluation(cfg, predictors=PREDICTORS, sources={"good": truth_source(0.05)},
                             trackers={"dr": dead_reckoning}, notes=["synthetic stand-ins"],
                             echo=printed.append)
    out = tmp_path / "out"
    on_disk = json.loads((out / "metrics.json").read_text())
    assert check_metrics_schema(on_disk) == []
    assert on_disk["table1"] == json.loads(json.dumps(metrics["table1"]))
    assert set(on_disk["tracking"]["dr/good"]) == {"normal", "no_image", "no_tactile", "long"}
    hold = on_disk["tracking"]["hold/prior"]["normal"]  # the null tracker rides along
    assert hold["ate_trans_mm"] > on_disk["tracking"]["dr/good"]["normal"]["ate_trans_mm"]
    assert on_disk["tracking"]["dr/good"]["long"]["steps"] == 2 * 40
    assert json.loads((out / "config.json").read_text())["max_long"] == 2
    details = json.loads((out / "details.json").read_text())
    assert details["notes"] == ["synthetic stand-ins"] and "box" in details["gate_per_object"]
    report = (out / "report.md").read_text()
    assert "0.689" in report and "0.261" in report  # the paper's numbers beside ours
    for fig in ("table1", "noise_sweep", "gate_per_object", "long_error"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 1000
        assert f"figures/{fig}.png" in report
    assert "Table I" in printed[0] and "dr/good" in printed[0]
    assert "Error growth over long grasps" in report
    assert details["long_growth"]["dr/good"]["last10_trans_mm"] > 0


def test_long_grasp_finding():
    from eval.experiments.runner import tracking_findings

    row = lambda ate: {"long": {"ate_trans_mm": ate}}  # noqa: E731
    tracking = {"dead_reckoning/dgml": row(30.0), "graph/dgml+optical_flow": row(4.0),
                "ekf/dgml": row(20.0)}
    (claim,) = tracking_findings(tracking, {})
    assert claim[1] is True and "graph/dgml+optical_flow 4" in claim[2]
    tracking["hold/prior"] = row(0.5)  # the null tracker is never "the best tracker"
    assert tracking_findings(tracking, {})[0][1] is True
    tracking["graph/dgml+optical_flow"] = row(25.0)
    assert tracking_findings(tracking, {})[0][1] is False
    assert tracking_findings({"ekf/dgml": row(1.0)}, {}) == []


def test_schema_check_catches_a_wrong_shape():
    bad = {"table1": {"dgml": {"normal": {"known": {"trans": 1.0}}}}, "table2": {},
           "noise_sweep": {"0": {"alpha": 0.1}}, "tracking": {}, "meta": {}}
    probs = check_metrics_schema(bad)
    assert any("table1/dgml/normal/known" in p for p in probs)
    assert any("noise_sweep/0" in p for p in probs) and any(p.startswith("meta") for p in probs)


def test_predictor_is_not_rerun_for_corruptions_it_cannot_see(dataset):
    calls = []

    class CameraOnly:
        inputs = frozenset({"camera"})

        def __call__(self, *, sequence):
            calls.append(tuple(sequence.meta.get("corruption", ())))
            return Prediction(np.asarray(sequence.ground_truth))

    res = run_conditions(dataset, dataset.names[:2], {"image": CameraOnly()}, paper.paper_conditions())
    assert sorted(calls) == sorted([(), ("camera:uniform_noise",)] * 2)
    assert res[("image", "no_tactile")][0].prediction is res[("image", "normal")][0].prediction


def test_tracking_reuses_a_source_across_conditions_it_cannot_see(dataset):
    from eval.corruptions import CONDITIONS

    calls = []
    inner = truth_source(0.1)

    def camera_source(seq):
        calls.append(seq.name)
        return inner(seq)

    names = dataset.names[:2]
    scen = {c: (names, CONDITIONS[c]) for c in ("normal", "no_image", "no_tactile")}
    metrics, _ = run_tracking(dataset, scen, {"cam": camera_source}, {"dr": dead_reckoning},
                              [Setup("dr", ("cam",))], inputs={"cam": frozenset({"camera"})})
    assert len(calls) == 2 * len(names)  # normal == no_tactile for a camera-only source
    assert metrics["dr/cam"]["normal"] == metrics["dr/cam"]["no_tactile"]


def test_corruptions_apply_after_the_predictors_own_input_conversion(dataset):
    import dataclasses

    seen = []

    class HalfSize:
        inputs = frozenset({"tactile"})

        def prepare(self, seq):  # 2x2 area average, as a half-size preset's resize
            t = seq.tactile.astype(float)
            t = (t[:, ::2, ::2] + t[:, 1::2, ::2] + t[:, ::2, 1::2] + t[:, 1::2, 1::2]) / 4
            return dataclasses.replace(seq, tactile=np.full_like(t, 128).astype(np.uint8))

        def __call__(self, *, sequence):
            seen.append(sequence.tactile.astype(float).var())
            return Prediction(np.asarray(sequence.ground_truth))

    run_conditions(dataset, dataset.names[:1], {"dgml": HalfSize()}, paper.noise_conditions([0, 400]))
    assert seen[0] == 0.0 and seen[1] == pytest.approx(400, rel=0.05)  # not 400 / 4


def test_run_evaluation_without_checkpoints_still_reports_tracking(dataset, tmp_path):
    cfg = EvalConfig(data=dataset.root, out=tmp_path / "o", max_sequences=1)
    m = run_evaluation(cfg, predictors={}, sources={"good": truth_source(0.05)},
                       trackers={"dr": dead_reckoning}, echo=lambda s: None)
    assert m["table1"] == {} and m["noise_sweep"] == {} and check_metrics_schema(m) == []
    assert m["tracking"]["dr/good"]["normal"]["steps"] == 2 * 40  # one sequence per group
    assert "Table I" not in (tmp_path / "o" / "report.md").read_text()


def test_run_evaluation_tracks_the_sources_the_factory_would_build(dataset, tmp_path, monkeypatch):
    """The tracking tables track the learned source with its chained-error term attached by
    the factory's rule (``with_learned_chain``), as ``track``, ``demo`` and the API do."""
    from eval.experiments import runner

    seen = {}

    def chained(sources, *, checkpoint=None, calibration=None):
        seen.update(checkpoint=checkpoint, names=set(sources))
        return {**sources, "chained": sources["good"]}

    monkeypatch.setattr(runner, "with_learned_chain", chained)
    cfg = EvalConfig(data=dataset.root, out=tmp_path / "o", max_sequences=1)
    m = run_evaluation(cfg, predictors={}, sources={"good": truth_source(0.05)},
                       trackers={"dr": dead_reckoning}, echo=lambda s: None)
    assert seen == {"checkpoint": None, "names": {"good"}}
    assert m["tracking"]["dr/chained"]["normal"] == m["tracking"]["dr/good"]["normal"]


def test_findings_follow_the_issues_thresholds():
    acc = lambda t: {"unknown": {"trans_mm": t, "rot_deg": 1.0}}  # noqa: E731
    t1 = {"image": {"normal": acc(3.0)}, "tactile": {"normal": acc(1.0)}, "dgml": {"normal": acc(1.1),
          "no_image": acc(1.3)}, "nogate": {"no_image": acc(1.5)}}
    t2 = {"no_image": {"unknown": {"alpha": 0.1, "beta": 0.9}},
          "no_tactile": {"unknown": {"alpha": 0.8, "beta": 0.2}}}
    got = {claim: ok for claim, ok, _ in paper.findings(t1, t2, {})}
    assert got == {"tactile-including models beat image only (unknown, trans)": True,
                   "image noise: DGML error well below (< 0.8x) the gateless model's (unknown)": False,
                   "image noise: mean alpha < 0.15 (unknown)": True,
                   "tactile noise: mean alpha > 0.85 (unknown)": False}
