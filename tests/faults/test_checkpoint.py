"""Checkpoints: NaN weights, oversized presets and wrong field types are one DGMLError each."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from dgml.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from dgml.errors import DGMLError  # noqa: E402
from dgml.model import ModelConfig, build_model  # noqa: E402


@pytest.fixture
def good(tmp_path):
    cfg = ModelConfig(preset=_tiny_preset())
    model = build_model(cfg)
    path = tmp_path / "good.pt"
    save_checkpoint(path, {"model": cfg.to_dict(), "state_dict": model.state_dict()})
    return path


def _tiny_preset():
    from dgml.presets import Preset

    return Preset(name="tiny", camera_hw=(16, 24), tactile_hw=(32, 24), channels=(4, 4, 4), hidden=8)


def _resave(src, dst, fn):
    ckpt = torch.load(src, weights_only=True)
    fn(ckpt)
    torch.save(ckpt, dst)
    return dst


def test_good_checkpoint_loads(good):
    assert load_checkpoint(good)["model"]["preset"]["hidden"] == 8


def test_nan_weights_refused(good, tmp_path):
    def poison(c):
        key = next(k for k, v in c["state_dict"].items() if v.is_floating_point())
        c["state_dict"][key].view(-1)[0] = float("nan")

    with pytest.raises(DGMLError, match="NaN or inf weights"):
        load_checkpoint(_resave(good, tmp_path / "nan.pt", poison))


def test_oversized_preset_refused_before_building(good, tmp_path):
    path = _resave(good, tmp_path / "big.pt", lambda c: c["model"]["preset"].update(hidden=200000))
    with pytest.raises(DGMLError, match="max_model_params"):
        load_checkpoint(path)


@pytest.mark.parametrize("change", [
    lambda c: c.update(model="paper-ish"),
    lambda c: c.update(state_dict=[1, 2]),
    lambda c: c["model"]["preset"].update(hidden="many"),
    lambda c: c["model"]["preset"].update(channels=[4, -4, 4]),
    lambda c: c["model"]["preset"].pop("camera_hw"),
    lambda c: c["model"].update(variant=5),
    lambda c: c["state_dict"].update(extra=[1.0]),
])
def test_wrong_field_types_are_one_error(good, tmp_path, change):
    with pytest.raises(DGMLError):
        load_checkpoint(_resave(good, tmp_path / "bad.pt", change))
