"""One rule for DGML's chain term (the calibration's ``dgml`` entry names the checkpoint it was
fitted on by content digest), ``inhand calibrate`` writing one calibration file for every
estimator, and ``--calibration FILE`` on ``inhand eval`` / ``demo`` / the factory API."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import make_sequence
from estimators import calibration as cal
from estimators import learned_chain as lc
from estimators.chain_calibration import CHAIN_A, ChainTerm
from estimators.errors import EstimatorError
from eval.cli import main
from fusion.types import Measurement

SHIPPED = Path(__import__("dgml").__file__).parent / "pretrained" / "dgml.pt"
TERM = ChainTerm(a=(1.5, 2.0, 1.2), b=(0.1, 0.3, 0.0))
#: a tactile section as the simulator's small preset writes it (building needs no frames)
TACTILE = {"height": 160, "width": 120, "channels": 1, "mm_per_px": 0.15, "markers": False,
           "hand_from_image": [[0.15, 0.0, -8.925], [0.0, 0.15, -11.925]]}


def _checkpoint(path: Path, payload: bytes) -> Path:
    path.write_bytes(payload)   # the rule reads bytes only: any content stands for a checkpoint
    return path


def _calibration(path: Path, fitted_on: Path | None) -> Path:
    """A calibration file whose ``dgml`` entry holds TERM, recorded for ``fitted_on``."""
    rec = {} if fitted_on is None else lc.fitted_checkpoint(fitted_on)
    models = {**cal.load_models("sim"),
              "dgml": cal.CovarianceModel(estimator="dgml", fitted_on="chain term only", chain=TERM, **rec)}
    path.write_text(cal.models_to_json(models, note="test"))
    return path


def _sensor(calibration: Path) -> dict:
    return cal.sensor_with_default({"source": "sim", "sensor": {"camera": {}, "tactile": {}}},
                                   calibration=calibration)


def _calibration_warnings(caught) -> list[str]:
    return [str(w.message) for w in caught if issubclass(w.category, lc.CalibrationWarning)]


def test_digest_is_the_sha256_of_the_bytes_and_follows_a_changed_file(tmp_path):
    ck = _checkpoint(tmp_path / "a.pt", b"weights-1")
    assert lc.checkpoint_digest(ck) == hashlib.sha256(b"weights-1").hexdigest()
    ck.write_bytes(b"weights-22")   # another size: memo keyed by size and mtime re-reads it
    assert lc.checkpoint_digest(ck) == hashlib.sha256(b"weights-22").hexdigest()
    with pytest.raises(EstimatorError, match="missing.pt"):
        lc.checkpoint_digest(tmp_path / "missing.pt")


def test_term_attached_when_the_digest_matches_and_not_otherwise_with_one_warning(tmp_path):
    mine = _checkpoint(tmp_path / "mine.pt", b"my model")
    other = _checkpoint(tmp_path / "other.pt", b"another model")
    file = _calibration(tmp_path / "cal.json", mine)
    entry = json.loads(file.read_text())["models"]["dgml"]
    assert entry["checkpoint_sha256"] == hashlib.sha256(b"my model").hexdigest()
    assert entry["checkpoint_name"] == str(mine)
    assert "checkpoint_sha256" not in json.loads(file.read_text())["models"]["optical_flow"]
    assert cal.load_models(str(file))["dgml"] == cal.CovarianceModel.from_dict(entry)  # round trip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert lc.chain_for_checkpoint(_sensor(file), checkpoint=mine) == TERM
        assert not _calibration_warnings(caught)
        for _ in range(3):
            assert lc.chain_for_checkpoint(_sensor(file), checkpoint=other) is None
    said = _calibration_warnings(caught)
    assert len(said) == 1   # once per calibration and checkpoint
    assert str(file.resolve()) in said[0] and str(mine) in said[0] and str(other) in said[0]
    unrecorded = _calibration(tmp_path / "old.json", None)   # a file from before the rule
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert lc.chain_for_checkpoint(_sensor(unrecorded), checkpoint=mine) is None
    assert "does not record" in _calibration_warnings(caught)[0]
    real = {"camera": {}, "tactile": {}}   # gelsight.json: no DGML entry, nothing to say
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert lc.chain_for_checkpoint(real, checkpoint=other) is None
    assert not _calibration_warnings(caught)


def test_shipped_sim_json_records_the_shipped_model():
    if not SHIPPED.is_file():
        pytest.skip("no shipped model in this build")
    dgml = cal.load_models("sim")["dgml"]
    assert dgml.checkpoint_sha256 == hashlib.sha256(SHIPPED.read_bytes()).hexdigest()
    assert dgml.checkpoint_name == "dgml/pretrained/dgml.pt"
    sensor = cal.sensor_with_default({"source": "sim", "sensor": {"camera": {}, "tactile": {}}})
    assert lc.chain_for_checkpoint(sensor, checkpoint=SHIPPED) == dgml.chain is not None


def _measure(seq, i0, i1):
    return Measurement(mean=np.zeros(3), covariance=np.eye(3), i0=i0, i1=i1, t0=i0 / 15.0,
                       t1=i1 / 15.0, source="dgml")


def test_fault_matrix_attaches_the_term_by_the_same_rule(tmp_path):
    from eval.experiments.robustness import with_learned_chain

    mine = _checkpoint(tmp_path / "mine.pt", b"my model")
    other = _checkpoint(tmp_path / "other.pt", b"another model")
    file = _calibration(tmp_path / "cal.json", mine)
    seq = dataclasses.replace(make_sequence(), meta={"source": "sim", "sensor": {"camera": {}, "tactile": {}}})
    sources = {"dgml": lambda s: [_measure(s, 0, 4), _measure(s, 4, 8)]}
    got = with_learned_chain(sources, checkpoint=mine, calibration=file)["dgml"](seq)
    assert all([m.extras[k] for k in CHAIN_A] == list(TERM.a) for m in got)
    with pytest.warns(lc.CalibrationWarning, match="other.pt"):
        bare = with_learned_chain(sources, checkpoint=other, calibration=file)["dgml"](seq)
    assert not any(set(CHAIN_A) & set(m.extras) for m in bare)
    assert with_learned_chain(sources)["dgml"] is sources["dgml"]   # no checkpoint: no term
    if SHIPPED.is_file():   # the shipped model on a simulated grasp: sim.json's term, as before
        shipped = with_learned_chain(sources, checkpoint=SHIPPED)["dgml"](seq)
        term = cal.load_models("sim")["dgml"].chain
        assert [shipped[0].extras[k] for k in CHAIN_A] == list(term.a)


def test_shipped_model_measurements_are_bit_identical_to_the_explicit_term():
    """What the factory gave the shipped model before the rule (``from_checkpoint(shipped,
    chain=sim.json's term)``) is what it gives now: same means, covariances and extras."""
    pytest.importorskip("torch")
    if not SHIPPED.is_file():
        pytest.skip("no shipped model in this build")
    from estimators.dgml import DGMLEstimator
    from estimators.factory import ESTIMATORS
    from fusion.protocols import Frame

    rng = np.random.default_rng(3)
    meta = {"source": "sim", "sensor": {"camera": {}, "tactile": {}}}
    frames = [Frame(index=t, stamp=t / 15.0, camera=rng.integers(0, 256, (80, 120), dtype=np.uint8),
                    tactile=rng.integers(0, 256, (160, 120), dtype=np.uint8)) for t in range(41)]

    def stream(est):
        est.reset(first_frame=frames[0])
        return [m for m in (est.update(frame=f) for f in frames[1:]) if m is not None]

    now = stream(ESTIMATORS["dgml"](cal.sensor_with_default(meta), {"checkpoint": str(SHIPPED)}))
    before = stream(DGMLEstimator.from_checkpoint(SHIPPED, chain=cal.learned_chain(meta)))
    assert len(now) == len(before) >= 2
    for a, b in zip(now, before):
        np.testing.assert_array_equal(a.mean, b.mean)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        assert a.extras == b.extras and CHAIN_A[0] in a.extras


def test_factory_build_takes_a_calibration_file_and_names_a_bad_one(tmp_path):
    from estimators.factory import build

    models = {k: dataclasses.replace(m, floor_px=m.floor_px + 1.0) for k, m in cal.load_models("sim").items()}
    file = tmp_path / "mine.json"
    file.write_text(cal.models_to_json(models))
    sensor = {"tactile": dict(TACTILE)}
    tracker = build({"estimators": [{"name": "tactile_slip"}]}, sensor=sensor, calibration=file)
    assert tracker.estimators[0].cov_model == models["tactile_slip"]
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(EstimatorError, match=str(bad)):
        build({"estimators": [{"name": "tactile_slip"}]}, sensor=sensor, calibration=bad)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("inhand: error:") and "\n" not in err
    return err


@pytest.fixture
def tiny_store(tmp_path):
    from eval.store import Dataset

    ds = Dataset.create(tmp_path / "data")
    for i in range(2):
        ds.add(make_sequence(f"g{i}", seed=i))
    ds.set_splits({"eval_known": ["g0"], "eval_unknown": ["g1"]})
    return ds.root


@pytest.mark.parametrize("command", ["eval", "demo"])
def test_eval_and_demo_pass_the_calibration_on(command, tiny_store, tmp_path, monkeypatch):
    import eval.commands.evaluate as ev
    import eval.experiments.runner as runner

    seen = {}
    monkeypatch.setattr(runner, "run_evaluation", lambda cfg, **kw: seen.setdefault("cfg", cfg))
    monkeypatch.setattr(ev, "simulate_demo", lambda out, **kw: (tiny_store, tiny_store))
    file = _calibration(tmp_path / "cal.json", None)
    args = ["eval", str(tiny_store)] if command == "eval" else ["demo", "--no-robustness"]
    assert main([*args, "--out", str(tmp_path / "out"), "--calibration", str(file)]) == 0
    assert seen["cfg"].calibration == file.resolve()


def test_eval_sources_use_the_file(tmp_path):
    from eval.experiments.components import _classical_factory
    from estimators.runner import build_classical

    models = {k: dataclasses.replace(m, floor_px=m.floor_px + 1.0) for k, m in cal.load_models("sim").items()}
    file = tmp_path / "mine.json"
    file.write_text(cal.models_to_json(models))
    seq = dataclasses.replace(make_sequence(), meta={"source": "sim", "sensor": {"tactile": dict(TACTILE)}})
    assert _classical_factory(build_classical, "tactile_slip", file)(seq).cov_model == models["tactile_slip"]
    assert _classical_factory(build_classical, "tactile_slip")(seq).cov_model == cal.load_models("sim")["tactile_slip"]


@pytest.mark.parametrize("command", ["eval", "demo"])
def test_eval_and_demo_refuse_a_bad_calibration_file_in_one_line(command, tiny_store, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"models": 3}')
    out = tmp_path / "out"
    args = ["eval", str(tiny_store)] if command == "eval" else ["demo"]
    assert main([*args, "--out", str(out), "--calibration", str(bad)]) == 1
    assert str(bad) in _one_line_error(capsys)
    assert not out.exists()


def test_calibrate_refuses_before_the_gate_fit_when_the_pass_cannot_run(tiny_store, tmp_path, capsys):
    out = tmp_path / "cal.pt"
    base = ["calibrate", str(tmp_path / "run"), "--data", str(tiny_store), "--out", str(out)]
    assert main([*base, "--no-classical"]) == 1   # eval_known holds one grasp: no chain term
    assert "at least 2 grasps" in _one_line_error(capsys)
    assert main(base) == 1                        # the classical pass needs a train split
    assert "train" in _one_line_error(capsys)
    assert not out.exists() and not (tmp_path / "calibration.json").exists()


@pytest.mark.slow
def test_calibrate_writes_the_checkpoint_and_one_file_that_track_uses(small_dataset, tmp_path, capsys):
    """``inhand calibrate`` on the simulator's small preset (the shipped weights refitted, one
    sequence per split): the calibrated checkpoint and a calibration file with the classical
    models, their chain terms and DGML's chain term for the calibrated checkpoint; ``inhand
    track --calibration`` runs with both and its estimators are the file's."""
    pytest.importorskip("torch")
    if not SHIPPED.is_file():
        pytest.skip("no shipped model in this build")
    from eval.commands.ros import tracker_factory
    from eval.store import Dataset

    ckpt = tmp_path / "cal.pt"
    assert main(["calibrate", str(SHIPPED), "--data", str(small_dataset), "--out", str(ckpt),
                 "--max-sequences", "1", "--sequences", "2", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "dgml eval_unknown [all]" in printed and "optical_flow [eval_unknown" in printed
    file = tmp_path / "calibration.json"
    models = cal.load_models(str(file))
    assert {"optical_flow", "tactile_slip", "tactile_icp", "dgml"} <= set(models)
    assert models["dgml"].checkpoint_sha256 == lc.checkpoint_digest(ckpt)
    assert models["dgml"].chain is not None and models["tactile_slip"].chain is not None
    record = json.loads(file.read_text())
    assert record["calibrated_checkpoint"] == str(ckpt) and record["chain_fit"]["learned_sequences"] == 2

    src = Dataset.open(small_dataset)
    name = src.split("eval_unknown")[0]
    one = Dataset.create(tmp_path / "one")
    one.add(src.load(name))
    one.set_splits({"eval_unknown": [name]})
    run = tmp_path / "track"
    assert main(["track", str(one.root), "--estimators", "dgml,tactile_slip", "--checkpoint", str(ckpt),
                 "--calibration", str(file), "--bag-format", "none", "--out", str(run)]) == 0
    assert json.loads((run / "config.json").read_text())["calibration"] == str(file.resolve())
    tracker = tracker_factory(tracker="graph", checkpoint=ckpt, estimators=["dgml", "tactile_slip"],
                              calibration=file)(one.load(name))
    dgml, slip = tracker.estimators
    assert dgml.chain == models["dgml"].chain and slip.cov_model == models["tactile_slip"]
