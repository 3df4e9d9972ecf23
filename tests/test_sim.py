"""Simulator tests: catalog, motions, frames and ground truth, renderer physics, datasets."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from eval.cli import main
from eval.sim.catalog import SimError, load_catalog, load_specs
from eval.sim.config import MotionConfig, SimConfig, preset
from eval.sim.generate import generate, plan, splits
from eval.sim.geometry import warp_matrix
from eval.sim.motion import long_profile, motion_profile
from eval.sim.scene import _textures, geometries, simulate_sequence
from eval.sim.renderers import make_tactile_renderer
from eval.sim.tactile import ShaderTactileRenderer
from eval.store import Dataset
from eval.validate import validate_dataset
from fusion import se2
from fusion.frames import in_hand_poses, pose_changes

CATALOG = load_catalog()
CFG = preset("paper")
CAM_G, TAC_G = geometries(CFG)
TINY = SimConfig(preset="tiny", objects=["tape_a", "box_a", "wood_block", "can_b"],
                 motion=MotionConfig(counts={"translation": 1, "rotation": 2}, steps=12,
                                     train_counts={"translation": 1, "rotation": 1}))


def _seq(name: str, kind: str, seed: int = 3):
    return simulate_sequence(spec=CATALOG[name], kind=kind, index=0,
                             seed=np.random.SeedSequence(seed), cfg=CFG)


@pytest.fixture(scope="module")
def tape_seq():
    return _seq("tape_a", "combined")


@pytest.fixture(scope="module")
def box_seq():
    return _seq("box_a", "combined")


# -- catalog --------------------------------------------------------------------------------
def test_catalog_has_the_papers_15_objects_11_known():
    assert len(CATALOG) == 15
    assert sum(s.known for s in CATALOG.values()) == 11
    assert {s.tactile.kind for s in CATALOG.values()} >= {"flat", "rings", "knurl", "ridges"}
    assert any(s.small for s in CATALOG.values())


def test_bad_spec_names_file_and_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: thing\noutline: {kind: rect}\nvisual: {kind: plain}\ntactile: {kind: flat}\n")
    with pytest.raises(SimError, match=r"bad\.yaml.*outline"):
        load_specs(bad)
    bad.write_text("name: thing\noutline: {kind: rect, size_mm: [5, 5]}\nvisual: {kind: shiny}\n"
                   "tactile: {kind: flat}\n")
    with pytest.raises(SimError, match=r"field 'visual.kind'"):
        load_specs(bad)


def test_user_objects_extend_the_catalog(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("- name: my_puck\n  known: false\n  outline: {kind: ellipse, size_mm: [50, 50]}\n"
                 "  visual: {kind: print}\n  tactile: {kind: bumps, amplitude_mm: 0.1}\n")
    cat = load_catalog([f])
    assert len(cat) == 16 and not cat["my_puck"].known


# -- motions, frames, ground truth ----------------------------------------------------------
def test_ground_truth_is_pose_changes_of_gripper_poses(tape_seq):
    s = tape_seq
    np.testing.assert_array_equal(s.ground_truth, pose_changes(s.gripper_poses))
    # The renderers' pose q_t = inv(G_t) P_true is the paper's in-hand pose of that ground truth.
    p_true = np.array(s.meta["generator"]["pregrasp_true"])
    q = se2.compose(se2.inverse(s.gripper_poses), p_true[None])
    np.testing.assert_allclose(in_hand_poses(s.ground_truth, gripper0=s.gripper_poses[0],
                                             pregrasp=p_true), q, atol=1e-9)
    assert np.linalg.norm(s.pregrasp_pose[:2] - p_true[:2]) < 15


def test_sequences_are_15hz_about_150_steps_within_paper_range():
    for name, kind in [("tape_a", "translation"), ("cup_a", "rotation"), ("scale", "combined")]:
        for seed in range(3):
            s = _seq(name, kind, seed)
            assert 147 <= s.length <= 153
            np.testing.assert_allclose(np.diff(s.stamps), 1 / 15, atol=1e-9)
            gt = s.ground_truth
            assert np.abs(gt[:, :2]).max() <= 30.0 + 1e-9 and np.abs(gt[:, 2]).max() <= np.deg2rad(40)
            if kind == "translation":
                assert np.abs(gt[:, 2]).max() < 1e-9 and np.abs(gt[:, :2]).max() > 1.0
            if kind == "rotation":
                assert np.abs(gt[:, :2]).max() < 1e-9 and np.abs(gt[:, 2]).max() > 0.05


def test_initial_grasp_offset_differs_every_time():
    offsets = {tuple(np.round(_seq("box_a", "rotation", k).meta["generator"]["grasp_offset"], 6))
               for k in range(4)}
    assert len(offsets) == 4


def test_profiles_have_stick_slip_pauses():
    rng = np.random.default_rng(0)
    dp = motion_profile(rng, "translation", 300, max_trans_mm=30, max_rot_rad=0.7)
    speed = np.linalg.norm(np.diff(dp[:, :2], axis=0), axis=1)
    assert (speed < 1e-6).mean() > 0.1 and speed.max() > 0.05


def test_long_profile_revisits_earlier_contact_regions():
    dp = long_profile(np.random.default_rng(1), 6000, max_trans_mm=20, max_rot_rad=0.5)
    first = dp[:1500]
    later = dp[4500:]
    d = np.linalg.norm(later[:, None, :2] - first[None, ::10, :2], axis=-1).min(axis=1)
    assert (d < 0.5).mean() > 0.5  # most late poses were visited before
    assert np.ptp(dp[:, 0]) > 5


# -- renderer physics -------------------------------------------------------------------------
def _tactile(name: str, noise: float = 0.0) -> ShaderTactileRenderer:
    _, hgt, _ = _textures(CATALOG[name], CFG.camera.texture_res_mm, TAC_G.mm_per_px)
    return ShaderTactileRenderer(geometry=TAC_G, texture=hgt, rng=np.random.default_rng(0),
                                 noise_std=noise)


@pytest.mark.parametrize("d", [(0.6, 0.0), (-0.45, 0.9), (1.2, -0.3)])
def test_translation_shifts_tactile_imprint_by_d_over_mm_per_px(d):
    r = _tactile("tape_a")
    q = np.array([2.0, -1.0, 0.2])
    a = r.render(q=q, shear_mm=np.zeros(2)).astype(np.float32)
    b = r.render(q=se2.compose(np.array([*d, 0.0]), q), shear_mm=np.zeros(2)).astype(np.float32)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F))
    np.testing.assert_allclose([dx, dy], np.array(d) / TAC_G.mm_per_px, atol=0.25)


def test_rotation_turns_tactile_imprint():
    r = _tactile("cup_a")
    q, th = np.array([1.0, 2.0, 0.1]), np.deg2rad(8)
    a = r.render(q=q, shear_mm=np.zeros(2)).astype(np.float32)
    b = r.render(q=se2.compose(np.array([0, 0, th]), q), shear_mm=np.zeros(2)).astype(np.float32)
    c = np.array([(a.shape[1] - 1) / 2, (a.shape[0] - 1) / 2])

    def derotate(angle):  # sample b at the pixel each a-pixel moved to under a rotation by angle
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        m = np.hstack([rot, (c - rot @ c)[:, None]])
        return cv2.warpAffine(b, m, (a.shape[1], a.shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)

    crop = (slice(30, -30), slice(25, -25))
    corr = lambda x: np.corrcoef(a[crop].ravel(), x[crop].ravel())[0, 1]  # noqa: E731
    assert corr(derotate(th)) > 0.95
    assert corr(derotate(th)) > corr(b) + 0.2 and corr(derotate(th)) > corr(derotate(-th)) + 0.2


def test_camera_translation_follows_hand_from_image():
    from eval.sim.camera import CameraRenderer

    vis, _, _ = _textures(CATALOG["box_a"], CFG.camera.texture_res_mm, TAC_G.mm_per_px)
    cam = CameraRenderer(geometry=CAM_G, texture=vis, rng=np.random.default_rng(0), noise_std=0,
                         blur=0, drift=0)
    q, d = np.array([0.0, 0.0, 0.1]), np.array([5.0, -2.5])
    a, b = (cam.render(q=p, q_prev=p, world=np.zeros(3), world_prev=np.zeros(3), t=0.0)
            for p in (q, se2.compose(np.array([*d, 0.0]), q)))
    rows = slice(12, -12)  # leave out the fingers, which do not move
    (du, dv), _ = cv2.phaseCorrelate(a[rows].astype(np.float32), b[rows].astype(np.float32))
    hand = np.array(CAM_G.meta()["hand_from_image"])[:, :2] @ [du, dv]
    np.testing.assert_allclose(hand, d, atol=0.5)


def _grad_energy(frames: np.ndarray) -> float:
    f = frames.astype(np.float32)
    return float(np.mean(np.diff(f, axis=1) ** 2) + np.mean(np.diff(f, axis=2) ** 2))


def test_flat_object_has_much_less_tactile_gradient_energy(tape_seq, box_seq):
    assert _grad_energy(tape_seq.tactile) > 8 * _grad_energy(box_seq.tactile)
    # ...while its printed face gives the camera texture to work with.
    assert _grad_energy(box_seq.camera) > 0.5 * _grad_energy(tape_seq.camera)


def _visible_fraction(name: str) -> float:
    vis, _, _ = _textures(CATALOG[name], CFG.camera.texture_res_mm, TAC_G.mm_per_px)
    m = warp_matrix(vis.image_from_object(), np.zeros(3), CAM_G.hand_from_image())
    alpha = cv2.warpAffine(np.ascontiguousarray(vis.image[..., 1]), m, (CAM_G.width, CAM_G.height),
                           flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    for u0, v0, u1, v1 in CAM_G.finger_rects():
        alpha[v0:v1, u0:u1] = 0
    scale = (CAM_G.plane_distance_mm / CAM_G.focal_px) ** 2
    return float(alpha.sum() * scale / (vis.image[..., 1].sum() * vis.res**2))


def test_large_object_leaves_more_of_the_camera_view_than_a_small_one():
    assert _visible_fraction("mustard_bottle") < 0.6
    assert _visible_fraction("scale") < 0.6
    assert _visible_fraction("wood_block") > 0.95
    assert _visible_fraction("box_a") > 0.9


def test_finger_pixels_identical_in_every_frame(tape_seq):
    rects = tape_seq.meta["sensor"]["camera"]["finger_rects"]
    assert rects
    for u0, v0, u1, v1 in rects:
        patch = tape_seq.camera[:, v0:v1, u0:u1]
        assert (patch == patch[:1]).all()
    assert not (tape_seq.camera == tape_seq.camera[:1]).all()


def test_sensor_meta_schema(tape_seq):
    cam, tac = tape_seq.meta["sensor"]["camera"], tape_seq.meta["sensor"]["tactile"]
    assert (cam["height"], cam["width"]) == tape_seq.camera.shape[1:]
    assert (tac["height"], tac["width"]) == tape_seq.tactile.shape[1:3] and tac["channels"] == 1
    assert {"fx", "fy", "cx", "cy", "plane_distance_mm", "hand_from_image", "finger_rects"} <= set(cam)
    assert {"mm_per_px", "hand_from_image", "markers"} <= set(tac)
    assert np.shape(cam["hand_from_image"]) == (2, 3) and np.shape(tac["hand_from_image"]) == (2, 3)
    assert tape_seq.meta["source"] == "sim" and tape_seq.meta["motion"] == "combined"


def test_three_channels_and_markers_move_with_shear():
    _, hgt, _ = _textures(CATALOG["box_a"], CFG.camera.texture_res_mm, TAC_G.mm_per_px)
    geo = type(TAC_G)(channels=3, markers=True)
    r = make_tactile_renderer("shader", geometry=geo, texture=hgt, rng=np.random.default_rng(0),
                              noise_std=0)
    a = r.render(q=np.zeros(3), shear_mm=np.zeros(2))
    b = r.render(q=np.zeros(3), shear_mm=np.array([0.4, 0.0]))
    assert a.shape == (160, 120, 3) and not np.array_equal(a, b)


@pytest.fixture
def no_taxim(monkeypatch):
    """The optional extra absent (even where it is installed), with no cached simulator."""
    import importlib.util

    from eval.sim import taxim_backend

    find = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in ("taxim", "jax") else find(name, *a))
    monkeypatch.setattr(taxim_backend, "_simulator", taxim_backend._simulator.__wrapped__)


def test_taxim_absent_gives_one_line_error(no_taxim, tmp_path, capsys):
    _, hgt, _ = _textures(CATALOG["box_a"], CFG.camera.texture_res_mm, TAC_G.mm_per_px)
    with pytest.raises(SimError, match=r"inhand\[taxim\].*missing taxim, jax"):
        make_tactile_renderer("taxim", geometry=TAC_G, texture=hgt, rng=np.random.default_rng(0))
    out = tmp_path / "y"
    assert main(["simulate", "--tactile-renderer", "taxim", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "inhand[taxim]" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()  # checked before anything is written


def test_shader_lights_option_leaves_the_default_alone():
    _, hgt, _ = _textures(CATALOG["cup_a"], CFG.camera.texture_res_mm, TAC_G.mm_per_px)
    render = lambda **kw: make_tactile_renderer(  # noqa: E731
        "shader", geometry=TAC_G, texture=hgt, rng=np.random.default_rng(0), noise_std=0,
        **kw).render(q=np.zeros(3), shear_mm=np.zeros(2))
    assert np.array_equal(render(), render(lights="default"))
    gel = render(lights="gelsight")
    assert gel.shape == (160, 120) and not np.array_equal(gel, render())
    with pytest.raises(SimError, match="lights 'sun'"):
        render(lights="sun")


@pytest.mark.real
def test_gelsight_light_constants_are_the_fit_on_the_real_ball_presses(real_data):
    import runpy

    from eval.sim.tactile import GELSIGHT_LIGHTS

    bench = runpy.run_path(str(Path(__file__).resolve().parents[1] / "bench" / "sim_realism.py"))
    fit = bench["_light_fit"](real_data / "gelsight_ball_press")
    assert min(fit["r2_rgb"]) > 0.9  # a linear model of slope explains the real shading
    np.testing.assert_allclose(fit["azimuth_deg_rgb"], GELSIGHT_LIGHTS["azimuth_deg"], atol=0.5)
    np.testing.assert_allclose(fit["gain_per_slope_rgb"], GELSIGHT_LIGHTS["gain_per_slope"], atol=0.5)
    np.testing.assert_allclose(fit["background_rgb"], GELSIGHT_LIGHTS["background_rgb"], atol=0.5)


# -- datasets -----------------------------------------------------------------------------------
def test_paper_plan_and_splits():
    jobs = plan(CFG, CATALOG)
    sp = splits(jobs, CATALOG, long=False)
    small = {n for n, s in CATALOG.items() if s.small}
    assert all(j.kind == "rotation" for j in jobs if j.object in small)
    assert len(jobs) == 12 * 32 + 3 * 10
    assert len(sp["train"]) == 8 * 20 + 3 * 6 and len(sp["eval_unknown"]) == 4 * 32
    assert sorted(sp["train"] + sp["eval"]) == sorted(j.name for j in jobs)
    assert not set(sp["train"]) & set(sp["eval"])


def _arrays(ds: Dataset) -> dict[str, dict[str, np.ndarray]]:
    return {n: ds.load(n).arrays() for n in ds.names}


def test_generate_is_deterministic_valid_and_independent_of_workers(tmp_path):
    a = generate(TINY, tmp_path / "a", seed=5, workers=1)
    b = generate(TINY, tmp_path / "b", seed=5, workers=2)
    c = generate(TINY, tmp_path / "c", seed=6, workers=1)
    assert validate_dataset(tmp_path / "a") == []
    assert a.names == b.names and set(a.manifest["splits"]) == {"train", "eval_known",
                                                                "eval_unknown", "eval"}
    assert a.split("train") and a.split("eval_unknown")
    arr_a, arr_b, arr_c = _arrays(a), _arrays(b), _arrays(c)
    for name in a.names:
        for key, value in arr_a[name].items():
            assert value.tobytes() == arr_b[name][key].tobytes(), (name, key)
    assert not np.array_equal(arr_a[a.names[0]]["camera"], arr_c[a.names[0]]["camera"])
    assert a.attrs["generator"]["config"]["preset"] == "tiny"


def test_cli_simulate_errors_are_one_line(tmp_path, capsys):
    assert main(["simulate", "--preset", "nope", "--out", str(tmp_path / "x")]) == 2  # a bad choice: usage
    assert "'nope' is not one of" in capsys.readouterr().err
    assert main(["simulate", "--tactile-renderer", "magic", "--out", str(tmp_path / "y")]) == 2
    assert "'magic' is not one of" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_simulate_small_then_validate_is_byte_identical(tmp_path):
    out, again = tmp_path / "small", tmp_path / "again"
    assert main(["simulate", "--preset", "small", "--seed", "0", "--out", str(out)]) == 0
    assert main(["validate", str(out)]) == 0
    assert Dataset.open(out).split("train")
    assert main(["simulate", "--preset", "small", "--seed", "0", "--out", str(again), "--workers", "2"]) == 0
    a, b = Dataset.open(out), Dataset.open(again)
    assert a.names == b.names
    for name in a.names:
        arr_b = b.load(name).arrays()
        assert all(v.tobytes() == arr_b[k].tobytes() for k, v in a.load(name).arrays().items()), name


def test_cli_sim_preview_writes_png(tmp_path):
    out = tmp_path / "p.png"
    assert main(["sim-preview", "--object", "wood_block", "--object", "box_a", "--motion", "rotation",
                 "--frames", "3", "--tactile-channels", "3", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["sim-preview", "--object", "nothing", "--out", str(out)]) == 1
    assert main(["sim-preview", "--tactile-renderer", "magic", "--out", str(out)]) == 2
    assert main(["sim-preview", "--shader-lights", "sun", "--out", str(out)]) == 2  # a bad choice: usage
    assert main(["sim-preview", "--object", "cup_a", "--shader-lights", "gelsight", "--frames", "2",
                 "--out", str(out)]) == 0


def test_bench_prints_json_with_a_baseline_ratio(no_taxim, monkeypatch, capsys):
    import json
    import runpy

    bench = Path(__file__).resolve().parents[1] / "bench" / "sim_speed.py"
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")  # restored afterwards
    monkeypatch.setattr(sys, "argv", ["sim_speed.py", "--frames", "20", "--shadow-frames", "0"])
    runpy.run_path(str(bench), run_name="__main__")
    result = json.loads(capsys.readouterr().out)
    assert result["baseline_bare_warp_pairs_per_s"] > 0 and result["tactile_hw"] == [160, 120]
    shader = result["backends"]["shader"]
    assert shader["pairs_per_s"] > 0 and shader["cost_vs_bare_warp"] > 1  # shading costs more than warping
    taxim = result["backends"]["taxim"]
    assert taxim["available"] is False and "inhand[taxim]" in taxim["reason"]


def test_readme_shows_both_backends_small_images():
    root = Path(__file__).resolve().parents[1]
    readme = (root / "docs" / "results.md").read_text()  # the simulator's measurements page
    for name in ("sim_preview.png", "sim_taxim.png"):
        assert f"](images/{name})" in readme
        assert (root / "docs" / "images" / name).stat().st_size < 300_000
    assert "../shared/data/real/gelsight_ball_press" in readme
