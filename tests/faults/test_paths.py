"""Confined paths: manifest entries and sequence names from data never reach outside."""

from __future__ import annotations

import os

import pytest

from eval.cli import main
from eval.paths import PathError, confined, safe_name, sanitise
from eval.store import Dataset, write_sequence_file

from tests.faults.util import dataset, edit_manifest, one_error, snapshot, tiny


@pytest.mark.parametrize("rel", ["/etc/passwd", "../x.h5", "sequences/../../x.h5", "sequences/.h5",
                                 "sequences\\..\\x.h5", "~/x.h5", "", "sequences/a b.h5"])
def test_unsafe_relative_paths_are_refused(tmp_path, rel):
    with pytest.raises(PathError, match="f:"):
        confined(tmp_path, rel, field="f")


def test_safe_names_and_sanitise():
    assert safe_name("object002_065_40", field="x") == "object002_065_40"
    for bad in ["..", ".hidden", "a/b", "x" * 129, "", "a\x00b", 5]:
        with pytest.raises(PathError):
            safe_name(bad, field="x")
    assert sanitise("obj/grasp 1") == "obj_grasp_1" and sanitise("../..") == "grasp"


def test_symlink_escape_is_refused(tmp_path):
    (tmp_path / "outside").mkdir()
    (tmp_path / "root").mkdir()
    os.symlink(tmp_path / "outside", tmp_path / "root" / "sequences")
    with pytest.raises(PathError, match="outside"):
        confined(tmp_path / "root", "sequences/a.h5", field="file")


@pytest.mark.parametrize("entry", ["/abs/other.h5", "../../victim.txt", "sequences/../../victim.txt"])
def test_manifest_file_entry_outside_is_one_line_error(tmp_path, capsys, entry):
    ds = dataset(tmp_path / "ds")
    edit_manifest(ds.root, lambda m: m["sequences"]["a"].update(file=entry))
    with pytest.raises(PathError, match="sequences.a.file"):
        Dataset.open(ds.root)
    assert main(["validate", str(ds.root)]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "sequences.a.file" in out[0]


def test_overwrite_never_unlinks_outside(tmp_path, capsys):
    """The issue's case: a ``file`` entry of ``../../victim`` deleted the victim on --overwrite."""
    import cv2
    import numpy as np

    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    ds = dataset(tmp_path / "ds", names=("g",))
    edit_manifest(ds.root, lambda m: m["sequences"]["g"].update(file="../victim.txt"))
    grasp = tmp_path / "src" / "g"
    grasp.mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(grasp / f"cam_{i:04d}.png"), np.full((24, 32), 40 * i, np.uint8))
    before = snapshot(ds.root)
    code = main(["import-folder", str(tmp_path / "src"), str(ds.root), "--camera-prefix", "cam_",
                 "--overwrite"])
    assert code == 1 and "sequences.g.file" in capsys.readouterr().err
    assert victim.read_text() == "keep me" and snapshot(ds.root) == before


def test_unsafe_sequence_name_refused_everywhere(tmp_path, capsys):
    with pytest.raises(PathError, match="sequence name"):
        write_sequence_file(tmp_path / "seqs", tiny("../../../x"))
    ds = dataset(tmp_path / "ds", names=("a",))
    edit_manifest(ds.root, lambda m: m["sequences"].update({"../../../x": m["sequences"].pop("a")}))
    for args in (["track", "--data", str(ds.root), "--out", str(tmp_path / "run"), "--estimators",
                  "tactile_slip"], ["export", str(ds.root), "--out", str(tmp_path / "exp")]):
        assert main(args) == 1
        assert "not a safe name" in one_error(capsys.readouterr().err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # nothing written anywhere
