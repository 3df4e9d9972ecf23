"""``inhand slip`` (eval/slip.py): per-grasp slip scores on tiny synthetic grasps, exit codes,
nothing written on failure, and the pure helpers (AUC, labels, chaining)."""

from __future__ import annotations

import json
import tempfile

import cv2
import numpy as np
import pytest

from eval.cli import main
from eval.importers.mapping import load_mapping
from eval.importers.rosbag_streams import sensor_meta
from eval.sequence import Sequence
from eval.commands.slip import SHIPPED, default_checkpoint
from eval.slip import CLASSICAL, SlipError, auc, own_motion, read_labels
from eval.store import Dataset
from fusion import se2
from fusion.frames import pose_changes
from fusion.types import Measurement

LENGTH = 12
# the default tracker of `inhand slip`: the classical estimators and the shipped DGML (when
# this build has torch and the shipped file; else classical only, with a warning)
DEFAULT_SET = set(CLASSICAL) | ({"dgml"} if default_checkpoint(SHIPPED) is not None else set())


def _texture(rng, shape) -> np.ndarray:
    big = cv2.GaussianBlur(rng.normal(size=(shape[0] + 40, shape[1] + 40)), (0, 0), 2.0)
    return ((big - big.min()) / np.ptp(big) * 255).astype(np.uint8)


def _grasp(name: str, *, shift_px: float, seed: int) -> Sequence:
    """Textured camera and tactile frames; the scene moves ``shift_px`` pixels per step (a
    slipping object) or stays (stable), sensor noise on top."""
    rng = np.random.default_rng(seed)
    cam_tex, tac_tex = _texture(rng, (80, 120)), _texture(rng, (160, 120))

    def frames(tex, h, w):
        out = []
        for t in range(LENGTH):
            dx = int(round(shift_px * t))
            img = tex[20:20 + h, 20 + dx:20 + dx + w].astype(float) + rng.normal(0, 2, (h, w))
            out.append(np.clip(img, 0, 255).astype(np.uint8))
        return np.stack(out)

    g = np.tile([300.0, -40.0, 0.2], (LENGTH, 1))
    return Sequence(name, np.arange(LENGTH) / 15.0, camera=frames(cam_tex, 80, 120),
                    tactile=frames(tac_tex, 160, 120), gripper_poses=g, ground_truth=pose_changes(g),
                    pregrasp_pose=g[0] + [3.0, -2.0, 0.05], pregrasp_cov=np.diag([4.0, 4.0, 0.01]),
                    meta={"object": "box", "source": "test",
                          "sensor": sensor_meta(load_mapping(None), (80, 120), (160, 120))})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    ds = Dataset.create(tmp_path_factory.mktemp("slip") / "ds")
    for seq in (_grasp("held", shift_px=0.0, seed=0), _grasp("slides", shift_px=1.5, seed=1),
                _grasp("held_too", shift_px=0.0, seed=2)):
        ds.add(seq)
    labels = ds.root.parent / "labels.csv"
    labels.write_text("name,slip\nheld,0\nslides,1\nheld_too,0\n")
    return ds, labels


def test_cli_writes_json_and_csv_with_scores_and_auc(dataset, tmp_path, capsys):
    ds, labels = dataset
    out = tmp_path / "out"
    assert main(["slip", str(ds.root), "--out", str(out), "--labels", str(labels)]) == 0, capsys.readouterr().err
    assert "3 grasp(s) scored" in capsys.readouterr().out
    report = json.loads((out / "slip.json").read_text())
    assert set(report["grasps"]) == {"held", "slides", "held_too"}
    for g in report["grasps"].values():
        assert 0.0 <= g["final_probability"] <= g["max_probability"] <= g["score"] <= 1.0
        assert g["steps"] == LENGTH and 0.0 <= g["disagreement_share"] <= 1.0
        assert 0.0 <= g["max_nonrigid_evidence"] <= 1.0 and g["nonrigid_chi2"] >= 0.0 and g["nonrigid_dof"] >= 0.0
        assert set(g["estimators"]) == DEFAULT_SET
        for e in g["estimators"].values():
            assert 0.0 <= e["measured_share"] <= 1.0 and e["max_motion_mm"] >= 0.0
    assert report["grasps"]["slides"]["slip_label"] is True and report["grasps"]["held"]["slip_label"] is False
    assert set(report["auc"]) == {"score", "fused", "fused_motion"} | DEFAULT_SET
    assert all(v is None or 0.0 <= v <= 1.0 for v in report["auc"].values())
    # the sliding texture is seen: more fused in-hand motion than either held grasp
    moved = {n: g["max_motion_mm"] for n, g in report["grasps"].items()}
    assert moved["slides"] > 2 * max(moved["held"], moved["held_too"])
    rows = (out / "slip.csv").read_text().splitlines()
    assert rows[0].startswith("name,slip_label,score,max_probability") and len(rows) == 4
    assert rows[1].split(",")[0] in report["grasps"]
    assert {"max_nonrigid_evidence", "nonrigid_chi2", "nonrigid_dof"} <= set(rows[0].split(","))
    # a second run replaces the previous result whole; --checkpoint none: classical only
    assert main(["slip", str(ds.root), "--out", str(out), "--checkpoint", "none"]) == 0
    again = json.loads((out / "slip.json").read_text())
    assert again["auc"] == {} and again["config"]["checkpoint"] is None
    assert set(next(iter(again["grasps"].values()))["estimators"]) == set(CLASSICAL)


def _write_tree(root, ds) -> None:
    for name in ds.names:
        seq = ds.load(name)
        folder = root / "obj" / name
        folder.mkdir(parents=True)
        for t in range(seq.length):
            cv2.imwrite(str(folder / f"external_img_{t:05d}.png"), seq.camera[t])
            cv2.imwrite(str(folder / f"gelsight_img_{t:05d}.png"), seq.tactile[t])


def test_image_folder_tree_is_imported_into_a_removed_temporary(dataset, tmp_path, monkeypatch, capsys):
    ds, _ = dataset
    _write_tree(tmp_path / "tree", ds)
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    labels = tmp_path / "l.csv"
    labels.write_text("obj__held,0\nobj__slides,1\n")
    assert main(["slip", str(tmp_path / "tree"), "--out", str(tmp_path / "out"), "--labels", str(labels),
                 "--camera-prefix", "external_img", "--tactile-prefix", "gelsight_img",
                 "--checkpoint", "none"]) == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "out" / "slip.json").read_text())
    assert sorted(report["grasps"]) == ["obj__held", "obj__held_too", "obj__slides"]
    assert report["grasps"]["obj__held_too"]["slip_label"] is None  # unlabelled: no AUC vote
    assert list(scratch.iterdir()) == []  # the temporary dataset is gone


def test_errors_exit_1_or_2_and_write_nothing(dataset, tmp_path, capsys):
    ds, _ = dataset
    out = tmp_path / "out"
    bad = tmp_path / "bad.csv"
    bad.write_text("held,maybe\n")
    assert main(["slip", str(ds.root), "--out", str(out), "--labels", str(bad)]) == 1
    assert "bad.csv: line 1: expected 'name,slip'" in capsys.readouterr().err
    unknown = tmp_path / "unknown.csv"
    unknown.write_text("nope,1\n")
    assert main(["slip", str(ds.root), "--out", str(out), "--labels", str(unknown)]) == 1
    assert "not in the dataset: nope" in capsys.readouterr().err
    assert main(["slip", str(tmp_path / "missing"), "--out", str(out)]) == 1
    assert main(["slip", str(ds.root), "--out", str(out), "--tracker", "kalman"]) == 2
    assert main(["slip", str(ds.root)]) == 2  # --out missing: usage
    assert not out.exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "precious.txt").write_text("x")
    assert main(["slip", str(ds.root), "--out", str(other)]) == 1  # not a previous result
    assert sorted(p.name for p in other.iterdir()) == ["precious.txt"]


def test_auc_counts_ties_half_and_needs_both_classes():
    assert auc([0.9, 0.8, 0.1, 0.2], [True, True, False, False]) == 1.0
    assert auc([0.1, 0.2, 0.9], [True, True, False]) == 0.0
    assert auc([0.5, 0.5], [True, False]) == 0.5
    assert auc([0.3, 0.4], [True, True]) is None
    rng = np.random.default_rng(0)
    s, y = rng.normal(size=30), rng.random(30) < 0.5
    assert auc(s, y) == pytest.approx(1.0 - auc(-s, y))


def test_labels_file_forms(tmp_path):
    good = tmp_path / "l.csv"
    good.write_text("name,slip\na,1\n\nb , 0\n")
    assert read_labels(good) == {"a": True, "b": False}
    with pytest.raises(SlipError, match="cannot read"):
        read_labels(tmp_path / "absent.csv")


def test_own_motion_chains_keyframe_measurements():
    steps = [se2.exp(np.array([0.3, -0.1, 0.02]) * k) for k in range(5)]
    ms = [Measurement(mean=se2.between(steps[0], steps[t]), covariance=np.eye(3), i0=0, i1=t,
                      t0=0.0, t1=t / 15.0, source="x") for t in (1, 2)]
    ms += [Measurement(mean=se2.between(steps[2], steps[4]), covariance=np.eye(3), i0=2, i1=4,
                       t0=2 / 15.0, t1=4 / 15.0, source="x")]
    poses = own_motion(ms, 5)
    np.testing.assert_allclose(poses[4], steps[4], atol=1e-12)
    np.testing.assert_allclose(poses[3], poses[2])  # no measurement: the pose is held


def test_bag_input_is_imported_with_its_mapping(dataset, tmp_path, capsys):
    """A bag (ROS 2, mcap) is imported with its mapping into a temporary; this bag carries no
    calibration, so the importer's defaults (warned about) set the scale: compared bag to bag."""
    pytest.importorskip("rosbags")
    from eval.export_sensors import write_sequence_bag

    ds, _ = dataset
    moved = {}
    for name in ("held", "slides"):
        seq = ds.load(name)
        bag = write_sequence_bag(tmp_path / name, seq, ros=2, storage="mcap")
        mapping = tmp_path / "map.yaml"
        mapping.write_text("camera_topic: /camera/image_raw\ntactile_topic: /tactile/image_raw\n"
                           f"pose_topic: /gripper/pose\npregrasp_pose: {seq.pregrasp_pose.tolist()}\n"
                           "pregrasp_sigma: [2.0, 2.0, 0.1]\n")
        out = tmp_path / f"out_{name}"
        assert main(["slip", str(bag), "--mapping", str(mapping), "--out", str(out),
                     "--checkpoint", "none"]) == 0, \
            capsys.readouterr().err
        report = json.loads((out / "slip.json").read_text())
        assert list(report["grasps"]) == [f"{name}_g000"]
        moved[name] = report["grasps"][f"{name}_g000"]["max_motion_mm"]
    assert "no '/camera/camera_info' in the bag" in capsys.readouterr().err
    assert moved["slides"] > 2 * moved["held"]


def test_stick_slip_experiment_scores_the_three_tracks_against_the_truth(dataset, tmp_path):
    """``python -m eval.experiments.stick_slip``: the markers estimator is contact-bound, so each
    grasp has a stick and a slip track beside the estimate; files and keys as documented."""
    from eval.experiments import stick_slip

    ds, _ = dataset
    out = tmp_path / "ss"
    assert stick_slip.main(["--data", str(ds.root), "--checkpoint", "none", "--split", "all",
                            "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"config.json", "metrics.json", "stick_slip.md", "stick_slip.png"}
    res = json.loads((out / "metrics.json").read_text())
    assert set(res["grasps"]) == {"held", "slides", "held_too"}
    for track in stick_slip.TRACKS:
        m = res["pooled"][track]
        assert m["steps"] == 3 * LENGTH and m["ate_trans_mm"] >= 0.0 and 0.0 <= m["coverage95"] <= 1.0
    assert res["grasps"]["slides"]["true_motion_mm"] == 0.0   # the gripper holds still: no truth motion
    config = json.loads((out / "config.json").read_text())
    assert config["checkpoint"] == "none" and config["checkpoint_sha256"] is None


def test_stick_slip_tracks_without_hypotheses_are_the_estimate():
    from eval.experiments.stick_slip import grasp_row, tracks_of
    from fusion.api import TrackState
    from fusion.types import PoseEstimate

    truth = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.5, 0.1]])
    est = [PoseEstimate(pose=p, covariance=np.eye(3) * 0.01, stamp=float(k)) for k, p in enumerate(truth)]
    states = [TrackState(index=k, stamp=float(k), change=e, in_hand=e, world=e) for k, e in enumerate(est)]
    tracks = tracks_of(states)
    for k in ("stick", "slip"):
        np.testing.assert_array_equal(tracks[k][0], tracks["estimate"][0])
    row = grasp_row(states, truth)
    assert row["estimate"]["ate_trans_mm"] == 0.0 and row["true_motion_mm"] == pytest.approx(np.hypot(2.0, 0.5))


def test_stick_slip_bad_input_is_one_line_and_writes_nothing(dataset, tmp_path, capsys):
    import dataclasses

    from eval.experiments import stick_slip

    ds, _ = dataset
    out = tmp_path / "ss"
    assert stick_slip.main(["--data", str(ds.root), "--checkpoint", "none", "--split", "nope",
                            "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("stick_slip: ") and "no split 'nope'" in err and "\n" not in err
    assert not out.exists()
    blind = Dataset.create(tmp_path / "blind")
    blind.add(dataclasses.replace(_grasp("no_truth", shift_px=0.0, seed=3), ground_truth=None))
    assert stick_slip.main(["--data", str(blind.root), "--checkpoint", "none", "--split", "all",
                            "--out", str(out)]) == 1
    assert "'no_truth' has no ground truth" in capsys.readouterr().err
    assert not out.exists()
    assert stick_slip.main(["--data", str(tmp_path / "missing"), "--out", str(out)]) == 1
    assert capsys.readouterr().err.startswith("stick_slip: ") and not out.exists()
