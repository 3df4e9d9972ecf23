"""Cases a hostile-user sweep of the CLI still got wrong after the first hardening pass (one
test per fix): a YAML "file" with no end, split entries naming no sequence, a damaged resume
checkpoint, the bound messages' numbers."""

from __future__ import annotations

import json

import pytest

from eval.bounds import BoundError, load_yaml
from eval.cli import main
from eval.errors import DatasetError
from eval.store import Dataset
from tests.faults.util import dataset, edit_manifest, one_error, snapshot


def test_yaml_from_a_device_reads_no_further_than_the_bound(monkeypatch):
    """/dev/zero has size 0 to stat(): the cap must apply to what is read (2 GiB before)."""
    monkeypatch.setenv("INHAND_MAX_YAML_BYTES", "4096")
    with pytest.raises(BoundError, match="max_yaml_bytes = 4096"):
        load_yaml("/dev/zero", what="mapping file")


def test_directory_as_yaml_is_one_line(tmp_path):
    with pytest.raises(BoundError, match="is a directory"):
        load_yaml(tmp_path, what="mapping file")


def test_bound_message_gives_exact_integers():
    from common.bounds import exceeded

    msg = exceeded("max_yaml_bytes", 1048577.0, field="f")
    assert "1048577 bytes exceeds the bound max_yaml_bytes = 1048576" in msg


def test_split_naming_an_unknown_sequence_refused_on_open(tmp_path, capsys):
    ds = dataset(tmp_path / "ds")
    edit_manifest(ds.root, lambda m: m["splits"].update(eval=["a", "zzz"]))
    with pytest.raises(DatasetError, match=r"splits\.eval.*zzz"):
        Dataset.open(ds.root)
    before = snapshot(tmp_path)
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "out"),
                 "--estimators", "tactile_slip", "--bag-format", "none"]) == 1
    assert "zzz" in one_error(capsys.readouterr().err)
    assert snapshot(tmp_path) == before


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    pytest.importorskip("torch")
    from tests.test_dgml_train import synthetic_dataset

    root = tmp_path_factory.mktemp("resume_bad")
    data = synthetic_dataset(root / "data", ["q0", "q1", "q2"], seed=1, t=12,
                             splits={"train": slice(2), "eval": slice(2, None)})
    args = ["train", "--data", str(data), "--out", str(root / "run"), "--preset", "tiny",
            "--window", "5", "--epochs", "1", "--windows-per-epoch", "4", "--batch-size", "4",
            "--threads", "1", "--device", "cpu", "--no-progress"]
    assert main(args) == 0
    return root / "run", args


def _damaged(run, tmp_path, fn):
    import shutil

    import torch

    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    ckpt = torch.load(dst / "last.pt", weights_only=True)
    fn(ckpt)
    torch.save(ckpt, dst / "last.pt")
    return dst


@pytest.mark.parametrize("what,fn", [
    ("history", lambda c: c.update(history="garbage")),
    ("history", lambda c: c.update(history=[{"epoch": 1}])),
    ("rng", lambda c: c.update(rng={"torch": 1})),
    ("config.window", lambda c: c["config"].update(window=-3)),
    ("optimizer", lambda c: c.update(optimizer={"state": 3})),
    ("state_dict", lambda c: c["config"].update(preset="half")),  # weights of another preset
])
def test_damaged_resume_checkpoint_is_one_line(run, tmp_path, capsys, what, fn):
    src, args = run
    dst = _damaged(src, tmp_path, fn)
    before = snapshot(dst)
    argv = [*args[:args.index("--out") + 1], str(dst), *args[args.index("--out") + 2:]]
    assert main([*argv, "--epochs", "2", "--resume"]) == 1
    line = one_error(capsys.readouterr().err)
    assert "last.pt" in line and what in line, line
    assert snapshot(dst) == before  # nothing rewritten, not even config.json
    assert json.loads((dst / "metrics.json").read_text())["epochs_completed"] == 1


@pytest.mark.parametrize("option", ["--camera-mm-per-px", "--tactile-mm-per-px"])
@pytest.mark.parametrize("value", ["0", "-1", "inf", "nan"])
def test_folder_scale_must_be_positive(tmp_path, capsys, option, value):
    """A zero camera scale was a ZeroDivisionError traceback."""
    import cv2
    import numpy as np

    src = tmp_path / "src"
    src.mkdir()
    for i in range(3):
        cv2.imwrite(str(src / f"cam_{i:04d}.png"), np.full((24, 32), 40 * i, np.uint8))
    assert main(["import-folder", str(src), str(tmp_path / "out"), "--camera-prefix", "cam_",
                 option, value, "--no-health"]) == 1
    assert option[2:].replace("-", "_") in one_error(capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_sensor_section_that_is_not_a_mapping_is_refused(tmp_path, capsys):
    """``sensor: {camera: 5}`` in a bag mapping was imported and validated, then ``track``
    died with a TypeError traceback; now the import refuses it and writes nothing."""
    from eval.export_sensors import write_sequence_bag
    from tests.faults.util import tiny

    bag = write_sequence_bag(tmp_path / "rec.bag", tiny("g", length=12), ros=1)
    mapping = tmp_path / "m.yaml"
    mapping.write_text("camera_topic: /camera/image_raw\ntactile_topic: /tactile/image_raw\n"
                       "pose_topic: /gripper/pose\nsensor:\n  camera: 5\n")
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "o" / "ds"),
                 "--mapping", str(mapping)]) == 1
    assert "meta.sensor.camera" in one_error(capsys.readouterr().err)
    assert not (tmp_path / "o").exists() or not list((tmp_path / "o").iterdir())


@pytest.mark.parametrize("length", [10**12, 5, "12x"])
def test_manifest_length_must_match_the_file(tmp_path, capsys, length):
    """A manifest length of 1e12 made ``track`` exit 0 with a progress bar of 1e12 steps
    (readers size windows by it); a non-integer one would have been a ValueError."""
    ds = dataset(tmp_path / "ds")
    edit_manifest(ds.root, lambda m: m["sequences"]["a"].update(length=length))
    with pytest.raises(DatasetError, match=r"sequences\.a\.length"):
        Dataset.open(ds.root).window("a", 0, 3)
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "out"),
                 "--estimators", "tactile_slip", "--bag-format", "none"]) == 1
    assert "sequences.a.length" in one_error(capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_absurd_but_finite_ground_truth_is_refused(tmp_path, capsys, monkeypatch):
    """1e306 mm in the ground truth (checksum made consistent) made ``eval`` exit 0 with an
    ATE of 1e306 mm; positions are bounded by ``max_abs_position_mm`` (overridable)."""
    import dataclasses

    import numpy as np

    from tests.faults.util import tiny

    seq = tiny("a")
    gt = seq.ground_truth.copy()
    gt[3, 0] = 1e306
    with pytest.raises(DatasetError, match="max_abs_position_mm"):
        dataclasses.replace(seq, ground_truth=gt)
    far = seq.ground_truth.copy()
    far[3, 0] = 2e6
    monkeypatch.setenv("INHAND_MAX_ABS_POSITION_MM", "1e7")
    assert dataclasses.replace(seq, ground_truth=far).ground_truth[3, 0] == 2e6
    assert np.isfinite(gt).all()


def test_track_with_no_estimator_is_one_line(tmp_path, capsys):
    """``--estimators ,`` was a pydantic ValidationError traceback."""
    ds = dataset(tmp_path / "ds")
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "out"),
                 "--estimators", ",", "--bag-format", "none"]) == 1
    assert "--estimators" in one_error(capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_export_of_damaged_track_results_is_one_line(tmp_path, capsys):
    """A ``track.npz`` that is not a zip was a BadZipFile traceback in ``export``."""
    ds = dataset(tmp_path / "ds")
    run = tmp_path / "run"
    assert main(["track", "--data", str(ds.root), "--out", str(run), "--estimators",
                 "tactile_slip", "--bag-format", "none"]) == 0
    for npz in run.rglob("track.npz"):
        npz.write_bytes(b"PK\x03\x04 not a zip")
    capsys.readouterr()
    assert main(["export", str(run), "--out", str(tmp_path / "exp"), "--formats", "tum,csv"]) == 1
    assert "track.npz" in one_error(capsys.readouterr().err)
    assert not (tmp_path / "exp").exists()
