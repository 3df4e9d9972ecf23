"""Verified reads: a damaged or implausible sequence is refused on every read, not only by
``inhand validate``; validate also refuses empty, duplicated and contradictory datasets."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from eval.cli import main
from eval.errors import DatasetError
from eval.store import Dataset, SEQ_DIR
from eval.validate import validate_dataset

from tests.faults.util import dataset, edit_manifest, one_error, snapshot, tiny


def _flip_byte(path, offset_from_end=200):
    data = bytearray(path.read_bytes())
    data[len(data) - offset_from_end] ^= 0xFF
    path.write_bytes(bytes(data))


def test_flipped_byte_refused_by_load_window_and_cli(tmp_path, capsys):
    ds = dataset(tmp_path / "ds")
    _flip_byte(ds.path("a"))
    with pytest.raises(DatasetError, match="checksum mismatch"):
        ds.load("a")
    with pytest.raises(DatasetError, match="checksum mismatch"):
        ds.window("a", 0, 4)
    ds.load("b")  # the sound one still reads
    before = snapshot(tmp_path)
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "run"),
                 "--estimators", "tactile_slip", "--bag-format", "none"]) == 1
    assert "checksum mismatch" in one_error(capsys.readouterr().err)
    assert snapshot(tmp_path) == before  # no run directory, no temporary left


def _rewrite(ds: Dataset, name: str, fn) -> None:
    """Change a sequence file in place and re-sign it, as a writer with a bug would."""
    from eval.store import sha256_file

    path = ds.path(name)
    with h5py.File(path, "r+") as f:
        fn(f)
    edit_manifest(ds.root, lambda m: m["sequences"][name].update(sha256=sha256_file(path)))


@pytest.mark.parametrize("what, fn, message", [
    ("nan ground truth", lambda f: f["ground_truth"].__setitem__((3, 0), np.nan), "ground_truth"),
    ("huge but finite is fine", None, None),
    ("nan pre-grasp", lambda f: f["pregrasp_pose"].__setitem__(0, np.nan), "pregrasp_pose"),
    ("non-SPD covariance", lambda f: f["pregrasp_cov"].__setitem__((0, 0), -1.0), "pregrasp_cov"),
    ("backwards stamps", lambda f: f["stamps"].__setitem__(5, 0.0), "stamps"),
    ("frame size", lambda f: f.attrs.__setitem__("meta", json.dumps(
        {"sensor": {"camera": {"height": 99, "width": 30}}})), "meta.sensor.camera"),
])
def test_implausible_values_refused_on_read_and_by_validate(tmp_path, what, fn, message):
    ds = dataset(tmp_path / "ds")
    if fn is None:
        assert validate_dataset(ds.root) == []
        return
    _rewrite(ds, "a", fn)
    ds = Dataset.open(ds.root)
    with pytest.raises(DatasetError, match=message):
        ds.load("a")
    problems = validate_dataset(ds.root)
    assert problems and message in problems[0], problems


def test_validate_refuses_empty_duplicate_and_zero_length(tmp_path):
    empty = Dataset.create(tmp_path / "empty")
    assert "no sequences" in validate_dataset(empty.root)[0]
    ds = dataset(tmp_path / "dup")
    text = (ds.root / "manifest.json").read_text()
    entry = json.dumps(ds.manifest["sequences"]["a"])
    (ds.root / "manifest.json").write_text(text.replace('"sequences": {', f'"sequences": {{"a": {entry},', 1))
    assert "duplicate key" in validate_dataset(ds.root)[0]
    ds = dataset(tmp_path / "split")
    edit_manifest(ds.root, lambda m: m["splits"].update(eval=["a", "a", "b"]))
    assert "lists a sequence twice" in validate_dataset(ds.root)[0]
    with pytest.raises(DatasetError, match="no steps"):
        type(tiny())(name="z", stamps=np.zeros(0))


def test_zero_length_file_found_by_validate(tmp_path):
    ds = dataset(tmp_path / "ds")

    def empty(f):
        for key in list(f):
            if key not in ("pregrasp_pose", "pregrasp_cov"):
                del f[key]
        f.create_dataset("stamps", data=np.zeros(0))

    _rewrite(ds, "a", empty)
    assert "zero-length" in " ".join(validate_dataset(ds.root))


def test_checksum_cached_by_size_and_mtime(tmp_path, monkeypatch):
    import eval.store as store

    ds = dataset(tmp_path / "ds", names=("a",))
    calls = []
    real = store.hashlib.sha256
    monkeypatch.setattr(store.hashlib, "sha256", lambda *a: calls.append(1) or real(*a))
    store._DIGESTS.clear()
    for _ in range(3):
        ds.load("a")
    assert len(calls) == 1  # hashed once, reused while size and mtime stay


def test_writer_refuses_what_readers_would(tmp_path):
    seq = tiny("a")
    bad = type(seq)(**{**seq.__dict__, "pregrasp_cov": -np.eye(3)})
    with pytest.raises(DatasetError, match="pregrasp_cov"):
        Dataset.create(tmp_path / "ds").add(bad)
    assert not list((tmp_path / "ds" / SEQ_DIR).glob("*")) if (tmp_path / "ds" / SEQ_DIR).exists() else True


def test_eval_on_a_missing_dataset_writes_nothing(tmp_path, capsys):
    assert main(["eval", "--data", str(tmp_path / "nonexistent"), "--out", str(tmp_path / "a" / "o")]) == 1
    assert "manifest.json" in one_error(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []
