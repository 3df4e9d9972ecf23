"""The optional ``taxim`` tactile backend against the ``shader`` backend on the same contacts.

Building the Taxim simulator and compiling its renderer takes about 10-20 s on this CPU, so one
renderer per channel count is shared by the whole module (batch size 4, one compilation).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from eval.sim.catalog import load_catalog
from eval.sim.config import MotionConfig, SimConfig, TactileConfig, preset
from eval.sim.generate import generate
from eval.sim.scene import _textures, geometries
from eval.sim.renderers import make_tactile_renderer
from eval.validate import validate_dataset
from fusion import se2

pytest.importorskip("taxim")
pytest.importorskip("jax")

CATALOG = load_catalog()
CFG = preset("paper")
_, TAC_G = geometries(CFG)
Q = np.array([2.0, -1.0, 0.2])


def _renderer(backend: str, name: str, *, channels: int = 1, markers: bool = False, noise: float = 0.0):
    _, hgt, _ = _textures(CATALOG[name], CFG.camera.texture_res_mm, TAC_G.mm_per_px)
    geo = type(TAC_G)(channels=channels, markers=markers)
    extra = {"batch_size": 4} if backend == "taxim" else {}
    return make_tactile_renderer(backend, geometry=geo, texture=hgt, rng=np.random.default_rng(0),
                                 noise_std=noise, **extra)


def _grad_mag(img: np.ndarray) -> np.ndarray:
    f = img.astype(np.float32)
    return cv2.GaussianBlur(np.hypot(cv2.Sobel(f, cv2.CV_32F, 1, 0), cv2.Sobel(f, cv2.CV_32F, 0, 1)),
                            (0, 0), 1.5)


CROP = (slice(40, -40), slice(30, -30))  # inside Taxim's contact at the default press depth


@pytest.mark.parametrize("name", ["tape_a", "wrench"])
def test_both_backends_respond_to_the_same_contact(name):
    """The same imprint: gradient magnitudes correlate, far above the imprint 2.5 mm away."""
    sh, tx = _renderer("shader", name), _renderer("taxim", name)
    a = tx.render(q=Q, shear_mm=np.zeros(2))
    assert a.shape == (160, 120) and a.dtype == np.uint8
    b = sh.render(q=Q, shear_mm=np.zeros(2))
    moved = sh.render(q=se2.compose(np.array([2.1, 1.3, 0.0]), Q), shear_mm=np.zeros(2))
    corr = lambda x, y: np.corrcoef(_grad_mag(x)[CROP].ravel(), _grad_mag(y)[CROP].ravel())[0, 1]  # noqa: E731
    assert corr(a, b) > 0.35
    assert corr(a, b) > corr(a, moved) + 0.25


@pytest.mark.parametrize("d", [(0.6, 0.0), (-0.45, 0.9)])
def test_taxim_translation_shifts_imprint_by_d_over_mm_per_px(d):
    r = _renderer("taxim", "wrench")
    frames = r.render_batch(q=np.stack([Q, se2.compose(np.array([*d, 0.0]), Q)]), shear_mm=np.zeros((2, 2)))
    a, b = (f[CROP].astype(np.float32) for f in frames)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F))
    np.testing.assert_allclose([dx, dy], np.array(d) / TAC_G.mm_per_px, atol=0.35)


def test_taxim_flat_object_has_much_less_gradient_energy():
    tape, box = _renderer("taxim", "tape_a"), _renderer("taxim", "box_a")
    energy = lambda img: float(np.mean(_grad_mag(img)[CROP] ** 2))  # noqa: E731
    assert energy(tape.render(q=Q, shear_mm=np.zeros(2))) > 8 * energy(box.render(q=Q, shear_mm=np.zeros(2)))


def test_taxim_batches_are_padded_and_match_single_frames():
    r = _renderer("taxim", "cup_a", channels=3)
    qs = Q + np.linspace(0, 1, 5)[:, None] * np.array([1.0, 0.5, 0.05])
    batch = r.render_batch(q=qs, shear_mm=np.zeros((5, 2)))  # 5 frames = 2 batches of 4, padded
    assert batch.shape == (5, 160, 120, 3)
    single = r.render(q=qs[4], shear_mm=np.zeros(2))
    assert np.abs(batch[4].astype(int) - single).max() <= 1  # float re-association only
    assert not np.array_equal(batch[0], batch[4])


def test_taxim_markers_move_with_shear():
    r = _renderer("taxim", "box_a", markers=True)
    a, b = r.render_batch(q=np.stack([Q, Q]), shear_mm=np.array([[0.0, 0.0], [0.45, 0.0]]))
    assert not np.array_equal(a, b)
    centroid = lambda img: np.argwhere(img < 60).mean(axis=0)  # noqa: E731  (rows, cols) of the dots
    np.testing.assert_allclose(centroid(b) - centroid(a), [0.0, 0.45 / TAC_G.mm_per_px], atol=0.3)


def test_simulate_with_taxim_is_deterministic_and_valid(tmp_path):
    tiny = SimConfig(preset="tiny", objects=["wood_block"], tactile=TactileConfig(renderer="taxim", taxim_batch=4),
                     motion=MotionConfig(counts={"rotation": 1}, steps=6, train_counts={}))
    a = generate(tiny, tmp_path / "a", seed=2)
    b = generate(tiny, tmp_path / "b", seed=2)
    assert validate_dataset(tmp_path / "a") == []
    sa, sb = a.load(a.names[0]), b.load(b.names[0])
    assert sa.meta["generator"]["renderer"] == "taxim" and sa.tactile.shape[1:] == (160, 120)
    assert sa.tactile.tobytes() == sb.tactile.tobytes()


@pytest.mark.parametrize("name", ["wrench", "cup_a"])
def test_shader_gelsight_lights_match_taxims_calibration_per_colour(name):
    """The shader's lights fitted on the real sensor's ball presses (``lights="gelsight"``) give
    the same colour per slope direction as Taxim's calibrated lookup: per channel, the fine
    structure (high-pass) of the two images correlates strongly."""
    _, hgt, _ = _textures(CATALOG[name], CFG.camera.texture_res_mm, TAC_G.mm_per_px)
    geo = type(TAC_G)(channels=3)
    tx = _renderer("taxim", name, channels=3).render(q=Q, shear_mm=np.zeros(2)).astype(np.float32)
    sh = make_tactile_renderer("shader", geometry=geo, texture=hgt, rng=np.random.default_rng(0),
                               noise_std=0, lights="gelsight").render(q=Q, shear_mm=np.zeros(2))
    high = lambda a: (a - cv2.GaussianBlur(a, (0, 0), 6))[CROP].ravel()  # noqa: E731
    for k in range(3):
        assert np.corrcoef(high(tx[..., k]), high(sh[..., k].astype(np.float32)))[0, 1] > 0.85
