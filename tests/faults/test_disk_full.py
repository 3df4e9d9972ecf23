"""A full disk (``RLIMIT_FSIZE`` in a child, SIGXFSZ ignored, so writes fail with EFBIG as they
would with ENOSPC): one line, exit 1, the previous result byte-identical, no temporary left."""

from __future__ import annotations

import resource
import signal

import numpy as np
import pytest

from tests.faults.util import cli, dataset, one_error, snapshot


def _limit(nbytes: int):
    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return pre


def _frames(folder, n=6):
    import cv2

    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(folder / f"cam_{i:04d}.png"), rng.integers(0, 256, (48, 64), dtype=np.uint8))
        cv2.imwrite(str(folder / f"gel_{i:04d}.png"), rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))


def _assert_clean_failure(proc, parent, before):
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-2000:])
    line = one_error(proc.stderr)
    assert "too large" in line.lower() or "no space" in line.lower(), line
    assert snapshot(parent) == before
    assert not [p for p in parent.iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.slow
def test_import_folder_disk_full(tmp_path):
    _frames(tmp_path / "src" / "g1")
    args = ["import-folder", str(tmp_path / "src"), str(tmp_path / "out" / "ds"), "--camera-prefix",
            "cam_", "--tactile-prefix", "gel_", "--camera-size", "48x64", "--tactile-size", "48x64"]
    assert cli(*args).returncode == 0
    _frames(tmp_path / "src" / "g2")
    before = snapshot(tmp_path / "out")
    _assert_clean_failure(cli(*args, "--overwrite", preexec=_limit(8192)), tmp_path / "out", before)
    assert cli(*args, "--overwrite").returncode == 0  # the rerun succeeds


@pytest.mark.slow
def test_track_and_export_disk_full(tmp_path):
    ds = dataset(tmp_path / "ds")
    out = tmp_path / "runs"
    track = ["track", "--data", str(ds.root), "--out", str(out / "r"), "--estimators", "tactile_slip",
             "--bag-format", "none"]
    assert cli(*track).returncode == 0
    before = snapshot(out)
    _assert_clean_failure(cli(*track, preexec=_limit(4096)), out, before)
    export = ["export", str(ds.root), "--out", str(out / "e"), "--formats", "tum,csv"]
    assert cli(*export).returncode == 0
    before = snapshot(out)
    _assert_clean_failure(cli(*export, preexec=_limit(600)), out, before)


def test_simulate_disk_full_never_segfaults(tmp_path):
    proc = cli("simulate", "--preset", "small", "--out", str(tmp_path / "out" / "sim"),
               preexec=_limit(200_000))
    _assert_clean_failure(proc, tmp_path / "out", {})


def test_import_bag_disk_full(tmp_path):
    from eval.export_sensors import write_sequence_bag
    from tests.faults.util import tiny

    bag = write_sequence_bag(tmp_path / "rec.bag", tiny("g", length=20), ros=1)
    (tmp_path / "out").mkdir()
    proc = cli("import-bag", str(bag), "--out", str(tmp_path / "out" / "ds"), "--camera-topic",
               "/camera/image_raw", "--tactile-topic", "/tactile/image_raw", "--pose-topic",
               "/gripper/pose", preexec=_limit(4096))
    _assert_clean_failure(proc, tmp_path / "out", {})
