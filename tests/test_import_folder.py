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
    assert seq.camera.shape == (5, 80, 120) and seq.tactile.shape == (5, 160, 120)
    assert np.allclose(seq.stamps, np.arange(5) / 30.0)
    sensor = seq.meta["sensor"]
    assert sensor["camera"]["height"] == 80 and len(sensor["tactile"]["hand_from_image"]) == 2
    # centred geometry: the image centre maps to the hand origin
    a = np.asarray(sensor["tactile"]["hand_from_image"])
    assert np.allclose(a @ [59.5, 79.5, 1.0], 0.0)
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
    assert seq.camera.shape == (5, 40, 60) and seq.tactile.shape == (5, 160, 120, 3)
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
