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


def _write_video(path: Path, n: int = 8, size_hw: tuple[int, int] = (48, 64), fps: float = 25.0,
                 shift: int = 0) -> np.ndarray:
    """A tiny MJPG .avi of smooth moving gradients (MJPG is lossy: smooth frames decode within a
    few grey levels); returns the (n, H, W, 3) RGB frames written."""
    h, w = size_hw
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    yy, xx = np.mgrid[0:h, 0:w]
    frames = []
    for k in range(n):
        img = np.stack([(xx * 3 + k * 5 + shift) % 256, (yy * 4) % 256, np.full_like(xx, 128)], -1).astype(np.uint8)
        frames.append(img)
        writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    writer.release()
    return np.stack(frames)


def _write_video_grasp(folder: Path, n: int = 8) -> np.ndarray:
    """A GelSight Mini-like grasp folder: two finger videos, a still of the first and a preview."""
    folder.mkdir(parents=True)
    frames = _write_video(folder / "camera_0.avi", n)
    _write_video(folder / "camera_2.avi", n, shift=40)
    cv2.imwrite(str(folder / "camera_0_frame0000.png"), frames[0])  # a numbered still: not the stream
    cv2.imwrite(str(folder / "camera_0_preview_strip.png"), frames[0])
    return frames


def test_video_stream_tactile_only_with_container_rate(tmp_path):
    frames = _write_video_grasp(tmp_path / "src" / "obj" / "g1")
    _write_video_grasp(tmp_path / "src" / "obj" / "g2", n=5)
    opts = FolderOptions(tactile_prefix="camera_0", tactile_mm_per_px=0.058)
    names = import_folders(tmp_path / "src", tmp_path / "ds", opts, progress=False)
    assert names == ["obj__g1", "obj__g2"]
    seq = Dataset.open(tmp_path / "ds").load("obj__g1")
    assert seq.camera is None and seq.tactile.shape == (8, 48, 64)  # not enlarged into 240x320
    assert np.allclose(seq.stamps, np.arange(8) / 25.0)  # the container's 25 fps
    assert seq.meta["rate_hz"] == 25.0 and seq.meta["generator"]["videos"] == {"tactile": "camera_0.avi"}
    assert set(seq.meta["sensor"]) == {"tactile"}
    assert seq.meta["sensor"]["tactile"]["mm_per_px_xy"] == pytest.approx([0.058, 0.058])
    from common.preprocess import to_gray
    assert np.abs(seq.tactile.astype(float) - to_gray(frames).astype(float)).mean() < 3.0
    assert Dataset.open(tmp_path / "ds").load("obj__g2").length == 5
    again = FolderOptions(tactile_prefix="camera_0", rate_hz=10.0)  # --rate-hz overrides the container
    import_folders(tmp_path / "src" / "obj" / "g1", tmp_path / "ds2", again, progress=False)
    assert np.allclose(Dataset.open(tmp_path / "ds2").load("g1").stamps, np.arange(8) / 10.0)


def test_video_and_image_streams_together_and_ambiguity(tmp_path):
    folder = tmp_path / "g"
    _write_video_grasp(folder, n=6)
    for k in range(6):  # a camera of numbered images 0..5 beside the tactile video
        cv2.imwrite(str(folder / f"external_img{k:04d}.png"), np.full((30, 40, 3), 20 * k, np.uint8))
    opts = FolderOptions(camera_prefix="external_img", tactile_prefix="camera_2")
    import_folders(folder, tmp_path / "ds", opts, progress=False)
    seq = Dataset.open(tmp_path / "ds").load("g")
    assert seq.camera.shape == (6, 30, 40) and seq.tactile.shape == (6, 48, 64)
    assert np.allclose(seq.stamps, np.arange(6) / 25.0)
    with pytest.raises(FolderImportError, match=r"prefix 'camera' is ambiguous.*camera_0.*camera_2"):
        import_folders(folder, tmp_path / "ds3", FolderOptions(tactile_prefix="camera"), progress=False)


def test_unreadable_or_truncated_video_is_one_line_naming_the_file(tmp_path, capsys):
    from eval.importers.video import VideoError

    bad = tmp_path / "bad" / "g"
    bad.mkdir(parents=True)
    (bad / "camera_0.avi").write_bytes(b"RIFF not a video at all" * 10)
    with pytest.raises(VideoError, match=r"camera_0.avi: not a readable video"):
        import_folders(bad, tmp_path / "ds", FolderOptions(tactile_prefix="camera_0"), progress=False)
    cut = tmp_path / "cut" / "g"
    cut.mkdir(parents=True)
    _write_video(cut / "camera_0.avi", n=30)
    data = (cut / "camera_0.avi").read_bytes()
    (cut / "camera_0.avi").write_bytes(data[: len(data) // 2])
    with pytest.raises(VideoError, match=r"camera_0.avi: (not a readable video|decoded \d+ of the 30 frames)"):
        import_folders(cut, tmp_path / "ds", FolderOptions(tactile_prefix="camera_0"), progress=False)
    assert main(["import-folder", str(bad), str(tmp_path / "ds"), "--tactile-prefix", "camera_0"]) == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert len(err) == 1 and "camera_0.avi: not a readable video" in err[0]
    assert not (tmp_path / "ds").exists()


def test_health_pass_names_no_camera_and_flag_shares(tmp_path, capsys):
    _write_video_grasp(tmp_path / "src" / "g", n=6)
    assert main(["import-folder", str(tmp_path / "src"), str(tmp_path / "ds"), "--tactile-prefix", "camera_0"]) == 0
    cap = capsys.readouterr()
    line = next(ln for ln in cap.out.splitlines() if ln.startswith("inhand: g: 6 frames"))
    assert "optical_flow no camera" in line
    from eval.importers.health import GraspHealth
    h = GraspHealth("g", 10, None, {"tactile_icp": 0.1}, {"tactile_icp": {"flat_surface": 0.9, "no_measurement": 0.2}})
    warn = h.lines()[1]
    assert warn == ("warning: g: tactile_icp would be lost on 90% of the steps; dominant health flags: "
                    "flat_surface 90%, no_measurement 20%")


def test_slip_on_a_video_tree_without_camera(tmp_path):
    """``inhand slip TREE --tactile-prefix camera_0``: imported on the fly at the videos' rate;
    the camera estimator is left out, the tactile ones are scored."""
    import json

    for rel in ("obj/g1", "obj/g2"):
        _write_video_grasp(tmp_path / "src" / rel, n=6)
    assert main(["slip", str(tmp_path / "src"), "--out", str(tmp_path / "out"), "--tactile-prefix", "camera_0"]) == 0
    report = json.loads((tmp_path / "out" / "slip.json").read_text())
    assert sorted(report["grasps"]) == ["obj__g1", "obj__g2"]
    for g in report["grasps"].values():
        assert g["steps"] == 6 and set(g["estimators"]) == {"tactile_slip", "tactile_markers", "tactile_icp"}
