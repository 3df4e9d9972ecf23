"""Bounds: small inputs never ask for huge allocations; each bound is named and overridable."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from common.bounds import BOUNDS, exceeded, limit, table
from eval.bounds import BoundError, check_image_file, image_size
from eval.cli import main
from eval.importers.mapping import MappingError, mapping_from_dict
from eval.importers.rosbag_sync import check_stamps


def _png_header(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk
            + struct.pack(">I", zlib.crc32(chunk)) + b"\x00" * 16)


def test_every_bound_documented_and_overridable(monkeypatch):
    for b in BOUNDS.values():
        assert b.why and b.unit and b.env.startswith("INHAND_")
        monkeypatch.setenv(b.env, "7")
        assert limit(b.name) == 7
        monkeypatch.delenv(b.env)
        assert limit(b.name) == b.default
    assert "max_image_pixels" in table()
    monkeypatch.setenv("INHAND_MAX_STEPS", "lots")
    with pytest.raises(ValueError, match="INHAND_MAX_STEPS"):
        limit("max_steps")
    assert exceeded("max_rate_hz", float("nan"), field="r")  # NaN never passes


def test_decompression_bomb_png_refused_before_decoding(tmp_path, capsys):
    """A 57-byte PNG header claiming 30000x30000 (the issue's case) is refused from its header."""
    grasp = tmp_path / "src" / "g"
    grasp.mkdir(parents=True)
    for i in range(2):
        (grasp / f"cam_{i:03d}.png").write_bytes(_png_header(30000, 30000))
    assert image_size(_png_header(30000, 30000)) == (30000, 30000)
    with pytest.raises(BoundError, match="max_image_pixels"):
        check_image_file(grasp / "cam_000.png")
    assert main(["import-folder", str(tmp_path / "src"), str(tmp_path / "ds"), "--camera-prefix", "cam_"]) == 1
    assert "max_image_pixels" in capsys.readouterr().err and not (tmp_path / "ds").exists()


def test_jpeg_header_size_read():
    import cv2

    ok, buf = cv2.imencode(".jpg", np.zeros((37, 53, 3), np.uint8))
    assert ok and image_size(buf.tobytes()) == (53, 37)


def test_one_early_stamp_among_epoch_stamps_refused():
    """One header stamp of 1 s among epoch stamps made resampling try 190 GiB."""
    stamps = np.r_[1.0, 1.7e9 + np.arange(20) / 30.0]
    with pytest.raises(BoundError, match="max_stamp_gap_s"):
        check_stamps(stamps - stamps[0], 15.0, where="camera")
    with pytest.raises(BoundError, match="max_steps"):
        check_stamps(np.arange(0, 20000.0, 50.0), 15.0, where="camera")  # 20000 s at 15 Hz
    check_stamps(np.arange(30) / 30.0, 15.0, where="camera")  # ordinary stamps pass


@pytest.mark.parametrize("field, value", [("rate_hz", 1e9), ("camera_size", [100000, 100000]),
                                          ("tactile_size", [5000, 10]), ("rate_hz", float("nan"))])
def test_mapping_rates_and_sizes_bounded(field, value):
    with pytest.raises(MappingError, match=field):
        mapping_from_dict({field: value}, where="m.yaml")


def test_simulator_config_bounded():
    from pydantic import ValidationError

    from eval.sim.config import CameraConfig, MotionConfig

    for bad in ({"rate_hz": 1e9}, {"steps": 10**9}, {"rate_hz": float("nan")}):
        with pytest.raises(ValidationError):
            MotionConfig(**bad)
    with pytest.raises(ValidationError, match="max_image_side"):
        CameraConfig(height=100000)


def test_folder_import_rate_and_size_bounded(tmp_path, capsys):
    (tmp_path / "g").mkdir()
    assert main(["import-folder", str(tmp_path / "g"), str(tmp_path / "ds"), "--camera-prefix", "c",
                 "--rate-hz", "1e9"]) == 1
    assert "max_rate_hz" in capsys.readouterr().err
    assert main(["import-folder", str(tmp_path / "g"), str(tmp_path / "ds"), "--camera-prefix", "c",
                 "--camera-size", "100000x100000"]) == 1
    assert "max_image_side" in capsys.readouterr().err


def test_bag_with_one_early_stamp_is_one_line(tmp_path, capsys):
    """The issue's case end to end: resampling would have allocated ~190 GiB."""
    from eval.export_sensors import write_sequence_bag
    from tests.faults.util import tiny

    seq = tiny("g", length=8)
    odd = type(seq)(**{**seq.__dict__, "stamps": np.r_[0.0, 1.7e9 + np.arange(7) / 15.0]})
    bag = write_sequence_bag(tmp_path / "odd.bag", odd, ros=1, start_ns=1_000_000_000)  # 1 s, then epoch
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "ds"), "--camera-topic", "/camera/image_raw",
                 "--tactile-topic", "/tactile/image_raw", "--pose-topic", "/gripper/pose"]) == 1
    assert "max_stamp_gap_s" in capsys.readouterr().err and not (tmp_path / "ds").exists()


def test_upscaled_tiny_frames_bounded(tmp_path, monkeypatch):
    from eval.importers.folder import FolderOptions, import_folders

    import cv2

    (tmp_path / "g").mkdir()
    for i in range(4):
        cv2.imwrite(str(tmp_path / "g" / f"c_{i}.png"), np.full((2, 2), i, np.uint8))
    monkeypatch.setenv("INHAND_MAX_STREAM_BYTES", "10000")
    opts = FolderOptions(camera_prefix="c_", camera_size=(100, 100), fit=False)
    with pytest.raises(BoundError, match="max_stream_bytes"):
        import_folders(tmp_path / "g", tmp_path / "ds", opts, progress=False)


@pytest.mark.parametrize("argv,option,bound", [
    (["--batch-size", "1000000000"], "--batch-size 1000000000", "max_batch_size"),
    (["--window", "1000000000"], "--window 1000000000", "max_sample_steps"),
    (["--seq-len", "1000000000"], "--seq-len 1000000000", "max_sample_steps"),
    (["--batch-size", "1000", "--window", "100"], "--batch-size 1000 x --window 100", "max_batch_frames"),
    (["--mode", "paper", "--batch-size", "100"], "--batch-size 100 x --seq-len 150", "max_batch_frames"),
], ids=["batch", "window", "seq_len", "windowed_product", "paper_product"])
def test_training_sizes_are_refused_before_any_allocation(argv, option, bound, tmp_path, monkeypatch,
                                                          capsys):
    """The issue's ``train --batch-size 1000000000``: one line naming the option and the bound,
    exit 1, before the dataset is even opened (it does not exist here) and nothing written."""
    from eval.pipelines import train_data

    monkeypatch.setattr(train_data, "load_split", lambda *a, **k: pytest.fail("data loaded"))
    out = tmp_path / "run"
    assert main(["train", str(tmp_path / "no-data"), "--out", str(out), *argv]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"inhand: error: {option}: ")
    assert f"exceeds the bound {bound} = " in err[0] and BOUNDS[bound].env in err[0]
    assert not out.exists() and not any(tmp_path.iterdir())


def test_training_size_bounds_can_be_raised(monkeypatch):
    from eval.bounds import check_training_sizes

    sizes = dict(batch_size=8, window=20, seq_len=150, mode="paper")
    check_training_sizes(**sizes)  # the defaults pass
    with pytest.raises(BoundError, match="max_batch_frames"):
        check_training_sizes(**{**sizes, "batch_size": 64})
    monkeypatch.setenv("INHAND_MAX_BATCH_FRAMES", "10000")
    check_training_sizes(**{**sizes, "batch_size": 64})
    check_training_sizes(**{**sizes, "batch_size": 64, "mode": "windowed"})  # 64 x 20
