"""``inhand calibrate-estimators`` and ``--calibration FILE``: the calibration file written by the
command round-trips through :func:`estimators.calibration.load_models` (a path), ``track``
builds its estimators from it, and bad input is one line, exit 1, no file."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import make_sequence
from estimators import calibration as cal
from estimators.errors import EstimatorError
from eval.cli import main
from eval.store import Dataset

#: sensor sections as the simulator's ``small`` preset writes them (no frames are needed to
#: build the estimators)
SENSOR = {
    "camera": {"height": 80, "width": 120, "fx": 64.0, "fy": 64.0, "cx": 59.5, "cy": 39.5,
               "plane_distance_mm": 80.0, "hand_from_image": [[1.25, 0.0, -74.375], [0.0, 1.25, -49.375]],
               "finger_rects": [[22, 0, 98, 10], [22, 70, 98, 80]]},
    "tactile": {"height": 160, "width": 120, "channels": 1, "mm_per_px": 0.15, "markers": False,
                "hand_from_image": [[0.15, 0.0, -8.925], [0.0, 0.15, -11.925]]},
}
CLASSICAL = ("optical_flow", "tactile_slip", "tactile_icp")


def _own_file(tmp_path: Path) -> tuple[Path, dict]:
    """A calibration file unlike the shipped sim.json: every variance scaled by e (coef + 1)."""
    models = {k: dataclasses.replace(m, coef=tuple((r[0] + 1.0,) + tuple(r[1:]) for r in m.coef))
              for k, m in cal.load_models("sim").items()}
    path = tmp_path / "mine.json"
    path.write_text(cal.models_to_json(models, note="test"))
    return path, models


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("inhand: error:") and "\n" not in err
    return err


def test_load_models_reads_a_path_and_names_the_file_when_bad(tmp_path):
    path, models = _own_file(tmp_path)
    assert cal.load_models(str(path)) == models != cal.load_models("sim")
    for name, text in (("missing.json", None), ("bad.json", "{not json"), ("empty.json", "{}"),
                       ("rows.json", '{"models": {"optical_flow": {"estimator": "optical_flow", "coef": [[1]]}}}')):
        bad = tmp_path / name
        if text is not None:
            bad.write_text(text)
        with pytest.raises(EstimatorError) as exc:
            cal.load_models(str(bad))
        msg = str(exc.value)
        assert str(bad) in msg and "covariance_calibration" in msg and "\n" not in msg
    with pytest.raises(EstimatorError, match="no shipped calibration 'nope'"):
        cal.load_models("nope")


def test_track_factory_builds_the_estimators_from_the_file(tmp_path):
    from eval.commands.ros import tracker_factory

    path, models = _own_file(tmp_path)
    seq = dataclasses.replace(make_sequence(), meta={"source": "sim", "sensor": SENSOR})
    shipped = tracker_factory(tracker="graph", checkpoint=None, estimators=list(CLASSICAL))(seq)
    own = tracker_factory(tracker="graph", checkpoint=None, estimators=list(CLASSICAL),
                          calibration=path)(seq)
    sim = cal.load_models("sim")
    names = {"OpticalFlowEstimator": "optical_flow", "TactileSlipEstimator": "tactile_slip",
             "TactileICPEstimator": "tactile_icp"}
    pairs = [(names[type(b).__name__], a, b) for a, b in zip(shipped.estimators, own.estimators)
             if type(b).__name__ in names]
    assert sorted(n for n, _, _ in pairs) == sorted(CLASSICAL)
    for name, a, b in pairs:
        assert a.cov_model == sim[name] and b.cov_model == models[name] != sim[name]


def test_track_and_slip_refuse_a_bad_calibration_file_in_one_line(tmp_path, capsys):
    ds = Dataset.create(tmp_path / "data")
    ds.add(make_sequence("g"))
    ds.set_splits({"eval_known": ["g"]})
    bad = tmp_path / "bad.json"
    bad.write_text('{"models": 3}')
    for cmd in (["track", str(ds.root), "--estimators", "tactile_slip"], ["slip", str(ds.root), "--checkpoint", "none"]):
        assert main([*cmd, "--out", str(tmp_path / "out"), "--calibration", str(bad)]) == 1
        assert str(bad) in _one_line_error(capsys)
        assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args, expect", [
    (["--test-split", "nope"], "no split 'nope'"),
    (["--chain-splits", "train,eval_unknown"], "known objects"),
    (["--test-split", "train"], "must differ"),
    (["--fit-split", "bare"], "no ground_truth"),
])
def test_calibrate_estimators_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, args, expect):
    ds = Dataset.create(tmp_path / "data")
    for i in range(4):
        ds.add(make_sequence(f"g{i}", seed=i))
    ds.add(dataclasses.replace(make_sequence("nogt"), ground_truth=None))
    ds.set_splits({"train": ["g0"], "eval_known": ["g1"], "eval_unknown": ["g2", "g3"], "bare": ["nogt"]})
    out = tmp_path / "cal.json"
    assert main(["calibrate-estimators", str(ds.root), "--out", str(out), "--checkpoint", "none", *args]) == 1
    assert expect in _one_line_error(capsys)
    assert not out.exists()


@pytest.mark.slow
def test_calibrate_estimators_file_round_trips_and_track_uses_it(small_dataset, tmp_path, capsys):
    """On the simulator's small preset: the file's models are the pipeline functions' models,
    its record has held-out NEES before and after, and ``track --calibration`` changes the
    fused covariances against the shipped sim.json."""
    from eval.pipelines.calibrate_chain import fit_dataset
    from eval.pipelines.calibrate_classical import calibrate_dataset

    out = tmp_path / "cal.json"
    assert main(["calibrate-estimators", str(small_dataset), "--out", str(out), "--sequences", "1",
                 "--checkpoint", "none"]) == 0
    printed = capsys.readouterr().out
    assert "optical_flow [eval_unknown" in printed and "NEES" in printed
    loaded = cal.load_models(str(out))
    models, record = calibrate_dataset(small_dataset, sequences=1, floor_px=0.01)
    models, chain = fit_dataset(Dataset.open(small_dataset), models, splits=["train", "eval_known"],
                                sequences=1, checkpoint=None, learned_splits=["eval_known"])
    assert loaded == models
    data = json.loads(out.read_text())
    assert data["floor_px"] == 0.01 and data["chain_fit"]["sequences"] == 2
    for kind in ("optical_flow", "tactile_slip"):
        after = data["consistency"][kind]["calibrated"]
        assert after["n"] > 50 and np.isfinite(after["nees"]) and 0 <= after["coverage95"] <= 1
        assert loaded[kind].chain is not None

    src = Dataset.open(small_dataset)
    one = Dataset.create(tmp_path / "one")
    name = src.split("eval_unknown")[0]
    one.add(src.load(name))
    one.set_splits({"eval_unknown": [name]})
    covs = {}
    for label, extra in (("shipped", []), ("file", ["--calibration", str(out)])):
        run = tmp_path / label
        assert main(["track", str(one.root), "--estimators", "optical_flow,tactile_slip",
                     "--bag-format", "none", "--out", str(run), *extra]) == 0
        covs[label] = np.loadtxt(run / "grasps" / name / "in_hand.csv", delimiter=",", skiprows=1)[:, 4:]
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["calibration"] == (None if label == "shipped" else str(out.resolve()))
    assert covs["shipped"].shape == covs["file"].shape
    assert not np.allclose(covs["shipped"], covs["file"])
