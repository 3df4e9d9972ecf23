"""YAML from users: no aliases (billion laughs), a size cap, no code; one line naming the file."""

from __future__ import annotations

import pytest

from eval.bounds import BoundError, load_yaml
from eval.cli import main
from eval.importers.mapping import load_mapping
from eval.sim.catalog import SimError, load_specs

LAUGHS = "a: &a [\"lol\",\"lol\",\"lol\",\"lol\",\"lol\",\"lol\",\"lol\",\"lol\",\"lol\"]\n" + "".join(
    f"{c}: &{c} [{','.join(['*' + p] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi"))


def test_billion_laughs_is_refused_quickly(tmp_path):
    path = tmp_path / "map.yaml"
    path.write_text(LAUGHS)
    assert path.stat().st_size < 1000
    with pytest.raises(BoundError, match="aliases are not allowed"):
        load_mapping(path)


def test_merge_keys_need_aliases_and_are_refused(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("base: &b {height: 10}\ncamera:\n  <<: *b\n")
    with pytest.raises(BoundError, match=str(path)):
        load_yaml(path)


def test_size_cap_and_override(tmp_path, monkeypatch):
    path = tmp_path / "big.yaml"
    path.write_text("x: '" + "1" * 5000 + "'\n")
    monkeypatch.setenv("INHAND_MAX_YAML_BYTES", "1000")
    with pytest.raises(BoundError, match="max_yaml_bytes"):
        load_yaml(path)
    monkeypatch.setenv("INHAND_MAX_YAML_BYTES", "100000")
    assert len(load_yaml(path)["x"]) == 5000
    path.write_text("x: " + "1" * 5000 + "\n")  # int() of 5000 digits raises ValueError
    with pytest.raises(BoundError, match="out of range"):
        load_yaml(path)
    path.write_text("[" * 5000 + "]" * 5000)
    with pytest.raises(BoundError):
        load_yaml(path)


@pytest.mark.parametrize("text", ["!!python/object/apply:os.system ['touch PWNED']\n",
                                  "a: !!python/name:os.system\n"])
def test_python_tags_never_run(tmp_path, text, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "evil.yaml"
    path.write_text(text)
    with pytest.raises(BoundError):
        load_yaml(path)
    assert not (tmp_path / "PWNED").exists()


def test_object_spec_nan_and_alias_refused(tmp_path, capsys):
    spec = tmp_path / "obj.yaml"
    spec.write_text("name: odd\nouter: 1\n")
    nan = tmp_path / "nan.yaml"
    nan.write_text("name: ridged\noutline: {kind: rect, size_mm: [30, 30]}\nvisual: {kind: plain}\n"
                   "tactile: {kind: ridges, amplitude_mm: 0.2, angle_deg: .nan}\n")
    with pytest.raises(SimError, match="angle_deg"):
        load_specs(nan)
    alias = tmp_path / "alias.yaml"
    alias.write_text("name: a\noutline: &o {kind: rect, size_mm: [30, 30]}\nvisual: {kind: plain}\n"
                     "tactile: {kind: flat}\nextra: *o\n")
    assert main(["simulate", "--objects", str(alias), "--out", str(tmp_path / "out")]) == 1
    assert "aliases are not allowed" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
