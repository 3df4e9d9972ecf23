"""Tactile slip on the real GelSight Mini videos (skips without data).

``..._wiggle``: the screwdriver's imprint rotates back and forth by tens of degrees without
slipping; the imprint estimator must follow it, with opposite signs on the two facing fingers
(one gel sees the other's rotation mirrored). ``..._slip``: reported, see the README. Plots and
JSON go to ``out/real/``.

``inhand slip`` on the 9 ``gelsight_camera_slip`` grasps (4 stable, 5 slip), default settings
(the shipped DGML beside the classical estimators) and classical only, the tree imported on
the fly; labels from ``object002_result.dat`` (docs/slip.md).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimators.runner import build_classical, run
from eval.cli import main
from tests_real_util import mini_sensor, read_video, results_dir

WIGGLE = "screw_driver_blue_gray_exp_num_1_wiggle"
SLIPS = ("screw_driver_blue_gray_exp_num_3_slip", "blue_mug_exp_num_6_slip")


def _trace(real_data, clip: str, cam: str, kind: str = "tactile_slip"):
    frames = read_video(real_data / "gelsight_mini_slip" / clip / f"{cam}.avi")
    poses, ms = run(build_classical(kind, mini_sensor()), stamps=np.arange(len(frames)) / 25.0,
                    tactile=frames)
    return poses, np.array([m.extras["health_ok"] for m in ms])


def _plot(traces: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    for label, poses in traces.items():
        ax.plot(np.arange(len(poses)) / 25.0, np.rad2deg(poses[:, 2]), label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("imprint rotation (deg)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@pytest.mark.real
@pytest.mark.slow
def test_wiggle_rotation_follows_back_and_forth(real_data):
    traces, report = {}, {}
    for cam in ("camera_0", "camera_2"):
        poses, ok = _trace(real_data, WIGGLE, cam)
        traces[f"{WIGGLE}/{cam}"] = poses
        deg = np.rad2deg(poses[:, 2])
        peak = int(np.argmax(np.abs(deg)))
        report[cam] = {"peak_deg": float(deg[peak]), "peak_s": peak / 25.0, "final_deg": float(deg[-1]),
                       "healthy": float(ok.mean())}
    _plot(traces, results_dir() / "wiggle_rotation.png")
    (results_dir() / "wiggle.json").write_text(json.dumps(report, indent=1))
    a, b = report["camera_0"], report["camera_2"]
    for r in (a, b):
        assert abs(r["peak_deg"]) > 20.0 and r["healthy"] > 0.9  # measured: +36 and -31 deg
        assert abs(r["final_deg"]) < 0.55 * abs(r["peak_deg"])  # back towards the start
    assert np.sign(a["peak_deg"]) != np.sign(b["peak_deg"])  # facing fingers: mirrored


@pytest.mark.real
@pytest.mark.slow
def test_slip_videos_report_what_they_see(real_data):
    """On the slip clips the object slides off the gel: the imprint estimator flags it (no
    texture), the markers in the contact are dragged 0.2-2 mm and stay tracked. As measured."""
    report = {}
    for clip in SLIPS:
        for cam in ("camera_0", "camera_2"):
            imprint, ok_imprint = _trace(real_data, clip, cam)
            markers, ok_markers = _trace(real_data, clip, cam, "tactile_markers")
            report[f"{clip}/{cam}"] = {
                "imprint_healthy": float(ok_imprint.mean()),
                "markers_healthy": float(ok_markers.mean()),
                "markers_max_mm": float(np.linalg.norm(markers[:, :2], axis=1).max()),
                "markers_median_mm": float(np.median(np.linalg.norm(markers[:, :2], axis=1))),
                "markers_max_deg": float(np.rad2deg(np.abs(markers[:, 2]).max()))}
    (results_dir() / "slip_videos.json").write_text(json.dumps(report, indent=1))
    for r in report.values():
        assert r["imprint_healthy"] < 0.2 and r["markers_healthy"] > 0.9
        assert r["markers_max_mm"] < 3.0  # measured 0.20-2.06 mm


def _labels_csv(real_data, path):
    """``object002_result.dat`` (label 1 stable, 0 slip; width tag in column 7) as ``name,slip``."""
    rows = [line.split() for line in (real_data / "gelsight_camera_slip" / "object002_result.dat")
            .read_text().splitlines() if line.strip()]
    path.write_text("name,slip\n" + "".join(f"object002_{r[6]},{1 - int(r[2])}\n" for r in rows))
    return path


def _slip_report(real_data, tmp_path, *extra: str) -> dict:
    out = tmp_path / ("out" + "_".join(extra).replace("/", "_"))
    assert main(["slip", str(real_data / "gelsight_camera_slip"), "--out", str(out),
                 "--labels", str(_labels_csv(real_data, tmp_path / "labels.csv")),
                 "--camera-prefix", "external_img", "--tactile-prefix", "gelsight_img", *extra]) == 0
    return json.loads((out / "slip.json").read_text())


@pytest.fixture(scope="module")
def camera_slip(tmp_path_factory):
    """``inhand slip`` with default settings (the shipped DGML beside the classical estimators)
    and with ``--checkpoint none`` (classical only), written to ``out/real/``."""
    from conftest import real_data_dir

    real_data = real_data_dir()
    if real_data is None:
        pytest.skip("real data folder absent (set INHAND_REAL_DATA or provide ../shared/data/real)")
    tmp = tmp_path_factory.mktemp("camera_slip")
    reports = {"default": _slip_report(real_data, tmp), "classical": _slip_report(real_data, tmp, "--checkpoint", "none")}
    (results_dir() / "camera_slip_scores.json").write_text(json.dumps(reports, indent=1))
    return reports


@pytest.mark.real
@pytest.mark.slow
def test_slip_command_reports_every_estimator_on_the_camera_slip_grasps(camera_slip):
    """Measured (docs/slip.md): every estimator's AUC is reported; no claimed sd below its
    physical floor; classical only, the fused AUC is 0.85 and the decision score 1.00 (optical
    flow 1.00 with the two-motion occluder rule, docs/estimators.md)."""
    from eval.commands.slip import SHIPPED, default_checkpoint

    for report in camera_slip.values():
        assert len(report["grasps"]) == 9
        assert sum(g["slip_label"] for g in report["grasps"].values()) == 5
        assert all(v is not None for v in report["auc"].values())
        assert report["auc"]["score"] >= report["auc"]["fused"]  # the OR never ranks worse here
        for g in report["grasps"].values():
            for e in g["estimators"].values():
                assert e["floor_mm"] is None or e["min_sd_mm"] >= e["floor_mm"] * (1 - 1e-9)
    classical = camera_slip["classical"]
    assert set(classical["auc"]) == {"score", "fused", "fused_motion", "optical_flow", "tactile_slip",
                                     "tactile_markers", "tactile_icp"}
    assert classical["auc"]["fused"] < 1.0   # measured 0.85
    if default_checkpoint(SHIPPED) is not None:
        assert camera_slip["default"]["auc"]["dgml"] == 1.0


@pytest.mark.real
@pytest.mark.slow
def test_fused_tracker_slip_probability_ranks_every_slip_above_every_stable(camera_slip):
    """Default settings: the fused TrackState.slip ranks every slipping grasp above every stable
    one (measured: slip 0.35-1.00, stable 0.11-0.20), through the estimator-against-fused
    evidence of fusion.slip (DGML's own motion since contact, which the precise markers and
    camera outvote in the fused mean, is beyond its calibrated covariance on slips only)."""
    from eval.commands.slip import SHIPPED, default_checkpoint

    if default_checkpoint(SHIPPED) is None:
        pytest.skip("no torch or no shipped DGML in this build: the default tracker is classical")
    report = camera_slip["default"]
    assert report["auc"]["fused"] == 1.0
    slips = [g["max_probability"] for g in report["grasps"].values() if g["slip_label"]]
    stable = [g["max_probability"] for g in report["grasps"].values() if not g["slip_label"]]
    assert min(slips) - max(stable) > 0.1   # measured margin 0.15


@pytest.mark.real
@pytest.mark.slow
def test_no_measurement_is_thrown_out_as_an_outlier_on_the_real_grasps(camera_slip):
    """Issue 15: no estimator is rejected as an outlier on more than 10 % of a grasp's steps
    (measured: no measurement rejected in any grasp, with or without DGML; the robust back-end
    down-weights at most 4 of 81 on 065_70)."""
    for report in camera_slip.values():
        for name, g in report["grasps"].items():
            c = g["counters"]
            assert c["accepted"] > 0 and c["rejected_outlier"] <= 0.1 * g["steps"], name


@pytest.mark.real
@pytest.mark.slow
def test_non_rigid_marker_field_is_evidence_on_slips_only(camera_slip):
    """The markers' field about its rigid fit, against the per-marker floor (fusion.slip's
    non-rigid piece at the chi-square 99 % quantile): no evidence on any stable grasp (measured
    chi2 / dof at most 0.88), evidence on the two slips whose contact loses its rigidity
    (measured 065_70 0.89, 065_90 0.96); never tuned on these grasps."""
    for report in camera_slip.values():
        grasps = report["grasps"].values()
        assert all(g["max_nonrigid_evidence"] < 0.01 for g in grasps if not g["slip_label"])
        assert sum(g["max_nonrigid_evidence"] > 0.5 for g in grasps if g["slip_label"]) >= 2


@pytest.mark.real
@pytest.mark.slow
def test_fused_in_hand_motion_ranks_every_slip_above_every_stable(camera_slip):
    """Issue 15: the fused in-hand motion since contact (the tracker's own estimate, largest over
    the grasp) of every slipping grasp exceeds that of every stable one. The gel markers are
    contact-bound: the estimate mixes the stick track (markers in) and the slip track (markers
    out) by the largest slip probability since contact (fusion.hypotheses). Measured, default
    settings: slips 1.61-9.10 mm, stable 0.88-1.26 mm (0.74-2.81 against 0.77-1.05 with the
    stick track alone); at the last step 1.47-9.10 against 0.88-1.24; the slip track alone
    separates as well (slips 3.7-9.1, stable 1.8-2.5)."""
    from eval.commands.slip import SHIPPED, default_checkpoint

    if default_checkpoint(SHIPPED) is None:
        pytest.skip("no torch or no shipped DGML in this build: the default tracker is classical")
    grasps = camera_slip["default"]["grasps"].values()
    slips = [g["max_motion_mm"] for g in grasps if g["slip_label"]]
    stable = [g["max_motion_mm"] for g in grasps if not g["slip_label"]]
    assert min(slips) > max(stable)   # measured 1.61 > 1.26
    final = [(g["motion_mm"], g["slip_label"]) for g in grasps]
    assert min(m for m, s in final if s) > max(m for m, s in final if not s)   # 1.47 > 1.24
    assert camera_slip["default"]["auc"]["fused_motion"] == 1.0
    stick = [g["max_stick_motion_mm"] for g in grasps if g["slip_label"]]
    assert min(stick) < max(g["max_stick_motion_mm"] for g in grasps if not g["slip_label"])
    assert all(g["max_slip_track_motion_mm"] is not None for g in grasps)
