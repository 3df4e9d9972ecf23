"""Dataset store: round trip, windows, validation of corrupted datasets, SIGKILL-safe writes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

from eval.cli import main
from eval.errors import DatasetError
from eval.store import Dataset
from eval.validate import validate_dataset
from tests.conftest import REPO, make_sequence


@pytest.fixture
def dataset(tmp_path):
    ds = Dataset.create(tmp_path / "ds", attrs={"preset": "test"})
    for i in range(3):
        ds.add(make_sequence(f"s{i}", seed=i))
    ds.set_splits({"train": ["s0", "s1"], "eval": ["s2"]})
    return ds


def test_roundtrip_and_window(dataset):
    ds = Dataset.open(dataset.root)
    assert ds.names == ["s0", "s1", "s2"] and ds.split("train") == ["s0", "s1"]
    original = make_sequence("s1", seed=1)
    loaded = ds.load("s1")
    for key, arr in original.arrays().items():
        assert np.array_equal(arr, loaded.arrays()[key]), key
    assert loaded.meta["object"] == "synthetic"
    win = ds.window("s1", 5, 9, fields=("camera", "ground_truth"))
    assert set(win) == {"camera", "ground_truth"}
    assert np.array_equal(win["camera"], original.camera[5:9])
    assert validate_dataset(ds.root) == []


def test_replacing_a_sequence_removes_the_old_file(dataset):
    old = dataset.entry("s0")["file"]
    dataset.add(make_sequence("s0", seed=9))
    assert not (dataset.root / old).exists()
    assert validate_dataset(dataset.root) == []


def test_open_errors_name_the_file(tmp_path):
    with pytest.raises(DatasetError, match="no manifest.json"):
        Dataset.open(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="manifest.json: manifest is not valid JSON"):
        Dataset.open(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "inhand-dataset", "schema_version": 99}))
    with pytest.raises(DatasetError, match="schema_version"):
        Dataset.open(tmp_path)


def test_validate_reports_one_line_per_fault(dataset, capsys):
    root = dataset.root
    manifest = json.loads((root / "manifest.json").read_text())
    # 1. truncate s0's file
    f0 = root / manifest["sequences"]["s0"]["file"]
    f0.write_bytes(f0.read_bytes()[: f0.stat().st_size // 2])
    # 2. edit s1's checksum in the manifest
    manifest["sequences"]["s1"]["sha256"] = "0" * 64
    (root / "manifest.json").write_text(json.dumps(manifest))
    # 3. a NaN in s2's ground truth (file rewritten, checksum updated so only the NaN shows)
    f2 = root / manifest["sequences"]["s2"]["file"]
    with h5py.File(f2, "r+") as f:
        f["ground_truth"][7, 1] = np.nan
    from eval.store import sha256_file

    manifest["sequences"]["s2"]["sha256"] = sha256_file(f2)
    (root / "manifest.json").write_text(json.dumps(manifest))

    problems = validate_dataset(root)
    assert len(problems) == 3, problems
    assert problems[0].startswith("s0: checksum mismatch")
    assert problems[1].startswith("s1: checksum mismatch")
    assert problems[2] == "s2/ground_truth: NaN or inf at step 7"
    assert main(["validate", str(root)]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert out == problems


def test_validate_reports_missing_file_and_bad_stamps(dataset):
    manifest = json.loads((dataset.root / "manifest.json").read_text())
    (dataset.root / manifest["sequences"]["s0"]["file"]).unlink()
    seq = make_sequence("s1", seed=1)
    stamps = seq.stamps.copy()
    stamps[4] = stamps[3]
    with h5py.File(dataset.root / manifest["sequences"]["s1"]["file"], "r+") as f:
        f["stamps"][...] = stamps
    from eval.store import sha256_file

    manifest["sequences"]["s1"]["sha256"] = sha256_file(dataset.root / manifest["sequences"]["s1"]["file"])
    (dataset.root / "manifest.json").write_text(json.dumps(manifest))
    problems = validate_dataset(dataset.root)
    assert problems[0].startswith("s0: file missing")
    assert problems[1] == "s1/stamps: not strictly increasing at index 4"
    assert len(problems) == 2


def test_validate_reports_shape_mismatch(dataset):
    manifest = json.loads((dataset.root / "manifest.json").read_text())
    manifest["sequences"]["s2"]["arrays"]["camera"]["shape"] = [24, 80, 120]
    (dataset.root / "manifest.json").write_text(json.dumps(manifest))
    problems = validate_dataset(dataset.root)
    assert len(problems) == 1 and problems[0].startswith("s2/camera: file has (24, 20, 30) uint8")


def test_validate_cli_ok_and_missing_dir(dataset, tmp_path, capsys):
    assert main(["validate", str(dataset.root)]) == 0
    assert capsys.readouterr().out.strip().endswith(": ok")
    assert main(["validate", str(tmp_path / "nope")]) == 1


_WRITER = textwrap.dedent("""
    import sys
    from eval.store import Dataset
    from tests.conftest import REPO, make_sequence
    ds = Dataset.create(sys.argv[1], exist_ok=True)
    i = 0
    print("ready", flush=True)
    while True:
        ds.add(make_sequence(f"s{i % 5}", length=200, seed=i))
        i += 1
""")


@pytest.mark.parametrize("delay", [0.05, 0.2, 0.45, 0.8])
def test_sigkill_mid_write_leaves_a_valid_dataset(tmp_path, delay):
    root = tmp_path / "ds"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(root)], stdout=subprocess.PIPE,
                            env=env, cwd=REPO)
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    problems = validate_dataset(root)
    if len(Dataset.open(root)) == 0:  # killed before the first sequence: a 0-sequence manifest
        assert problems and "no sequences" in problems[0]  # is reported, never called ok
        return
    assert problems == []
    assert main(["validate", str(root)]) == 0
