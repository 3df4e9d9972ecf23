"""DGMLEstimator (streaming, windows, bad input), calibration into the checkpoint, ONNX export.

One tiny model is trained once per module (tiny preset, 8 short synthetic sequences)."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dgml.checkpoint import load_checkpoint, load_model  # noqa: E402
from dgml.errors import DGMLError  # noqa: E402
from dgml.train import TrainConfig  # noqa: E402
from eval.pipelines.train_data import train  # noqa: E402
from estimators.dgml import DGMLEstimator  # noqa: E402
from eval.cli import main  # noqa: E402
from eval.store import Dataset  # noqa: E402
from fusion.gate_covariance import GateCovarianceModel  # noqa: E402
from fusion.protocols import Estimator, Frame  # noqa: E402
from tests.test_dgml_train import synthetic_dataset  # noqa: E402

W = 5


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("dgml_stream_data"),
                             [f"s{i:02d}" for i in range(10)], seed=7, t=24,
                             splits={"train": slice(4), "eval": slice(4, None),
                                     "eval_known": slice(4, 7), "eval_unknown": slice(7, None)})


def _train(data, out, mode, preset="tiny"):
    torch.set_num_threads(1)
    cfg = TrainConfig(data=str(data), out=str(out), preset=preset, window=W, epochs=1,
                      windows_per_epoch=16, batch_size=8, lr=1e-2, threads=1, seed=1, mode=mode,
                      seq_len=24)
    train(cfg, progress=False)
    return out


@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory):
    return _train(dataset, tmp_path_factory.mktemp("runs") / "windowed", "windowed")


@pytest.fixture(scope="module")
def motion_run(dataset, tmp_path_factory):
    """A ``motion_input`` preset (frame difference as a second CNN input channel)."""
    return _train(dataset, tmp_path_factory.mktemp("runs") / "motion", "windowed", "tiny-motion")


@pytest.fixture(params=["plain", "motion"])
def any_run(request, run, motion_run):
    return run if request.param == "plain" else motion_run


def _frames(seq):
    return [Frame(index=t, stamp=float(seq.stamps[t]), camera=seq.camera[t], tactile=seq.tactile[t])
            for t in range(len(seq.stamps))]


def _stream(est, frames):
    est.reset(first_frame=frames[0])
    return [m for m in (est.update(frame=f) for f in frames[1:]) if m is not None]


def test_windows_chain_and_match_the_batched_forward(dataset, any_run):
    run = any_run
    est = DGMLEstimator.from_checkpoint(run)
    assert isinstance(est, Estimator) and est.inputs == {"camera", "tactile"}
    assert not est.calibrated  # no gate model stored yet: the residual-based default
    seq = Dataset.open(dataset).load("s04")
    ms = _stream(est, _frames(seq))
    assert [(m.i0, m.i1) for m in ms] == [(k * (W - 1), (k + 1) * (W - 1)) for k in range(len(ms))]
    assert len(ms) == (len(seq.stamps) - 1) // (W - 1)
    model = load_model(run / "best.pt")
    from dgml.data import prepare_frames

    cam = torch.from_numpy(prepare_frames(seq.camera, model.config.preset.camera_hw, "c"))
    tac = torch.from_numpy(prepare_frames(seq.tactile, model.config.preset.tactile_hw, "t"))
    for m in ms:  # the window i0 .. i0 + W - 1 as one sequence forward
        with torch.no_grad():
            out = model(cam[None, m.i0:m.i1 + 1], tac[None, m.i0:m.i1 + 1])
        np.testing.assert_allclose(m.mean[:2], out[0][0, -1, :2].numpy(), rtol=1e-4, atol=1e-4)
        assert m.extras["alpha"] == pytest.approx(float(out[1][0, 1:].mean()), abs=1e-5)
        assert m.extras["span"] == W - 1 and m.extras["calibrated"] == 0.0
    eager = _stream(DGMLEstimator.from_checkpoint(run, fast=False), _frames(seq))  # default: fused
    np.testing.assert_allclose([m.mean for m in eager], [m.mean for m in ms], rtol=1e-5, atol=1e-5)
    partial = _stream(DGMLEstimator.from_checkpoint(run, emit="partial"), _frames(seq))
    assert len(partial) == len(seq.stamps) - 1
    assert {(m.i0, m.i1) for m in ms} <= {(m.i0, m.i1) for m in partial}


@pytest.mark.parametrize("preset", ["tiny", "tiny-motion"])
def test_paper_mode_measures_since_grasp_start(dataset, tmp_path, preset):
    paper = _train(dataset, tmp_path / "paper", "paper", preset)
    seq = Dataset.open(dataset).load("s05")
    ms = _stream(DGMLEstimator.from_checkpoint(paper / "last.pt", emit="partial"), _frames(seq))
    assert all(m.i0 == 0 for m in ms) and [m.i1 for m in ms] == list(range(1, len(seq.stamps)))
    model = load_model(paper / "last.pt")
    from dgml.evaluate import predict_sequence

    out, _ = predict_sequence(model, *[__import__("dgml.data", fromlist=["x"]).prepare_frames(
        x, hw, "x") for x, hw in ((seq.camera, model.config.preset.camera_hw),
                                  (seq.tactile, model.config.preset.tactile_hw))])
    np.testing.assert_allclose(np.array([m.mean[:2] for m in ms]), out[1:, :2], rtol=1e-4, atol=1e-4)
    window = _stream(DGMLEstimator.from_checkpoint(paper / "last.pt"), _frames(seq))
    assert [m.i1 for m in window] == [k * (W - 1) for k in range(1, len(window) + 1)]


def test_bad_frames_never_crash_and_grow_the_covariance(dataset, run):
    seq = Dataset.open(dataset).load("s06")
    clean = _stream(DGMLEstimator.from_checkpoint(run), _frames(seq))
    frames = _frames(seq)
    nan_cam = seq.camera[2].astype(np.float32)
    nan_cam[:5] = np.nan
    frames[2] = Frame(index=2, stamp=frames[2].stamp, camera=nan_cam, tactile=seq.tactile[2])
    frames[3] = Frame(index=3, stamp=frames[3].stamp, camera=None, tactile=np.zeros((3, 3, 3)))
    frames[6] = Frame(index=6, stamp=frames[6].stamp, camera=np.full((80, 120), np.inf),
                      tactile=seq.tactile[6][..., None].repeat(3, -1))  # RGB tactile is fine
    est = DGMLEstimator.from_checkpoint(run)
    bad = _stream(est, frames)
    assert [(m.i0, m.i1) for m in bad] == [(m.i0, m.i1) for m in clean]
    assert bad[0].extras["bad_steps"] == 2 and bad[1].extras["bad_steps"] == 1
    assert est.health["bad_frames"] == 3
    assert np.trace(bad[0].covariance) > 5 * np.trace(clean[0].covariance)
    assert all(np.all(np.isfinite(m.mean)) for m in bad)
    with pytest.raises(Exception, match="after"):
        est.update(frame=frames[1])


def test_calibrate_writes_a_gate_model_the_estimator_uses(dataset, run, capsys):
    assert main(["calibrate", str(run), "--data", str(dataset), "--no-progress"]) == 1
    assert "no sensor section" in capsys.readouterr().err   # synthetic: no classical estimators
    assert not (run / "calibrated.pt").exists()              # refused before the gate fit
    assert main(["calibrate", str(run), "--data", str(dataset), "--no-progress", "--no-classical"]) == 0
    text = capsys.readouterr().out
    assert "eval_known [all]" in text and "eval_unknown [window_end]" in text
    from estimators.calibration import load_models
    from estimators.learned_chain import checkpoint_digest

    dgml = load_models(str(run / "calibration.json"))["dgml"]   # DGML's chain term, for calibrated.pt
    assert dgml.chain is not None and dgml.checkpoint_sha256 == checkpoint_digest(run / "calibrated.pt")
    ckpt = load_checkpoint(run / "calibrated.pt")
    gate = GateCovarianceModel.from_dict(dict(ckpt["gate_covariance"]))
    rep = ckpt["calibration"]
    assert rep["split"] == "eval_known" and gate.n == rep["splits"]["eval_known"]["all"]["rows"]
    # the fit's inflation makes the mean NEES on the fitting rows exactly 3; the coverage
    # target then rescales it so that 95 % of those rows lie in their 95 % ellipse
    assert rep["before_target"]["all"]["mean_nees"] == pytest.approx(3.0, rel=1e-6)
    assert 0.93 <= rep["splits"]["eval_known"]["all"]["coverage95"] <= 0.99
    assert 0 < rep["splits"]["eval_unknown"]["all"]["coverage95"] <= 1
    assert json.loads((run / "calibrated.json").read_text())["kind"] == gate.kind
    assert load_checkpoint(run / "best.pt").get("gate_covariance") is None  # source untouched
    est = DGMLEstimator.from_checkpoint(run)  # run dir: calibrated.pt first
    assert est.calibrated
    seq = Dataset.open(dataset).load("s08")
    m = _stream(est, _frames(seq))[0]
    np.testing.assert_allclose(m.covariance, gate.covariance(
        alpha=m.extras["alpha"], beta=m.extras["beta"], span=W - 1), rtol=1e-9)
    assert main(["calibrate", str(run), "--data", str(dataset), "--split", "eval_unknown"]) == 1
    assert "unknown" in capsys.readouterr().err
    with pytest.raises(DGMLError, match="overwrite"):
        from eval.pipelines.calibrate import calibrate

        calibrate(run / "best.pt", dataset, out=run / "best.pt", progress=False)


def test_estimator_on_onnxruntime_streams_the_same_measurements(dataset, motion_run):
    pytest.importorskip("onnxruntime")
    seq = Dataset.open(dataset).load("s07")
    ref = _stream(DGMLEstimator.from_checkpoint(motion_run, fast=False), _frames(seq))
    got = _stream(DGMLEstimator.from_checkpoint(motion_run, fast="onnx"), _frames(seq))
    assert len(got) == len(ref) > 0
    for a, b in zip(ref, got):
        assert (a.i0, a.i1) == (b.i0, b.i1)
        np.testing.assert_allclose(b.mean, a.mean, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-3, atol=1e-8)


def test_onnx_without_onnxruntime_is_one_clear_error(run, monkeypatch):
    from estimators.errors import EstimatorError

    monkeypatch.setitem(__import__("sys").modules, "onnxruntime", None)  # import fails
    with pytest.raises(EstimatorError, match=r"needs onnxruntime: pip install 'inhand\[onnx\]'"):
        DGMLEstimator.from_checkpoint(run, fast="onnx")


def test_default_path_is_onnxruntime_where_installed_else_torchscript(run, monkeypatch):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    assert "onnx_export" in DGMLEstimator.from_checkpoint(run)._step.__module__
    monkeypatch.setitem(__import__("sys").modules, "onnx", None)  # no exporter: torch, no error
    assert DGMLEstimator.from_checkpoint(run)._step.__module__ == "dgml.fast"


def test_onnx_step_matches_torch(any_run, tmp_path, capsys):
    run = any_run
    pytest.importorskip("onnxruntime")
    from dgml.onnx_export import parity

    out = tmp_path / "step.onnx"
    assert main(["export-onnx", str(run), "--out", str(out)]) == 0
    assert "parity vs torch" in capsys.readouterr().out
    assert parity(run / "best.pt", out, batch=1, steps=4) < 1e-4


@pytest.mark.parametrize("impl", ["fused", "onnx"])
@pytest.mark.parametrize("variant", ["dgml", "image", "tactile", "nogate"])
@pytest.mark.parametrize("preset", ["tiny", "tiny-motion"])
def test_fast_step_equals_model_step(variant, preset, impl):
    from dgml.fast import fast_step
    from dgml.model import ModelConfig, build_model
    from dgml.presets import get_preset

    torch.manual_seed(0)
    model = build_model(ModelConfig(get_preset(preset), variant=variant, gate_norm=variant == "dgml"))
    model.set_normalisation(input_mean=(100.0, 120.0), input_std=(40.0, 30.0),
                            target_scale=(2.0, 2.0, 0.05))
    with torch.no_grad():  # non-trivial BN statistics: folding must use them
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    model.eval()
    if impl == "onnx":
        pytest.importorskip("onnxruntime")
        from dgml.onnx_export import onnx_step

        fast = onnx_step(model, threads=1)
    else:
        fast = fast_step(model)
    s1 = s2 = model.initial_state(1)
    prev = (None, None)
    for _ in range(4):
        cam = torch.randint(0, 256, (1, 20, 30), dtype=torch.uint8)
        tac = torch.randint(0, 256, (1, 40, 30), dtype=torch.uint8)
        c, t = (cam if model.uses_camera else None), (tac if model.uses_tactile else None)
        with torch.no_grad():
            ref = model.step(c, t, s1, *(prev if preset == "tiny-motion" else ()))
        got = fast(c, t, s2, *(prev if preset == "tiny-motion" else ()))
        for r, g in zip(ref[:3], got[:3]):
            torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)
        s1, s2, prev = ref[3], got[3], (c, t)


def test_a_model_loaded_again_reuses_its_step_graph_and_a_changed_one_does_not():
    """onnx_step traces a model's graph once per digest (a tracker built per grasp loads the
    same checkpoint again); a model whose weights differ gets a graph of its own."""
    import copy

    pytest.importorskip("onnxruntime")
    from dgml.model import ModelConfig, build_model
    from dgml.onnx_export import EXPORTS, onnx_step
    from dgml.presets import get_preset

    torch.manual_seed(0)
    a = build_model(ModelConfig(get_preset("tiny"))).eval()
    b = copy.deepcopy(a)
    before = EXPORTS.exports
    onnx_step(a, threads=1), onnx_step(b, threads=1)
    assert EXPORTS.exports == before + 1
    with torch.no_grad():
        next(b.parameters()).add_(0.5)
    step = onnx_step(b, threads=1)
    assert EXPORTS.exports == before + 2
    cam = torch.randint(0, 256, (1, 20, 30), dtype=torch.uint8)
    tac = torch.randint(0, 256, (1, 40, 30), dtype=torch.uint8)
    with torch.no_grad():
        ref = b.step(cam, tac, b.initial_state(1))
    torch.testing.assert_close(step(cam, tac, b.initial_state(1))[0], ref[0], rtol=1e-4, atol=1e-5)


def _first_window(run, frames, **kw):
    """The measurement of the first step after ``frames[0]`` (``emit="partial"``), ``kw`` to the
    estimator."""
    est = DGMLEstimator.from_checkpoint(run, emit="partial", **kw)
    est.reset(first_frame=frames[0])
    return est.update(frame=frames[1])


def test_blind_modality_makes_the_window_uninformative_and_is_flagged(dataset, run):
    """A camera replaced by uniform noise is found from the frames (estimators.quality): the
    window's measurement carries ``camera_noise`` and a covariance inflated by about
    BLIND_INFLATION; ``blind_inflation=0`` (a gate that reacts) keeps the clean-data law."""
    from estimators.dgml import BAD_STEP_INFLATION, BLIND_INFLATION
    from estimators.errors import EstimatorError
    from eval.store import Dataset

    seq = Dataset.open(dataset).load(Dataset.open(dataset).names[0])
    rng = np.random.default_rng(0)
    clean = _frames(seq)
    noisy = [clean[0]] + [Frame(index=f.index, stamp=f.stamp, tactile=f.tactile,
                                camera=rng.integers(0, 256, f.camera.shape).astype(np.uint8))
                          for f in clean[1:]]

    m_clean = _first_window(run, clean)
    m_noisy = _first_window(run, noisy)
    m_kept = _first_window(run, noisy, blind_inflation=0.0)
    assert m_clean.health == () and "camera_noise" in m_noisy.health
    ratio = np.diag(m_noisy.covariance) / np.diag(m_kept.covariance)
    # one step read after the reference, blind: bad-step and blind terms both apply
    expected = (1 + BAD_STEP_INFLATION + BLIND_INFLATION) / (1 + BAD_STEP_INFLATION)
    assert ratio == pytest.approx(np.full(3, expected), rel=1e-6)
    with pytest.raises(EstimatorError, match="blind_inflation"):
        DGMLEstimator.from_checkpoint(run, blind_inflation=float("nan"))


def test_an_occluded_camera_counts_as_blind(dataset, run):
    """A camera frame with an occluder over a quarter of the view (estimators.quality's block
    grid) is a blind step for DGML: ``camera_occluded`` in the health and the blind inflation on
    the window; ``occluded_is_blind=False`` keeps the clean-data law and no flag."""
    from estimators.dgml import BAD_STEP_INFLATION, BLIND_INFLATION
    from eval.store import Dataset

    seq = Dataset.open(dataset).load(Dataset.open(dataset).names[0])
    clean = _frames(seq)

    def occluded(f):
        cam = np.array(f.camera, copy=True)
        h, w = cam.shape[:2]
        cam[: h // 2, : w // 2] = 0 if cam.mean() > 127 else 255
        return Frame(index=f.index, stamp=f.stamp, tactile=f.tactile, camera=cam)

    frames = [clean[0]] + [occluded(f) for f in clean[1:]]
    m, m_off = _first_window(run, frames), _first_window(run, frames, occluded_is_blind=False)
    assert "camera_occluded" in m.health and "camera_occluded" not in m_off.health
    ratio = np.diag(m.covariance) / np.diag(m_off.covariance)
    expected = (1 + BAD_STEP_INFLATION + BLIND_INFLATION) / 1.0
    assert ratio == pytest.approx(np.full(3, expected), rel=1e-6)


def test_chain_term_rides_on_every_window_and_changes_nothing_else(dataset, run):
    from estimators.chain_calibration import CHAIN_A, CHAIN_B, SHARED_RHO, ChainTerm

    seq = Dataset.open(dataset).load("s06")
    term = ChainTerm(a=(1.5, 2.0, 1.2), b=(0.1, 0.3, 0.0), rho=0.0)
    plain = _stream(DGMLEstimator.from_checkpoint(run), _frames(seq))
    chained = _stream(DGMLEstimator.from_checkpoint(run, chain=term), _frames(seq))
    assert len(chained) == len(plain) > 1
    for p, c in zip(plain, chained):
        np.testing.assert_array_equal(p.mean, c.mean)
        np.testing.assert_array_equal(p.covariance, c.covariance)
        assert [c.extras[k] for k in CHAIN_A] == [1.5, 2.0, 1.2]
        assert [c.extras[k] for k in CHAIN_B] == [0.1, 0.3, 0.0] and c.extras[SHARED_RHO] == 0.0
        assert not set(CHAIN_A) & set(p.extras)


def test_factory_gives_the_chain_term_to_the_checkpoint_it_was_fitted_on(tmp_path):
    """sim.json records the shipped model's digest: the shipped model (or a byte-identical copy)
    gets its term on simulated sensors, a changed checkpoint does not (warned), real sensors
    (gelsight.json: no DGML entry) never."""
    import shutil
    import warnings

    from estimators.calibration import learned_chain, sensor_with_default
    from estimators.factory import ESTIMATORS
    from estimators.learned_chain import CalibrationWarning

    shipped = __import__("pathlib").Path(__import__("dgml").__file__).parent / "pretrained" / "dgml.pt"
    if not shipped.is_file():
        pytest.skip("no shipped model in this build")
    meta = {"source": "sim", "sensor": {"camera": {}, "tactile": {}}}
    sim = sensor_with_default(meta)
    term = learned_chain(meta)
    assert term is not None and max(term.b) > 0  # sim.json carries the fitted term
    assert ESTIMATORS["dgml"](sim, {"checkpoint": str(shipped)}).chain == term
    assert ESTIMATORS["dgml"]({"camera": {}, "tactile": {}}, {"checkpoint": str(shipped)}).chain is None  # real
    copy = tmp_path / "copy.pt"
    shutil.copy(shipped, copy)  # the same bytes: the same model, the same residuals
    assert ESTIMATORS["dgml"](sim, {"checkpoint": str(copy)}).chain == term
    mine = tmp_path / "mine.pt"
    ckpt = load_checkpoint(shipped)
    ckpt["note"] = "retrained"
    torch.save(ckpt, mine)  # another model of the user's: its residuals were not fitted
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert ESTIMATORS["dgml"](sim, {"checkpoint": str(mine)}).chain is None
        assert ESTIMATORS["dgml"](sim, {"checkpoint": str(mine)}).chain is None
    said = [str(w.message) for w in caught if issubclass(w.category, CalibrationWarning)]
    assert len(said) == 1 and str(mine) in said[0] and "dgml/pretrained/dgml.pt" in said[0]
