"""Packing finished runs into shipped half-precision checkpoints, and the shipped-model loader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dgml import pretrained  # noqa: E402
from dgml.checkpoint import load_checkpoint  # noqa: E402
from dgml.errors import DGMLError  # noqa: E402
from dgml.pretrained.build import (COMMON, FINETUNE_PREFIX, FINETUNES, finetune_recipe,  # noqa: E402
                                   recipe)
from eval.pipelines.pretrained import main  # noqa: E402
from dgml.train import TrainConfig  # noqa: E402
from eval.pipelines.train_data import train  # noqa: E402
from estimators.dgml import DGMLEstimator  # noqa: E402
from tests.test_dgml_train import synthetic_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("pack")
    synthetic_dataset(root / "data", [f"p{i}" for i in range(7)], seed=3, t=20,
                      splits={"train": slice(3), "eval": slice(3, None), "eval_known": slice(3, 5),
                              "eval_unknown": slice(5, None)})
    for variant, name in (("dgml", "dgml"), ("image", "image"), ("dgml", "dgml-md")):
        train(TrainConfig(data=str(root / "data"), out=str(root / "runs" / name), preset="tiny",
                          variant=variant, window=5, epochs=1, windows_per_epoch=8, threads=1),
              progress=False)
    return root


def test_pack_half_precision_calibrated_and_loadable(runs, capsys):
    out = runs / "pretrained"
    assert main(["pack", "--runs", str(runs / "runs"), "--out", str(out),
                 "--data", str(runs / "data")]) == 0
    assert "dgml:" in capsys.readouterr().out
    manifest = json.loads((out / "MANIFEST.json").read_text())
    assert set(manifest["models"]) == {"dgml", "image", "dgml-md"}
    assert sorted(p.name for p in out.glob("*.pt")) == ["dgml.pt", "image.pt"]  # one per variant
    assert (out / "extensions" / "dgml-md.pt").is_file()
    for entry in manifest["models"].values():
        ckpt = torch.load(entry["file"], weights_only=True)
        assert "optimizer" not in ckpt and "rng" not in ckpt and "gate_covariance" in ckpt
        big = [v for v in ckpt["state_dict"].values() if v.numel() >= 256]
        assert big and all(v.dtype == torch.float16 for v in big)
        assert entry["size_mb"] <= 5.0 and entry["calibrated"]
        assert entry["max_abs_output_error"] < 0.05  # half weights: small output change
        assert "eval_unknown" in entry["calibration"]
    est = DGMLEstimator.from_checkpoint(out / "dgml.pt")
    assert est.calibrated and est.model.lstm.weight_ih_l0.dtype == torch.float32
    assert not (runs / "runs" / "dgml" / "calibrated.pt").exists()  # runs are never written
    # without --data: calibrated on the run's own training data (its config's "data")
    from eval.pipelines.pretrained import pack

    again = pack(runs / "runs", runs / "again", names=("image",), progress=False)
    assert again["models"]["image"]["calibrated"] and "eval_known" in again["models"]["image"]["calibration"]
    assert main(["pack", "--runs", str(runs / "nowhere"), "--out", str(out)]) == 2
    with pytest.raises(DGMLError, match="over --max-mb"):
        from dgml.pretrained.build import pack_checkpoint

        pack_checkpoint(runs / "runs" / "dgml" / "last.pt", runs / "x.pt", max_mb=1e-4)
    assert not (runs / "x.pt").exists()


def test_shipped_loader_names_and_errors():
    with pytest.raises(DGMLError, match="expected one of"):
        pretrained.path("both")
    for v in pretrained.VARIANTS:
        try:
            p = pretrained.path(v)
        except DGMLError as exc:
            assert "not shipped" in str(exc)
            continue
        ckpt = load_checkpoint(p)
        assert ckpt["model"]["variant"] == v and p.stat().st_size <= 5 * 2**20
        assert pretrained.load(v).config.variant == v


def test_recipes_are_the_shipped_runs_settings():
    from dgml.pretrained.build import SETS

    assert recipe("dgml-paper")["mode"] == "paper" and recipe("dgml-md")["modality_dropout"] == 0.2
    assert recipe("dgml", "faithful")["preset"] == "quarter"
    assert set(COMMON) | {"variant"} == set(TrainConfig.model_fields) - {
        "data", "out", "device", "bf16", "channels_last"}  # added after the shipped runs (defaults)
    defaults = {k: f.default for k, f in TrainConfig.model_fields.items()}
    seen = 0
    for rset, (prefix, _) in SETS.items():
        for name in ("dgml", "image", "tactile", "nogate", "dgml-md", "dgml-paper"):
            seen += _matches(REPO / "runs" / f"{prefix}{name}", recipe(name, rset), defaults)
    for name in FINETUNES:  # the second stage, init sources under the same runs folder
        seen += _matches(REPO / "runs" / f"{FINETUNE_PREFIX}{name}",
                         finetune_recipe(name, Path("runs")), defaults)
    if not seen:
        pytest.skip("no runs/*/config.json here to compare with")


def _matches(run: Path, want: dict, defaults: dict) -> int:
    """1 when ``run/config.json`` holds ``want`` (fields it predates count as their defaults)."""
    cfg = run / "config.json"
    if not cfg.is_file():
        return 0
    stored = json.loads(cfg.read_text())["train"]
    got = {k: stored.get(k, defaults[k]) for k in want}
    got["init_from"] = tuple(got["init_from"])
    assert got == want, run
    return 1


def test_make_trains_calibrates_and_packs(runs, tmp_path):
    from eval.pipelines.pretrained import make

    tiny = dict(preset="tiny", window=5, epochs=1, windows_per_epoch=8, max_minutes=None)
    res = make(tmp_path / "work", out=tmp_path / "shipped", data=runs / "data", names=("tactile",),
               progress=False, overrides=tiny)
    entry = res["models"]["tactile"]
    assert entry["calibrated"] and entry["epochs"] == 1
    assert (tmp_path / "work" / "runs" / "m-tactile" / "last.pt").is_file()  # first stage
    ft = load_checkpoint(tmp_path / "work" / "runs" / "ft-tactile" / "last.pt")  # second
    assert tuple(ft["config"]["init_from"]) == (str(tmp_path / "work" / "runs" / "m-tactile"
                                                    / "last.pt"),)
    assert ft["config"]["lr_schedule"] == "cosine" and entry["source"].endswith("ft-tactile")
    assert load_checkpoint(tmp_path / "shipped" / "tactile.pt")["model"]["variant"] == "tactile"


def test_bench_dgml_modes_compares_any_models_on_whole_splits(runs, capsys):
    import runpy

    bench = runpy.run_path(str(REPO / "bench" / "dgml_modes.py"))
    run = runs / "runs"
    bench["main"](["--model", f"dgml={run / 'dgml' / 'last.pt'}",
                   "--model", f"image={run / 'image' / 'last.pt'}",
                   "--data", str(runs / "data"), "--split", "eval_known,eval_unknown",
                   "--out", str(runs / "modes")])
    res = json.loads(capsys.readouterr().out)
    doc = json.loads((runs / "modes" / "results.json").read_text())
    assert doc["results"] == res and doc["command"][1] == "bench/dgml_modes.py"
    assert (runs / "modes" / "trans_error.png").stat().st_size > 1000
    assert [r["split"] for r in res] == ["eval_known", "eval_unknown"]
    for r in res:
        assert set(r["modes"]) == {"dgml", "image", "zero_motion"} and r["sequences"] == 2
        assert all(np.isfinite(m["acc_trans_mm"]) for m in r["modes"].values())
        pair = r["paired"]["image-dgml"]
        lo, hi = pair["ci95_trans_mm"]
        assert pair["grasps"] == 2 and lo <= pair["mean_diff_trans_mm"] <= hi
    with pytest.raises(SystemExit):
        bench["main"](["--model", "nonsense", "--data", str(runs / "data")])
