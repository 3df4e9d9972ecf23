"""DGML training on a tiny seeded synthetic dataset: loss falls, runs are reproducible, resume
equals an uninterrupted run, checkpoints round-trip and bad files fail clearly, CLI smoke test."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dgml.checkpoint import load_checkpoint, load_model, save_checkpoint  # noqa: E402
from dgml.data import fit_input_norm, sample_batch  # noqa: E402
from eval.pipelines.train_data import load_split, train  # noqa: E402
from dgml.errors import DGMLError  # noqa: E402
from dgml.evaluate import expected_outputs  # noqa: E402
from dgml.presets import get_preset  # noqa: E402
from dgml.train import TrainConfig  # noqa: E402
from eval.cli import main  # noqa: E402
from eval.sequence import Sequence  # noqa: E402
from eval.store import Dataset  # noqa: E402


def _texture(rng, h, w):
    import cv2

    noise = rng.random((h, w)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 2.0)


def _sequence(name, rng, t=30):
    """Frames are a texture shifted with the ground truth (1 px/mm camera, 2 px/mm tactile)."""
    vel = rng.normal(0, 0.4, size=(1, 3)) * np.array([1, 1, 0.01])
    gt = np.cumsum(np.repeat(vel, t, 0), 0)
    gt -= gt[0]
    cam_tex, tac_tex = _texture(rng, 80, 120), _texture(rng, 160, 120)
    cam = np.stack([np.roll(cam_tex, (round(y), round(x)), (0, 1)) for x, y, _ in gt])
    tac = np.stack([np.roll(tac_tex, (round(2 * y), round(2 * x)), (0, 1)) for x, y, _ in gt])

    def to_u8(a):
        return np.clip(255 * (a - a.min()) / (np.ptp(a) + 1e-9), 0, 255).astype(np.uint8)

    return Sequence(name=name, stamps=np.arange(t) / 15.0, camera=to_u8(cam), tactile=to_u8(tac),
                    ground_truth=gt, meta={"object": "synthetic", "known": True})


def synthetic_dataset(root, names, *, seed, t=30, splits):
    """A store at ``root`` of :func:`_sequence` grasps ``names`` (one seeded rng, in order);
    ``splits``: split name -> slice of ``names``."""
    ds, rng = Dataset.create(root), np.random.default_rng(seed)
    for n in names:
        ds.add(_sequence(n, rng, t=t))
    ds.set_splits({k: names[v] for k, v in splits.items()})
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("dgml_data"),
                             [f"seq{i:02d}" for i in range(8)], seed=42,
                             splits={"train": slice(6), "eval": slice(6, None)})


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _cfg(data, out, **kw):
    base = dict(data=str(data), out=str(out), preset="tiny", window=5, epochs=4,
                windows_per_epoch=64, batch_size=8, lr=1e-2, threads=1, seed=3)
    return TrainConfig(**{**base, **kw})


def test_cache_is_resized_uint8_and_batches_have_window_targets(dataset):
    cache = load_split(dataset, "train", get_preset("tiny"))
    assert cache.camera[0].shape == (30, 20, 30) and cache.tactile[0].shape == (30, 40, 30)
    assert cache.camera[0].dtype == np.uint8
    (m_cam, m_tac), (s_cam, s_tac) = fit_input_norm(cache)
    all_cam = np.concatenate(cache.camera).astype(np.float64)
    assert m_cam == pytest.approx(all_cam.mean()) and s_cam == pytest.approx(all_cam.std())
    batch = sample_batch(cache, np.random.default_rng(0), batch=4, length=5, mode="windowed")
    assert batch.camera.shape == (4, 5, 20, 30) and batch.target.shape == (4, 5, 3)
    np.testing.assert_allclose(batch.target[:, 0], 0.0, atol=1e-6)  # change since window start
    noisy = sample_batch(cache, np.random.default_rng(0), batch=4, length=5, mode="windowed",
                         modality_dropout=1.0)
    replaced = [not (np.array_equal(noisy.camera[b], batch.camera[b])
                     and np.array_equal(noisy.tactile[b], batch.tactile[b])) for b in range(4)]
    assert all(replaced)


@pytest.mark.parametrize("mode", ["windowed", "paper"])
def test_training_loss_falls(dataset, tmp_path, mode):
    metrics = train(_cfg(dataset, tmp_path / "run", mode=mode, seq_len=30), progress=False)
    history = load_checkpoint(tmp_path / "run" / "last.pt")["history"]
    assert metrics["epochs_completed"] == 4
    assert history[-1]["train_loss"] < 0.7 * history[0]["train_loss"]
    assert 0.0 < history[-1]["train_alpha"] < 1.0
    for f in ("config.json", "metrics.json", "curves.csv", "curves.png", "last.pt", "best.pt"):
        assert (tmp_path / "run" / f).is_file()
    assert len((tmp_path / "run" / "curves.csv").read_text().splitlines()) == 5
    # the zero-motion baseline reported beside the model: mean |dx| + |dy| of the targets
    ds = Dataset.open(dataset)
    tgt = np.concatenate([expected_outputs(ds.load(n).ground_truth, mode=mode, window=5)
                          for n in ds.split("eval")])
    assert history[-1]["val_zero_acc_trans_mm"] == pytest.approx(np.abs(tgt[:, :2]).sum(-1).mean())


def test_reproducible_and_resume_equals_uninterrupted(dataset, tmp_path):
    train(_cfg(dataset, tmp_path / "a", epochs=3, windows_per_epoch=16), progress=False)
    train(_cfg(dataset, tmp_path / "b", epochs=3, windows_per_epoch=16), progress=False)
    train(_cfg(dataset, tmp_path / "c", epochs=2, windows_per_epoch=16), progress=False)
    train(_cfg(dataset, tmp_path / "c", epochs=3, windows_per_epoch=16), resume=True,
          progress=False)
    sd = {k: load_checkpoint(tmp_path / k / "last.pt")["state_dict"] for k in "abc"}
    for key, ref in sd["a"].items():
        torch.testing.assert_close(sd["b"][key], ref, rtol=0, atol=0)
        torch.testing.assert_close(sd["c"][key], ref, rtol=1e-6, atol=1e-7)


def test_checkpoint_round_trip_and_bad_files(dataset, tmp_path):
    train(_cfg(dataset, tmp_path / "run", epochs=1, windows_per_epoch=8), progress=False)
    path = tmp_path / "run" / "last.pt"
    model = load_model(path)
    cfg = load_checkpoint(path)["model"]
    assert cfg["preset"]["name"] == "tiny" and cfg["variant"] == "dgml" and cfg["window"] == 5
    cam = torch.randint(0, 256, (1, 5, 20, 30), dtype=torch.uint8)
    tac = torch.randint(0, 256, (1, 5, 40, 30), dtype=torch.uint8)
    with torch.no_grad():
        torch.testing.assert_close(model(cam, tac)[0], load_model(path)(cam, tac)[0])
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(path.read_bytes()[:1000])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    text = tmp_path / "text.pt"
    text.write_text("hello")
    for bad in (corrupt, foreign, text, tmp_path / "missing.pt"):
        with pytest.raises(DGMLError, match=bad.name):
            load_model(bad)
    save_checkpoint(tmp_path / "v.pt", {"model": {}, "state_dict": {}, "version": 99})
    with pytest.raises(DGMLError, match="version 99"):
        load_checkpoint(tmp_path / "v.pt")
    assert not list(tmp_path.glob(".tmp-*"))


def test_cli_train_smoke(dataset, tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["train", "--data", str(dataset), "--preset", "tiny", "--variant", "image",
            "--out", str(out), "--epochs", "1", "--windows-per-epoch", "8", "--window", "5",
            "--threads", "1", "--no-progress"]
    assert main(args) == 0
    assert "1 epoch(s)" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["epochs_completed"] == 1 and metrics["final"]["val_alpha"] == 1.0
    assert json.loads((out / "config.json").read_text())["model"]["variant"] == "image"
    assert main(args) == 1  # refuses to overwrite a run
    assert "--resume" in capsys.readouterr().err
    warm = ["train", "--data", str(dataset), "--preset", "tiny", "--variant", "dgml",
            "--out", str(tmp_path / "warm"), "--epochs", "2", "--windows-per-epoch", "8",
            "--window", "5", "--threads", "1", "--no-progress", "--init-from",
            str(out / "last.pt"), "--lr-schedule", "cosine", "--lr-min", "1e-4"]
    assert main(warm) == 0
    cfg = json.loads((tmp_path / "warm" / "config.json").read_text())["train"]
    assert cfg["init_from"] == [str(out / "last.pt")] and cfg["lr_schedule"] == "cosine"
    assert cfg["val_split"] == "eval"  # this dataset has no eval_known split
    bad_schedule = ["train", "--data", str(dataset), "--preset", "tiny", "--out",
                    str(tmp_path / "sched"), "--lr-schedule", "step", "--no-progress"]
    assert main(bad_schedule) == 2  # a usage error (an Enum choice)
    assert "--lr-schedule" in capsys.readouterr().err and not (tmp_path / "sched").exists()
    bad = ["train", "--data", str(dataset), "--variant", "both", "--out", str(tmp_path / "x")]
    assert main(bad) == 2
    assert "variant" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "y")]) == 1


def test_cosine_schedule_runs_from_lr_to_lr_min_and_is_recorded(dataset, tmp_path):
    from dgml.train import learning_rate

    cfg = _cfg(dataset, tmp_path / "s", epochs=5, lr=1e-3, lr_schedule="cosine", lr_min=1e-5)
    lrs = [learning_rate(cfg, e) for e in range(5)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-5)
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    assert learning_rate(_cfg(dataset, tmp_path / "c"), 3) == 1e-2  # constant by default
    train(cfg.model_copy(update={"epochs": 2, "windows_per_epoch": 8}), progress=False)
    hist = load_checkpoint(tmp_path / "s" / "last.pt")["history"]
    assert [h["lr"] for h in hist] == pytest.approx([1e-3, 1e-5])


def test_init_from_a_single_modality_run_starts_the_fused_model_from_it(dataset, tmp_path):
    train(_cfg(dataset, tmp_path / "img", variant="image", epochs=1, windows_per_epoch=8),
          progress=False)
    src = load_checkpoint(tmp_path / "img" / "last.pt")["state_dict"]
    train(_cfg(dataset, tmp_path / "fused", init_from=(str(tmp_path / "img" / "last.pt"),),
               epochs=1, windows_per_epoch=8, lr=1e-12), progress=False)
    fused = load_checkpoint(tmp_path / "fused" / "last.pt")
    sd, n_img = fused["state_dict"], src["lstm.weight_ih_l0"].shape[1]
    for key in ("cnn_img.layers.0.weight", "lstm.weight_hh_l0", "fc_out.weight"):
        torch.testing.assert_close(sd[key], src[key], rtol=0, atol=1e-9)
    torch.testing.assert_close(sd["lstm.weight_ih_l0"][:, :n_img], src["lstm.weight_ih_l0"],
                               rtol=0, atol=1e-9)
    assert float(sd["lstm.weight_ih_l0"][:, n_img:].abs().max()) < 1e-9  # tactile columns: zero
    assert tuple(fused["config"]["init_from"]) == (str(tmp_path / "img" / "last.pt"),)
    other = tmp_path / "other.pt"
    save_checkpoint(other, {"model": {"variant": "image"}, "state_dict": {"x": torch.zeros(2)}})
    with pytest.raises(DGMLError, match="shares no tensor"):
        train(_cfg(dataset, tmp_path / "bad", init_from=(str(other),), epochs=1), progress=False)
    with pytest.raises(DGMLError, match="missing.pt: no such checkpoint file"):
        train(_cfg(dataset, tmp_path / "bad", init_from=(str(tmp_path / "missing.pt"),),
                   epochs=1), progress=False)
    assert not (tmp_path / "bad").exists()  # refused before anything is written


def test_validation_split_defaults_to_known_objects_when_the_manifest_has_them(dataset,
                                                                              tmp_path):
    train(_cfg(dataset, tmp_path / "a", epochs=1, windows_per_epoch=8), progress=False)
    assert json.loads((tmp_path / "a" / "config.json").read_text())["train"]["val_split"] == "eval"
    root = synthetic_dataset(tmp_path / "with_known", [f"s{i}" for i in range(4)], seed=0, t=12,
                             splits={"train": slice(2), "eval_known": slice(2, 3),
                                     "eval_unknown": slice(3, None), "eval": slice(2, None)})
    metrics = train(_cfg(root, tmp_path / "b", epochs=1, windows_per_epoch=8), progress=False)
    cfg = json.loads((tmp_path / "b" / "config.json").read_text())["train"]
    assert cfg["val_split"] == "eval_known" and metrics["val_sequences"] == 1
