"""The one atomic writer: whole files, mode 0644, no temporary left on failure."""

from __future__ import annotations

import json
import stat

import pytest

from common.atomic import atomic_write_bytes, atomic_write_text


def test_writes_whole_file_world_readable(tmp_path):
    p = tmp_path / "sub" / "config.json"
    atomic_write_text(p, '{"a": 1}')
    assert p.read_text() == '{"a": 1}'
    assert stat.S_IMODE(p.stat().st_mode) == 0o644


def test_replaces_existing_file(tmp_path):
    p = tmp_path / "x.bin"
    atomic_write_bytes(p, b"old")
    atomic_write_bytes(p, b"new")
    assert p.read_bytes() == b"new"


def test_failure_leaves_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "x.txt"
    atomic_write_text(p, "old")
    with pytest.raises(TypeError):
        atomic_write_bytes(p, "not bytes")  # type: ignore[arg-type]
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["x.txt"]


def test_staged_dir_swaps_whole_and_cleans_leftovers(tmp_path):
    from common.atomic import clean_stale, staged_dir

    out = tmp_path / "res"
    with staged_dir(out) as tmp:
        (tmp / "a.txt").write_text("1")
    (tmp_path / ".tmp-res-leftover").mkdir()  # a killed run's temporary
    with pytest.raises(RuntimeError):
        with staged_dir(out) as tmp:
            (tmp / "a.txt").write_text("2")
            raise RuntimeError("killed")
    assert (out / "a.txt").read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]
    with staged_dir(out, markers=("a.txt",)) as tmp:
        (tmp / "b.txt").write_text("3")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]  # the new result, whole
    assert clean_stale(out) == []


def test_staged_dir_refuses_foreign_directories_and_inputs_inside(tmp_path):
    from common.atomic import staged_dir

    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("precious")
    with pytest.raises(FileExistsError, match="not a previous result"):
        with staged_dir(home, markers=("metrics.json",)):
            pass
    with pytest.raises(FileExistsError, match="holds the input"):
        with staged_dir(tmp_path, inputs=(home / "thesis.tex",)):
            pass
    assert (home / "thesis.tex").read_text() == "precious"


def test_emit_json_prints_and_writes_the_same_text(tmp_path, capsys):
    from common.atomic import emit_json

    res = {"a": [1, 2.5], "b": {"c": None}}
    text = emit_json(res, tmp_path / "out.json")
    assert capsys.readouterr().out == text + "\n"
    assert (tmp_path / "out.json").read_text() == text + "\n"
    assert json.loads(text) == res
    emit_json(res)   # no file without a path
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]
