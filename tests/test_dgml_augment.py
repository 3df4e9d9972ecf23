"""Corruption augmentation (dgml.augment): each family changes only the modality it is given,
is deterministic with a seed, the held-out family is never drawn, gate targets follow the
corrupted modality, and a training run with the options goes through the CLI config."""

from __future__ import annotations

import numpy as np
import pytest

from dgml.augment import (CAMERA, FAMILIES, TACTILE, Applied, CorruptionAugment, augment_window,
                          corrupt_frames, gate_targets, parse_holdout)
from dgml.errors import DGMLError


def _frames(seed: int, shape=(6, 20, 30)) -> np.ndarray:
    """Smooth textured frames (so blur and freeze visibly change them)."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=shape[1:]).astype(np.float32)
    frames = np.stack([np.roll(base, t, axis=1) for t in range(shape[0])])
    return frames.astype(np.uint8)


@pytest.mark.parametrize("family", FAMILIES)
def test_each_family_changes_its_frames_and_keeps_shape(family):
    f = _frames(0)
    out = corrupt_frames(f, family, np.random.default_rng(1))
    assert out.shape == f.shape and out.dtype == np.uint8
    assert not np.array_equal(out, f)
    assert np.array_equal(f, _frames(0))  # input untouched


@pytest.mark.parametrize("family", FAMILIES)
def test_family_is_deterministic_with_a_seed(family):
    a = corrupt_frames(_frames(0), family, np.random.default_rng(7))
    b = corrupt_frames(_frames(0), family, np.random.default_rng(7))
    assert np.array_equal(a, b)


def test_freeze_repeats_first_frame_and_blackout_is_constant():
    f = _frames(3)
    frozen = corrupt_frames(f, "freeze", np.random.default_rng(0))
    assert all(np.array_equal(x, f[0]) for x in frozen)
    black = corrupt_frames(f, "blackout", np.random.default_rng(0))
    assert black.min() == black.max()


def test_blur_lowers_high_frequency_energy():
    f = _frames(4)
    blurred = corrupt_frames(f, "blur", np.random.default_rng(0)).astype(float)
    grad = lambda x: np.abs(np.diff(x, axis=2)).mean()  # noqa: E731
    assert grad(blurred) < 0.5 * grad(f.astype(float))


def test_window_corrupts_only_one_modality_after_onset():
    aug = CorruptionAugment(p=1.0)
    seen = set()
    for seed in range(40):
        cam, tac = _frames(seed), _frames(seed + 100, (6, 40, 30))
        cam0, tac0 = cam.copy(), tac.copy()
        done = augment_window(cam, tac, 6, aug, np.random.default_rng(seed))
        seen.add(done.family)
        victim, other = (cam, tac) if done.modality == CAMERA else (tac, cam)
        v0, o0 = (cam0, tac0) if done.modality == CAMERA else (tac0, cam0)
        assert np.array_equal(other, o0)
        assert np.array_equal(victim[:done.onset], v0[:done.onset])
        assert not np.array_equal(victim[done.onset:], v0[done.onset:])
    assert "uniform_noise" not in seen and seen <= set(aug.families)


def test_holdout_is_excluded_and_configurable():
    assert "uniform_noise" not in CorruptionAugment().families
    aug = CorruptionAugment(holdout=parse_holdout("blur,freeze"))
    assert set(aug.families) == set(FAMILIES) - {"blur", "freeze"}
    rng = np.random.default_rng(0)
    for _ in range(60):
        cam, tac = _frames(0), _frames(1, (6, 40, 30))
        assert augment_window(cam, tac, 6, aug, rng).family not in ("blur", "freeze")
    with pytest.raises(DGMLError, match="--corrupt-holdout"):
        parse_holdout("snow")
    with pytest.raises(DGMLError, match="none left"):
        CorruptionAugment(holdout=FAMILIES)
    with pytest.raises(DGMLError, match="--corrupt-augment"):
        CorruptionAugment(p=1.5)
    assert CorruptionAugment.from_options(0.0, "uniform_noise") is None


def test_probability_zero_leaves_window_clean():
    cam, tac = _frames(0), _frames(1, (6, 40, 30))
    done = augment_window(cam, tac, 6, CorruptionAugment(p=0.0), np.random.default_rng(0))
    assert done == Applied() and np.array_equal(cam, _frames(0))


def test_gate_targets_follow_modality_and_onset():
    t, w = gate_targets(Applied(CAMERA, "blackout", 2), 5)
    assert t.tolist() == [0, 0, 0, 0, 0] and w.tolist() == [0, 0, 1, 1, 1]
    t, w = gate_targets(Applied(TACTILE, "blur", 0), 3)
    assert t.tolist() == [1, 1, 1] and w.tolist() == [0.5, 0.5, 0.5]
    t, w = gate_targets(Applied(), 3)
    assert w.sum() == 0


def test_sample_batch_with_corruption_carries_gate_targets():
    from dgml.data import FrameCache, sample_batch

    rng = np.random.default_rng(0)
    cache = FrameCache(("a", "b"), (_frames(0, (30, 20, 30)), _frames(1, (30, 20, 30))),
                       (_frames(2, (30, 40, 30)), _frames(3, (30, 40, 30))),
                       (np.zeros((30, 3)), np.zeros((30, 3))))
    kw = dict(batch=16, length=10, mode="windowed", corruption=CorruptionAugment(p=0.5))
    a, b = sample_batch(cache, rng, **kw), sample_batch(cache, np.random.default_rng(0), **kw)
    c = sample_batch(cache, np.random.default_rng(0), **kw)
    assert a.gate_target.shape == a.gate_weight.shape == (16, 10)
    assert np.array_equal(b.camera, c.camera) and np.array_equal(b.gate_weight, c.gate_weight)
    assert 0 < (b.gate_weight.sum(1) > 0).sum() < 16  # some windows corrupted, not all
    plain = sample_batch(cache, np.random.default_rng(0), batch=4, length=10, mode="windowed")
    assert plain.gate_target is None and plain.gate_weight is None


def test_train_config_and_cli_options(tmp_path):
    pytest.importorskip("torch")
    from dgml.train import TrainConfig
    from eval.pipelines.train_data import train

    cfg = TrainConfig(data=str(tmp_path), out=str(tmp_path / "run"), corrupt_augment=0.5,
                      corrupt_holdout="snow", gate_supervision=0.5)
    with pytest.raises(DGMLError, match="--corrupt-holdout"):
        train(cfg, progress=False)
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_augmented_training_and_corrupted_calibration(tmp_path):
    """A tiny run trains with corruption augmentation and gate supervision (the gate term is in
    the loss: alpha moves), and calibration on clean plus corrupted copies fits twice the rows."""
    pytest.importorskip("torch")
    from eval.pipelines.calibrate import calibrate
    from dgml.checkpoint import load_checkpoint
    from dgml.train import TrainConfig
    from eval.pipelines.train_data import train
    from eval.experiments.gate_check import calibrate_corrupted
    from tests.test_dgml_train import synthetic_dataset

    data = synthetic_dataset(tmp_path / "d", [f"s{i:02d}" for i in range(8)], seed=1,
                             splits={"train": slice(4), "eval_known": slice(4, 6),
                                     "eval_unknown": slice(6, None)})
    m = train(TrainConfig(data=str(data), out=str(tmp_path / "run"), preset="tiny-motion",
                          epochs=1, windows_per_epoch=16, threads=1, corrupt_augment=1.0,
                          gate_supervision=1.0), progress=False)
    assert m["epochs_completed"] == 1
    cfg = load_checkpoint(tmp_path / "run" / "last.pt")["config"]
    assert cfg["corrupt_augment"] == 1.0 and cfg["corrupt_holdout"] == "uniform_noise"
    plain = calibrate(tmp_path / "run" / "last.pt", data, out=tmp_path / "a.pt", progress=False)
    both = calibrate_corrupted(tmp_path / "run" / "last.pt", data, tmp_path / "b.pt")
    rows = lambda r: r["splits"]["eval_known"]["all"]["rows"]  # noqa: E731
    assert rows(both) == 2 * rows(plain)
    assert both["splits"]["eval_unknown"]["all"]["rows"] == plain["splits"]["eval_unknown"]["all"]["rows"]
