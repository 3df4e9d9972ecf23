"""The numbered-frames-in-folders importer and its ``import-folder`` command."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from eval.cli import main
from eval.importers.folder import FolderImportError, FolderOptions, import_folders
from eval.store import Dataset


def _write_grasp(folder: Path, n: int = 5, first: int = 100, *, skip: int | None = None) -> None:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(first)
    for k in range(first, first + n):
        cv2.imwrite(str(folder / f"external_imgw1_s09_{k:08d}.jpg"), rng.integers(0, 255, (48, 64, 3), np.uint8))
        if k != skip:
            cv2.imwrite(str(folder / f"gelsight_imgw1_s09_{k:08d}.png"), rng.integers(0, 255, (60, 40, 3), np.uint8))
        cv2.imwrite(str(folder / f"gelsight_lab_imgw1_s09_{k:08d}.png"), np.zeros((60, 40, 3), np.uint8))


OPTS = FolderOptions(camera_prefix="external_img", tactile_prefix="gelsight_img", rate_hz=30.0)


def test_imports_each_grasp_folder_with_schema_and_stamps(tmp_path):
    _write_grasp(tmp_path / "src" / "grasp_a")
    _write_grasp(tmp_path / "src" / "grasp_b", first=7)
    names = import_folders(tmp_path / "src", tmp_path / "ds", OPTS, progress=False)
    assert names == ["grasp_a", "grasp_b"]
    ds = Dataset.open(tmp_path / "ds")
    seq = ds.load("grasp_b")
    assert seq.camera.shape == (5, 48, 64) and seq.tactile.shape == (5, 60, 40)  # fitted, not enlarged
    assert np.allclose(seq.stamps, np.arange(5) / 30.0)
    sensor = seq.meta["sensor"]
    assert sensor["camera"]["height"] == 48 and len(sensor["tactile"]["hand_from_image"]) == 2
    # centred geometry: the image centre maps to the hand origin
    a = np.asarray(sensor["tactile"]["hand_from_image"])
    assert np.allclose(a @ [19.5, 29.5, 1.0], 0.0)
    assert seq.meta["source"] == "folder" and seq.meta["generator"]["first_frame"] == 7


def test_missing_frame_and_ambiguous_prefix_are_named(tmp_path):
    _write_grasp(tmp_path / "g", skip=102)
    with pytest.raises(FolderImportError, match=r"stream tactile .* lacks frame\(s\) \[102\]"):
        import_folders(tmp_path / "g", tmp_path / "ds", OPTS, progress=False)
    ambiguous = FolderOptions(camera_prefix="external_img", tactile_prefix="gelsight")
    with pytest.raises(FolderImportError, match="ambiguous"):
        import_folders(tmp_path / "g", tmp_path / "ds", ambiguous, progress=False)
    assert not (tmp_path / "ds").exists()  # nothing half-written


def test_cli_import_folder_smoke(tmp_path, capsys):
    _write_grasp(tmp_path / "g")
    out = tmp_path / "ds"
    rc = main(["import-folder", str(tmp_path / "g"), str(out), "--camera-prefix", "external_img",
               "--tactile-prefix", "gelsight_lab_img", "--tactile-channels", "3", "--camera-size", "40x60"])
    assert rc == 0 and "imported 1 sequence" in capsys.readouterr().out
    seq = Dataset.open(out).load("g")
    assert seq.camera.shape == (5, 40, 53) and seq.tactile.shape == (5, 60, 40, 3)  # aspect kept
    assert main(["validate", str(out)]) == 0
    assert main(["import-folder", str(tmp_path / "g"), str(out), "--camera-prefix", "external_img"]) == 1
    assert main(["import-folder", str(tmp_path / "g"), str(tmp_path / "x"), "--camera-prefix", "nope"]) == 1
    assert main(["import-folder", str(tmp_path / "g"), str(tmp_path / "y"), "--camera-prefix",
                 "external_img", "--camera-size", "80by120"]) == 1


def test_sensor_yaml_is_used_and_bad_yaml_is_named(tmp_path):
    _write_grasp(tmp_path / "g")
    good = tmp_path / "sensor.yaml"
    good.write_text("camera:\n  height: 80\n  width: 120\n  hand_from_image: [[0.5, 0, -30], [0, 0.5, -20]]\n"
                    "  finger_rects: [[0, 0, 10, 80]]\n")
    assert main(["import-folder", str(tmp_path / "g"), str(tmp_path / "ds"), "--camera-prefix",
                 "external_img", "--sensor", str(good)]) == 0
    sensor = Dataset.open(tmp_path / "ds").load("g").meta["sensor"]
    assert sensor["camera"]["finger_rects"] == [[0, 0, 10, 80]] and "tactile" not in sensor
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera:\n  height: 80\n")
    with pytest.raises(FolderImportError, match=r"bad.yaml: field camera.hand_from_image missing"):
        from eval.importers.folder import load_sensor_yaml
        load_sensor_yaml(bad)


def test_tree_walk_names_from_relative_paths_and_clashes(tmp_path):
    """A tree of objects and grasps, one command; equal leaf names under different objects and
    paths that sanitise to the same name still give distinct, safe sequence names."""
    for rel in ("obj_a/g1", "obj_b/g1", "obj_b/deeper/g2", "x y/g", "x_y/g", ".hidden/g"):
        _write_grasp(tmp_path / "src" / rel)
    names = import_folders(tmp_path / "src", tmp_path / "ds", OPTS, progress=False)
    assert names[:3] == ["obj_a__g1", "obj_b__deeper__g2", "obj_b__g1"]
    assert len(names) == 5 and len(set(names)) == 5  # .hidden is skipped
    clash = [n for n in names if n.startswith("x_y__g")]
    assert len(clash) == 2 and all(len(n) == len("x_y__g-") + 8 for n in clash)
    assert Dataset.open(tmp_path / "ds").names == names


def test_aspect_kept_and_mm_per_px_per_axis(tmp_path):
    _write_grasp(tmp_path / "g", n=3)
    opts = FolderOptions(camera_prefix="external_img", tactile_prefix="gelsight_img",
                         camera_size=(80, 120), tactile_size=(160, 120), tactile_mm_per_px=0.03)
    import_folders(tmp_path / "g", tmp_path / "ds", opts, progress=False)
    seq = Dataset.open(tmp_path / "ds").load("g")
    assert seq.camera.shape[1:] == (48, 64)  # 48x64 fits 80x120 already: unchanged
    assert seq.tactile.shape[1:] == (60, 40)
    sx, sy = seq.meta["sensor"]["tactile"]["mm_per_px_xy"]
    assert sx == pytest.approx(0.03) and sy == pytest.approx(0.03)
    squashed = FolderOptions(camera_prefix="external_img", camera_size=(24, 48), fit=False)
    import_folders(tmp_path / "g", tmp_path / "ds2", squashed, progress=False)
    cam = Dataset.open(tmp_path / "ds2").load("g").meta["sensor"]["camera"]
    assert cam["mm_per_px_xy"] == pytest.approx([0.25 * 64 / 48, 0.25 * 48 / 24])


def test_health_pass_printed_after_import(tmp_path, capsys):
    _write_grasp(tmp_path / "src" / "g", n=6)
    assert main(["import-folder", str(tmp_path / "src"), str(tmp_path / "ds"), "--camera-prefix",
                 "external_img", "--tactile-prefix", "gelsight_img"]) == 0
    cap = capsys.readouterr()
    line = next(ln for ln in (cap.out + cap.err).splitlines() if ln.startswith("inhand: g: 6 frames"))
    assert "optical_flow" in line and "tactile_slip" in line
    # random frames: the imprint estimator cannot be healthy on most steps, and says so
    assert "warning: g:" in cap.err


@pytest.mark.real
def test_real_camera_slip_tree_one_command(real_data, tmp_path):
    root = real_data / "gelsight_camera_slip"
    if not root.is_dir():
        pytest.skip("gelsight_camera_slip absent")
    opts = FolderOptions(camera_prefix="external_img", tactile_prefix="gelsight_img")
    names = import_folders(root, tmp_path / "ds", opts, progress=False)
    assert len(names) == 9 and len(set(names)) == 9 and "object002_065_50" in names
    seq = Dataset.open(tmp_path / "ds").load("object002_065_50")
    assert seq.camera.shape[1:] == (240, 320) and seq.tactile.shape[1:] == (240, 320)  # 480x640 / 2
    assert seq.meta["sensor"]["tactile"]["mm_per_px_xy"] == pytest.approx([0.059, 0.059])
