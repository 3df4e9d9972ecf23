"""The ``real`` gel profile (eval.sim.gel) against the statistics it was fitted to; the default
renderer untouched; the gel statistics (eval.sim.realism) on frames with known answers.
Real-data checks skip without ``../shared/data/real``."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from estimators.depth import sphere_cap
from eval.cli import main
from eval.sim import gel, gel_fit, realism
from eval.sim.catalog import SimError, load_catalog
from eval.sim.config import MotionConfig, TactileConfig, preset
from eval.sim.geometry import TactileGeometry
from eval.sim.scene import _textures, simulate_sequence
from eval.sim.renderers import make_tactile_renderer

F = realism.REAL_MM_PER_PX["gelsight_ball_press"] / realism.SCALE_MM
# three labelled presses of gelsight_ball_press (centre px, radius px at 480x640), at SCALE_MM
PRESSES = [((94, 126), ((u + 0.5) * F - 0.5, (v + 0.5) * F - 0.5), r * F)
           for u, v, r in ((299, 220, 63), (332, 134, 61), (102, 100, 65))]
#: tolerance per statistic: relative for magnitudes, absolute for spectrum slopes
TOL = {"spectrum_slope": ("abs", 0.6), "temporal_spectrum_slope": ("abs", 0.6),
       "imprint_radius_ratio": ("rel", 0.1), "contrast_per_slope": ("rel", 0.3)}


def _within(name: str, got: float, want: float) -> bool:
    kind, tol = TOL.get(name, ("rel", 0.2))
    return abs(got - want) <= (tol if kind == "abs" else tol * abs(want))


def test_real_profile_statistics_match_the_fitted_targets():
    stats = {k: float(np.median(v)) for k, v in realism.sim_statistics("real", PRESSES).items()}
    off = {k: (round(stats[k], 3), want) for k, want in gel.REAL_TARGETS.items()
           if not _within(k, stats[k], want)}
    assert not off, off


def test_default_renderer_is_an_order_of_magnitude_easier_than_real_gel():
    stats = {k: float(np.median(v)) for k, v in realism.sim_statistics("default", PRESSES).items()}
    assert stats["contrast_per_slope"] > 8 * gel.REAL_TARGETS["contrast_per_slope"]
    assert stats["spectrum_slope"] > -0.5  # white noise; real gels: strongly correlated (-3)


def test_gel_default_leaves_the_default_renderer_byte_identical():
    _, hgt, _ = _textures(load_catalog()["tape_a"], 0.6, 0.15)
    geo = TactileGeometry(markers=True)

    def render(**kw):
        return make_tactile_renderer(
            "shader", geometry=geo, texture=hgt, rng=np.random.default_rng(3), **kw).render(
            q=np.array([0.5, -0.3, 0.1]), shear_mm=np.array([0.2, 0.1]))

    assert render().tobytes() == render(gel="default").tobytes()
    assert not np.array_equal(render(), render(gel="real"))
    assert "gel" not in TactileConfig().renderer_options()  # the default renderer never sees it


def test_profile_selection_errors():
    with pytest.raises(SimError, match="gel profile 'moon'"):
        gel.profile("moon")
    with pytest.raises(ValidationError):
        TactileConfig(gel="moon")
    with pytest.raises(SimError, match="only the shader"):
        make_tactile_renderer("taxim", geometry=TactileGeometry(), texture=None, rng=None, gel="real")
    with pytest.raises(SimError, match="unknown field"):
        gel.REAL.replace(shine=1.0)


def test_simulated_grasp_with_the_real_gel(tmp_path):
    cfg = preset("small", gel="real", markers=True).model_copy(update={"motion": MotionConfig(steps=6)})
    seq = simulate_sequence(spec=load_catalog()["tape_a"], kind="combined", index=0,
                            seed=np.random.SeedSequence(0), cfg=cfg)
    assert seq.meta["generator"]["renderer"] == "shader/real"
    assert seq.tactile.shape[1:] == (160, 120) and seq.tactile.dtype == np.uint8
    frame = seq.tactile[0].astype(np.float32)
    assert realism.markers(frame)["marker_spacing_mm"] == pytest.approx(gel.REAL.marker_spacing_mm, rel=0.1)
    # the profile's own noise (not TactileConfig's 2.0) unless noise_std is set
    assert cfg.tactile.renderer_options()["profile_noise"]
    assert not preset("small", gel="real", noise_std=1.0).tactile.renderer_options()["profile_noise"]
    assert main(["simulate", "--gel", "moon", "--out", str(tmp_path / "x")]) == 2
    assert main(["simulate", "--gel", "real", "--tactile-renderer", "taxim", "--out", str(tmp_path / "y")]) == 2


def test_fit_recovers_a_known_gain_and_vignette():
    truth = gel.REAL.replace(gain=0.5, vignette=0.4)
    stats = {k: float(np.median(v)) for k, v in realism.sim_statistics(truth, PRESSES[:1]).items()}
    targets = {k: stats[k] for k in ("contrast_per_slope", "corner_falloff")}
    fitted, _ = gel_fit.fit_profile(targets, PRESSES[:1], rounds=2)
    assert fitted.gain == pytest.approx(0.5, rel=0.05) and fitted.vignette == pytest.approx(0.4, rel=0.05)


# -- the statistics themselves, on frames with known answers -------------------------------------
def test_statistics_on_synthetic_frames():
    rng = np.random.default_rng(0)
    white = 100 + 3.0 * rng.standard_normal((96, 128)).astype(np.float32)
    n = realism.spatial_noise(white)
    assert abs(n["spectrum_slope"]) < 0.3
    assert realism.temporal_noise([white, 100 + 3.0 * rng.standard_normal((96, 128))])["temporal_std"] == pytest.approx(3.0, rel=0.1)
    ys, xs = np.mgrid[0:96, 0:128]
    r2 = (((xs - 63.5) / 64) ** 2 + ((ys - 47.5) / 48) ** 2) / 2
    assert realism.vignetting(150 * (1 - 0.3 * r2))["corner_falloff"] == pytest.approx(0.3, abs=0.03)
    dots = np.full((96, 128), 140, np.float32)
    for y in range(6, 96, 12):
        for x in range(6, 128, 12):
            cv2.circle(dots, (x, y), 3, 80.0, -1)
    m = realism.markers(dots + rng.standard_normal(dots.shape).astype(np.float32))
    assert m["marker_spacing_mm"] == pytest.approx(12 * realism.SCALE_MM, rel=0.05)
    assert m["marker_contrast"] == pytest.approx(60, abs=6)
    assert m["marker_density_per_cm2"] == pytest.approx(1 / (12 * realism.SCALE_MM / 10) ** 2, rel=0.1)


def test_ball_press_contrast_per_slope_of_a_linear_shader():
    """I = bg - 20 gx on the cap: the fit returns 20 per unit slope."""
    shape, centre, radius = PRESSES[0]
    _, gx, _, _ = sphere_cap(shape, centre, radius, ball_radius_mm=2.0, mm_per_px=realism.SCALE_MM)
    bg = np.full(shape, 120.0, np.float32)
    rec = realism.ball_press(bg - 20 * gx.astype(np.float32), bg, centre, radius)
    assert rec["contrast_per_slope"] == pytest.approx(20, rel=0.02) and rec["fit_r2"] > 0.99


@pytest.mark.real
def test_real_targets_are_the_medians_measured_on_the_real_samples(real_data):
    stats, presses = realism.real_statistics(real_data)
    assert len(presses) == 8
    for k, want in gel.REAL_TARGETS.items():
        assert realism.summary(stats[k])["sensor_median"] == pytest.approx(want, rel=0.02, abs=0.01), k


@pytest.mark.real
@pytest.mark.slow
def test_estimator_signals_on_the_real_gel_fall_inside_the_real_range(real_data):
    """Done-when of issue 16 item 5, on a small sample: the real profile in the real sensors'
    window against the GelSight Mini and camera_slip contact frames (bench: all of them)."""
    from eval.sim import realism_signals as sig

    real = [(n, f, m, None) for n, f, m in sig.real_sequences(real_data, mini_frames=20)]
    sims = sig.sim_sequences("real", objects=["tape_a", "box_a", "can_b"], steps=12, markers=True,
                             height=120, width=160, mm_per_px=0.16)
    report = sig.collect({"real_markers": real,
                          "sim_real_markers": [(n, s.tactile, s.meta["sensor"], s.ground_truth) for n, s in sims]})
    vs = sig.compare(report)["sim_real_markers"]
    for kind, key in (("tactile_icp", "relief_mm"), ("tactile_markers", "markers_per_cm2"),
                      ("tactile_markers", "std_x_mm"), ("tactile_markers", "inlier_share")):
        assert vs[kind][key]["inside"], (kind, key, vs[kind][key])
    assert 0.7 < vs["tactile_slip"]["texture_snr"]["ratio"] < 1.4  # not an order of magnitude off
    for kind in ("tactile_slip", "tactile_icp", "tactile_markers"):
        assert vs[kind]["health_ok"]["inside"], kind
