"""eval.experiments.since_contact: per-grasp honesty and error shape of the motion since contact."""

import numpy as np
import pytest

from eval.experiments.since_contact import error_shape, per_grasp, pooled_without
from eval.experiments.tracking import Track
from fusion import se2


def _slide(n: int = 60, q0=(10.0, -4.0, 0.3), step=(0.5, -0.2, 0.0)) -> np.ndarray:
    """In-hand poses q_t = dp_t . q_0 for a straight slide dp_t = t * step (hand frame)."""
    dp = np.arange(n)[:, None] * np.asarray(step)[None]
    return se2.compose(dp, np.asarray(q0)[None])


def _track(poses: np.ndarray, std: float) -> Track:
    cov = np.repeat(np.diag([4.0, 4.0, 0.01])[None], len(poses), axis=0)  # the prior's part
    grow = np.arange(len(poses))[:, None, None] * np.diag([std ** 2, std ** 2, 1e-6])[None]
    return Track(poses=poses, covariances=cov + grow)


def test_error_shape_reads_a_scale_error_along_the_motion():
    ref = _slide()
    dp = se2.compose(ref, se2.inverse(ref[0])[None])
    short = dp.copy()
    short[:, :2] *= 0.99                      # 1 % short along the motion
    est = se2.compose(short, ref[0][None])
    along, across = error_shape(est, ref)
    assert along == pytest.approx(-0.01, abs=1e-9) and across == pytest.approx(0.0, abs=1e-9)
    # a sideways offset proportional to the distance is read across, not along
    side = dp.copy()
    side[:, :2] += 0.02 * np.stack([dp[:, 1], -dp[:, 0]], axis=1)
    along, across = error_shape(se2.compose(side, ref[0][None]), ref)
    assert along == pytest.approx(0.0, abs=1e-9) and abs(across) == pytest.approx(0.02, abs=1e-9)
    assert error_shape(ref, ref, min_mm=1e6) is None   # nothing moved far enough


def test_per_grasp_sorts_by_steps_outside_and_pooled_without_drops_the_worst():
    ref = _slide()
    dp = se2.compose(ref, se2.inverse(ref[0])[None])
    short = dp.copy()
    short[:, :2] *= 0.95
    bad = _track(se2.compose(short, ref[0][None]), std=0.01)   # 5 % short, claims 0.01 mm/step
    good = _track(ref.copy(), std=0.5)
    kept = {("g", "normal", "good"): (good, ref), ("g", "normal", "bad"): (bad, ref),
            ("other", "normal", "good"): (good, ref)}
    rows = per_grasp(kept, "g")
    assert [r["grasp"] for r in rows] == ["bad", "good"]
    assert rows[1]["outside95"] == 0 and rows[0]["outside95"] > 40
    assert rows[0]["along_share"] == pytest.approx(-0.05, abs=1e-6)
    assert rows[0]["max_distance_mm"] == pytest.approx(np.hypot(0.5, 0.2) * 59)
    assert rows[1]["ate_trans_mm"] == pytest.approx(0.0, abs=1e-9) and rows[0]["ate_trans_mm"] > 0.5
    assert pooled_without(rows, 1) == 1.0
    assert pooled_without(rows, 0) == pytest.approx(1 - rows[0]["outside95"] / 118)


class _OneSequence:
    def __init__(self, seq):
        self.seq = seq

    def load(self, name):
        return self.seq


def test_measurement_shape_reads_each_measurements_scale_error():
    from eval.experiments.since_contact import measurement_shape
    from eval.experiments.tracking import reference_poses
    from fusion.types import Measurement
    from tests.conftest import make_sequence

    seq = make_sequence(length=60, seed=2)

    def short_by_2_percent(s):
        dp = se2.compose(reference_poses(s), se2.inverse(reference_poses(s)[0])[None])
        out = []
        for i1 in range(10, s.length, 10):
            t = se2.between(dp[i1 - 10], dp[i1])   # the value a measurement chains as
            out.append(Measurement(np.array([0.98 * t[0], 0.98 * t[1], t[2]]), np.eye(3) * 1e-4,
                                   i1 - 10, i1, s.stamps[i1 - 10], s.stamps[i1], "short"))
        return out

    rows = measurement_shape(_OneSequence(seq), [seq.name], short_by_2_percent, min_mm=0.0)
    assert len(rows) == 1 and rows[0]["measurements"] == 5
    assert rows[0]["along_share"] == pytest.approx(-0.02) and rows[0]["across_share"] == pytest.approx(0.0, abs=1e-12)
    assert measurement_shape(_OneSequence(seq), [seq.name], short_by_2_percent, min_mm=1e6) == []


def test_ate_differences_pairs_grasps_and_sorts_by_harm():
    from eval.experiments.since_contact import ate_differences

    a = [{"grasp": "x", "ate_trans_mm": 3.0}, {"grasp": "y", "ate_trans_mm": 1.0}, {"grasp": "z", "ate_trans_mm": 9.0}]
    b = [{"grasp": "x", "ate_trans_mm": 1.0}, {"grasp": "y", "ate_trans_mm": 1.5}]
    assert ate_differences(a, b) == [("x", 3.0, 1.0), ("y", 1.0, 1.5)]


def test_a_missing_dataset_is_one_line_and_exit_1_and_nothing_is_written(tmp_path, capsys):
    from eval.errors import reporting_errors
    from eval.experiments import motion_error, since_contact

    out = tmp_path / "out.json"
    for mod, extra in ((since_contact, ["--measurements", "train"]),
                       (motion_error, ["--checkpoint", str(tmp_path / "none.pt")])):
        argv = ["--data", str(tmp_path / "nowhere"), "--out", str(out), *extra]
        rc = reporting_errors("prog", lambda mod=mod, argv=argv: mod.main(argv))
        err = capsys.readouterr().err
        assert rc == 1 and err.count("\n") == 1 and err.startswith("prog: error: ")
        assert "nowhere" in err and "manifest.json" in err
        assert not out.exists()


def test_an_io_error_names_its_file():
    from eval.errors import error_line

    exc = FileNotFoundError(2, "No such file or directory", "/x/y.json")
    assert error_line(exc) == "/x/y.json: No such file or directory"
    assert error_line(ValueError("a\n  b")) == "a b"
