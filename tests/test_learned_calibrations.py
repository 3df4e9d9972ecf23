"""Calibrations that hold terms for more than one learned checkpoint
(estimators.learned_chain.learned_for_checkpoint), and DGML's per-modality blind inflation
(estimators.dgml.DGMLEstimator.set_blind_inflation) for a gate that reacts.

The DGML part reuses the tiny model trained once by tests/test_dgml_stream.py's module fixtures."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from estimators import calibration as cal
from estimators import learned_chain as lc
from estimators.chain_calibration import ChainTerm

SHIPPED = Path(__file__).resolve().parents[1] / "dgml" / "pretrained" / "dgml.pt"
EXTENSION = Path(__file__).resolve().parents[1] / "dgml" / "pretrained" / "extensions" / "dgml-ca.pt"


def _entry(ckpt: Path, a: float) -> dict:
    m = cal.CovarianceModel(estimator="dgml", fitted_on="chain term only",
                            chain=ChainTerm(a=(a, 1.0, a), b=(0.1, 0.2, 0.3), rho=0.0),
                            **lc.fitted_checkpoint(ckpt))
    return m.to_dict()


def _sensor(path: Path) -> dict:
    return cal.sensor_with_default({"source": "sim", "sensor": {"tactile": {}, "camera": {}}},
                                   calibration=path)


@pytest.fixture
def two(tmp_path) -> tuple[Path, Path, Path, Path]:
    """Three checkpoint files (distinct bytes) and one calibration file with terms for the first
    two: the entry ``dgml`` (old form) and an entry ``dgml@<digest>`` with a setting."""
    ck = []
    for i in range(3):
        p = tmp_path / f"ck{i}.pt"
        p.write_bytes(bytes([i]) * 64)
        ck.append(p)
    key = lc.entry_key("dgml", ck[1])
    data = {"models": {"dgml": _entry(ck[0], 2.0), key: _entry(ck[1], 3.0)},
            "settings": {key: {"blind_inflation": {"camera": 2.5, "tactile": 0.5}}}}
    f = tmp_path / "cal.json"
    f.write_text(json.dumps(data))
    return f, ck[0], ck[1], ck[2]


def test_two_checkpoints_in_one_file_each_get_their_own_term_and_setting(two):
    f, a, b, other = two
    la = lc.learned_for_checkpoint(_sensor(f), checkpoint=a)
    lb = lc.learned_for_checkpoint(_sensor(f), checkpoint=b)
    assert la.chain.a == (2.0, 1.0, 2.0) and la.blind_inflation is None
    assert lb.chain.a == (3.0, 1.0, 3.0) and lb.blind_inflation == {"camera": 2.5, "tactile": 0.5}
    assert lc.chain_for_checkpoint(_sensor(f), checkpoint=b) == lb.chain
    with pytest.warns(lc.CalibrationWarning, match="ck0.pt.*ck1.pt.*not on"):
        lo = lc.learned_for_checkpoint(_sensor(f), checkpoint=other)
    assert lo == lc.LearnedCalibration()


def test_an_old_file_with_one_dgml_entry_loads_and_keeps_its_rule(tmp_path, two):
    _, a, b, _ = two
    f = tmp_path / "old.json"
    f.write_text(json.dumps({"models": {"dgml": _entry(a, 2.0)}}))
    assert set(cal.load_models(str(f))) == {"dgml"}
    assert lc.learned_for_checkpoint(_sensor(f), checkpoint=a).chain.a == (2.0, 1.0, 2.0)
    with pytest.warns(lc.CalibrationWarning):
        assert lc.chain_for_checkpoint(_sensor(f), checkpoint=b) is None
    f.write_text(json.dumps({"models": {}}))  # no entry: nothing, silently
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert lc.learned_for_checkpoint(_sensor(f), checkpoint=a) == lc.LearnedCalibration()


def test_shipped_sim_calibration_gives_each_shipped_model_its_own_entry():
    sensor = cal.sensor_with_default({"source": "sim", "sensor": {"tactile": {}, "camera": {}}})
    shipped = lc.learned_for_checkpoint(sensor, checkpoint=SHIPPED)
    # the shipped model: sim.json's own dgml entry, as before, with the default inflation
    assert shipped.where == "sim" and shipped.blind_inflation is None
    assert shipped.chain == cal.load_models("sim")["dgml"].chain
    ext = lc.learned_for_checkpoint(sensor, checkpoint=EXTENSION)
    companion = cal.load_models("sim" + lc.LEARNED_SUFFIX)
    assert ext.where == "sim-learned" and ext.chain == companion[lc.entry_key("dgml", EXTENSION)].chain
    assert set(ext.blind_inflation) == {"camera", "tactile"}
    assert all(0 <= v < 1e4 for v in ext.blind_inflation.values())


torch = pytest.importorskip("torch")

from estimators.dgml import BAD_STEP_INFLATION, BLIND_INFLATION, DGMLEstimator  # noqa: E402
from estimators.errors import EstimatorError  # noqa: E402
from eval.corruptions import parse  # noqa: E402
from eval.store import Dataset  # noqa: E402
from fusion.protocols import Frame  # noqa: E402
from tests.test_dgml_stream import _frames, _one_thread, dataset, run  # noqa: E402,F401


def _stream(est, frames):
    est.reset(first_frame=frames[0])
    return [m for m in (est.update(frame=f) for f in frames[1:]) if m is not None]


def _camera_noise_frames(seq, at: int):
    """The sequence's frames with the camera replaced by uniform noise from step ``at`` on."""
    cam = parse("camera:uniform_noise")[0].apply(seq.camera, rng=np.random.default_rng(0))
    return [Frame(index=f.index, stamp=f.stamp, tactile=f.tactile,
                  camera=cam[f.index] if f.index >= at else f.camera) for f in _frames(seq)]


def test_default_inflation_is_the_old_rule_and_a_mapping_inflates_per_modality(dataset, run):
    seq = Dataset.open(dataset).load("s06")
    at = len(seq.stamps) // 2
    frames = _camera_noise_frames(seq, at)
    old = _stream(DGMLEstimator.from_checkpoint(run), frames)
    zero = _stream(DGMLEstimator.from_checkpoint(run, blind_inflation={"camera": 0.0, "tactile": 0.0}), frames)
    per = _stream(DGMLEstimator.from_checkpoint(run, blind_inflation={"camera": 3.0, "tactile": 0.0}), frames)
    assert len(old) == len(zero) == len(per) > 2
    seen_blind = seen_clean = False
    for o, z, p in zip(old, zero, per):
        np.testing.assert_array_equal(o.mean, z.mean)
        n = o.i1 - o.i0
        blind = sum(1 for t in range(o.i0, o.i1 + 1) if t >= at)  # the reference step counts
        if not blind:
            seen_clean = True
            np.testing.assert_array_equal(o.covariance, z.covariance)
            continue
        seen_blind = True
        assert "camera_noise" in o.health and "camera_noise" in p.health
        # the number (default): a blind step is a bad step plus BLIND_INFLATION x its share
        share = min(blind, n) / n
        np.testing.assert_allclose(o.covariance, z.covariance * (
            1 + BAD_STEP_INFLATION * share + BLIND_INFLATION * share), rtol=1e-12)
        assert o.extras["bad_steps"] == blind and z.extras["bad_steps"] == 0
        np.testing.assert_allclose(p.covariance, z.covariance * (1 + 3.0 * share), rtol=1e-12)
    assert seen_blind and seen_clean


def test_shipped_default_is_bit_identical_to_an_explicit_number(dataset, run):
    seq = Dataset.open(dataset).load("s06")
    frames = _camera_noise_frames(seq, len(seq.stamps) // 3)
    a = _stream(DGMLEstimator.from_checkpoint(run), frames)
    est = DGMLEstimator.from_checkpoint(run, blind_inflation={"camera": 1.0})
    est.set_blind_inflation(BLIND_INFLATION)   # back to the number: the old rule, bit for bit
    b = _stream(est, frames)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.covariance, y.covariance)
        assert x.extras == y.extras and x.health == y.health


def test_bad_blind_inflation_is_refused(run):
    for bad in (float("nan"), -1.0, {"camera": -1.0}, {"gps": 1.0}, {}, "x"):
        with pytest.raises(EstimatorError, match="blind_inflation"):
            DGMLEstimator.from_checkpoint(run, blind_inflation=bad)


def test_factory_gives_each_shipped_checkpoint_its_own_term_and_inflation():
    from estimators.factory import build

    sensor = cal.sensor_with_default({"source": "sim", "sensor": {"tactile": {}, "camera": {}}})
    got = {}
    for ck in (SHIPPED, EXTENSION):
        cfg = {"estimators": [{"name": "dgml", "params": {"checkpoint": str(ck), "fast": False}}]}
        got[ck] = build(cfg, sensor=sensor).estimators[0]
    assert got[SHIPPED].blind_inflation == BLIND_INFLATION
    assert got[SHIPPED].chain == cal.load_models("sim")["dgml"].chain
    ext = cal.load_models("sim" + lc.LEARNED_SUFFIX)[lc.entry_key("dgml", EXTENSION)]
    assert got[EXTENSION].chain == ext.chain and got[EXTENSION].chain != got[SHIPPED].chain
    assert got[EXTENSION].blind_inflation == lc.learned_for_checkpoint(
        sensor, checkpoint=EXTENSION).blind_inflation
