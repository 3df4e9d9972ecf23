"""``gelsight_camera_slip``: import the numbered folders, run every estimator (skips without data).

What is measured (``out/real/camera_slip.json``, README): the markers estimator (rigid motion
of the markers in the contact, which move with the object while it sticks) sees about 2.7x more
in-hand motion in the slipping grasp ``065_50`` than in the stable ``065_40``. The box's flat
face leaves no imprint texture or relief, so the imprint and ICP estimators report themselves
uninformative (health flag down, large covariance) in both grasps. The box slips by rotating
about the grasp axis, which the external camera sees edge-on: out of its image plane. The camera
estimator's planar rigid motion does not separate the grasps (kept as a strict xfail); its
out-of-plane evidence does: the image of the box's face is foreshortened (vertical stretch of
the affine fit of its features) and the motion that the rigid model cannot represent,
accumulated over the keyframes, is clearly larger when it slips.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from estimators.runner import build_classical, run
from eval.importers.folder import FolderOptions, import_folders
from eval.store import Dataset
from tests_real_util import results_dir

# the gripper (static in the external view) hides these 80x120 pixel boxes around the box
GRIPPER_RECTS = [[0, 25, 58, 80], [86, 30, 120, 80]]
KINDS = ("optical_flow", "tactile_slip", "tactile_markers", "tactile_icp")


@lru_cache(maxsize=1)
def _measure(root: str) -> dict:
    out = results_dir() / "camera_slip_dataset"
    names = import_folders(Path(root) / "gelsight_camera_slip", out,
                           FolderOptions(camera_prefix="external_img", tactile_prefix="gelsight_img",
                                         object="object002", camera_size=(80, 120),
                                         tactile_size=(160, 120), fit=False),  # the sizes measured
                           overwrite=True, progress=False)
    ds = Dataset.open(out)
    report = {}
    for name in names:
        seq = ds.load(name)
        sensor = dict(seq.meta["sensor"])
        sensor["camera"] = dict(sensor["camera"], finger_rects=GRIPPER_RECTS)
        for kind in KINDS:
            poses, ms = run(build_classical(kind, sensor), stamps=seq.stamps, camera=seq.camera,
                            tactile=seq.tactile)
            report[f"{name}/{kind}"] = {
                "frames": seq.length, "max_mm": float(np.linalg.norm(poses[:, :2], axis=1).max()),
                "max_deg": float(np.rad2deg(np.abs(poses[:, 2]).max())),
                "healthy": float(np.mean([m.extras["health_ok"] for m in ms])),
                **_out_of_plane(ms)}
    (results_dir() / "camera_slip.json").write_text(json.dumps(report, indent=1))
    return report


def _out_of_plane(ms) -> dict:
    """Largest stretch, and the non-rigid motion (mm) accumulated over keyframes: the largest
    ``nonrigid_mm`` of each keyframe's measurements, summed (a renewal restarts it at zero)."""
    if not ms or "stretch" not in ms[0].extras:   # the camera's (markers report nonrigid_mm too)
        return {}
    per_key: dict[int, float] = {}
    for m in ms:
        per_key[m.i0] = max(per_key.get(m.i0, 0.0), m.extras["nonrigid_mm"])
    return {"max_stretch": max(m.extras["stretch"] for m in ms),
            "out_of_plane_mm": float(sum(per_key.values()))}


@pytest.mark.real
def test_import_and_estimators_run_on_both_grasps(real_data):
    report = _measure(str(real_data))
    for grasp in ("object002_065_40", "object002_065_50"):
        assert report[f"{grasp}/optical_flow"]["frames"] == 21
        for kind in ("optical_flow", "tactile_markers"):
            r = report[f"{grasp}/{kind}"]
            assert r["healthy"] > 0.9 and np.isfinite(r["max_mm"]) and r["max_mm"] < 5.0
        # the flat box face leaves no imprint texture or relief: those estimators say so
        assert report[f"{grasp}/tactile_slip"]["healthy"] < 0.2
        assert report[f"{grasp}/tactile_icp"]["healthy"] < 0.2


def _clearly_more(report: dict, kind: str) -> bool:
    slip, stable = report[f"object002_065_50/{kind}"], report[f"object002_065_40/{kind}"]
    return slip["max_mm"] > 2 * stable["max_mm"] or slip["max_deg"] > 2 * stable["max_deg"] + 1


@pytest.mark.real
def test_markers_see_clearly_more_in_hand_motion_when_slipping(real_data):
    report = _measure(str(real_data))
    assert _clearly_more(report, "tactile_markers")  # measured: 1.58 mm vs 0.59 mm


@pytest.mark.real
def test_camera_sees_clearly_more_out_of_plane_motion_when_slipping(real_data):
    report = _measure(str(real_data))
    slip, stable = report["object002_065_50/optical_flow"], report["object002_065_40/optical_flow"]
    assert slip["out_of_plane_mm"] > 2 * stable["out_of_plane_mm"]  # measured: 4.3 vs 1.1 mm
    # the estimator does not hide what it cannot represent: its covariance grew with it
    assert slip["max_stretch"] > 0.06


@pytest.mark.real
@pytest.mark.xfail(strict=True, reason="measured: the camera planar rigid fit sees 1.58 mm slipping vs "
                                       "1.38 mm stable; the slip is out of the image plane (README)")
def test_camera_planar_motion_is_clearly_more_when_slipping(real_data):
    report = _measure(str(real_data))
    assert _clearly_more(report, "optical_flow")


@pytest.mark.real
@pytest.mark.slow
def test_automatic_occluders_rank_every_slip_above_every_stable_grasp(real_data, tmp_path):
    """Importer defaults (240x320, no finger boxes): the two-motion occluder rule masks the
    static gripper, so optical flow's largest in-hand motion is above every stable grasp's
    in every slipping grasp (measured: slipping 3.83-10.73 mm, stable 1.73-2.48 mm;
    docs/estimators.md "Static occluders (flow)"), healthy on every step."""
    root = real_data / "gelsight_camera_slip"
    names = import_folders(root, tmp_path / "ds", FolderOptions(camera_prefix="external_img",
                                                               tactile_prefix="gelsight_img"),
                           progress=False)
    labels = {f"object002_{r[6]}": 1 - int(r[2]) for r in
              (line.split() for line in (root / "object002_result.dat").read_text().splitlines() if line.strip())}
    ds, motion = Dataset.open(tmp_path / "ds"), {0: [], 1: []}
    for name in names:
        seq = ds.load(name)
        assert "finger_rects" not in seq.meta["sensor"]["camera"] or not seq.meta["sensor"]["camera"]["finger_rects"]
        poses, ms = run(build_classical("optical_flow", seq.meta["sensor"]), stamps=seq.stamps, camera=seq.camera)
        assert np.mean([m.extras["health_ok"] for m in ms]) == 1.0
        motion[labels[Path(name).name]].append(float(np.linalg.norm(poses[:, :2], axis=1).max()))
    assert len(motion[1]) == 5 and len(motion[0]) == 4
    assert min(motion[1]) > max(motion[0])
