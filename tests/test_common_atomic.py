"""The one atomic writer: whole files, mode 0644, no temporary left on failure."""

from __future__ import annotations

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
