"""Int8 step graphs (dgml.quantize): what is quantised, the digest check, the estimator and CLI path."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import simulate_combined

pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from dgml import pretrained  # noqa: E402
from dgml.checkpoint import load_model  # noqa: E402
from estimators.dgml import DGMLEstimator  # noqa: E402
from estimators.errors import EstimatorError  # noqa: E402
from eval.cli import main  # noqa: E402
from eval.store import Dataset  # noqa: E402


@pytest.fixture(scope="module")
def grasp(tmp_path_factory):
    root = simulate_combined(tmp_path_factory.mktemp("sim") / "tiny", ["tape_a"], 25)
    return root, Dataset.open(root).load("tape_a_combined_00")


@pytest.fixture(scope="module")
def int8_graph(grasp, tmp_path_factory):
    from dgml.quantize import quantize_step
    from eval.pipelines.quantize_dgml import record_feeds

    ckpt = pretrained.path("dgml")
    model = load_model(ckpt)
    feeds = record_feeds(model, [grasp[1]], checkpoint=ckpt)
    assert len(feeds) >= len(grasp[1].stamps)   # every step, window starts read twice
    path = tmp_path_factory.mktemp("int8") / "step-int8.onnx"
    path.write_bytes(quantize_step(model, feeds))
    return path


def _windows(est, seq):
    from estimators.runner import run

    _, ms = run(est, stamps=seq.stamps, camera=seq.camera, tactile=seq.tactile)
    return np.array([m.mean for m in ms])


def test_every_convolution_but_each_cnns_first_is_int8(int8_graph):
    from dgml.onnx_export import DIGEST_KEY, model_digest
    from dgml.quantize import first_convolutions

    proto = onnx.load(str(int8_graph))
    weights = {w.name: w for w in proto.graph.initializer}
    convs = [n for n in proto.graph.node if n.op_type == "Conv"]
    first = first_convolutions(proto.graph)
    assert len(first) == 2 and {f.strip("/").split("/")[0] for f in first} == {"cnn_img", "cnn_tac"}
    for n in convs:   # QDQ: a quantised convolution reads its weight through DequantizeLinear
        float_weight = n.input[1] in weights and weights[n.input[1]].data_type == onnx.TensorProto.FLOAT
        assert float_weight == (n.name in first), n.name
    assert any(n.op_type == "DynamicQuantizeLSTM" for n in proto.graph.node)
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta[DIGEST_KEY] == model_digest(load_model(pretrained.path("dgml")))


def test_the_estimator_streams_the_int8_graph_close_to_the_float_one(grasp, int8_graph):
    seq = grasp[1]
    ref = _windows(DGMLEstimator.from_checkpoint(pretrained.path("dgml"), fast="onnx"), seq)
    got = _windows(DGMLEstimator.from_checkpoint(pretrained.path("dgml"), onnx_graph=int8_graph), seq)
    assert got.shape == ref.shape and np.isfinite(got).all()
    # int8 rounding moves each window by a small share of its motion (measured: a few %)
    scale = np.abs(ref).max(axis=0)
    assert np.all(np.abs(got - ref).max(axis=0) <= 0.1 * scale + np.array([0.02, 0.02, 1e-3]))


def test_a_graph_of_another_model_or_no_graph_is_refused_naming_the_file(int8_graph, tmp_path):
    import torch

    from dgml.onnx_export import model_digest

    other = load_model(pretrained.path("dgml"))
    before = model_digest(other)
    with torch.no_grad():
        next(other.parameters()).add_(1e-3)
    assert model_digest(other) != before
    with pytest.raises(EstimatorError, match=f"{int8_graph}.*another model"):
        DGMLEstimator(model=other, onnx_graph=int8_graph)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a graph")
    with pytest.raises(EstimatorError, match=f"{junk}: not a readable ONNX"):
        DGMLEstimator.from_checkpoint(pretrained.path("dgml"), onnx_graph=junk)
    with pytest.raises(EstimatorError, match="onnxruntime on the CPU"):
        DGMLEstimator.from_checkpoint(pretrained.path("dgml"), onnx_graph=int8_graph, fast="bf16")


def test_export_onnx_writes_an_int8_graph_the_estimator_takes(grasp, tmp_path, capsys):
    out = tmp_path / "q.onnx"
    assert main(["export-onnx", str(pretrained.path("dgml")), "--int8-data", str(grasp[0]),
                 "--int8-split", "eval", "--int8-sequences", "1", "--out", str(out)]) == 0
    assert "int8 ONNX streaming step" in capsys.readouterr().out
    assert len(_windows(DGMLEstimator.from_checkpoint(pretrained.path("dgml"), onnx_graph=out), grasp[1]))
    assert main(["export-onnx", str(pretrained.path("dgml")), "--int8-data", str(grasp[0]),
                 "--int8-split", "train", "--out", str(tmp_path / "none.onnx")]) != 0
    assert "split 'train' is empty" in capsys.readouterr().err
    assert not (tmp_path / "none.onnx").exists()


def test_a_stored_graph_without_onnxruntime_is_one_clear_error(int8_graph, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "onnxruntime", None)  # import fails
    with pytest.raises(EstimatorError, match=r"onnx_graph needs onnxruntime: pip install 'inhand\[onnx\]'"):
        DGMLEstimator.from_checkpoint(pretrained.path("dgml"), onnx_graph=int8_graph)


@pytest.mark.filterwarnings("ignore::estimators.learned_chain.CalibrationWarning")  # image.pt: no chain term
def test_track_streams_dgml_through_a_stored_graph(grasp, int8_graph, tmp_path, capsys):
    import json

    root, ckpt = grasp[0], str(pretrained.path("dgml"))
    args = ["track", str(root), "--estimators", "dgml", "--checkpoint", ckpt, "--bag-format", "none"]
    assert main([*args, "--out", str(tmp_path / "f")]) == 0, capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "q"), "--dgml-graph", str(int8_graph)]) == 0, \
        capsys.readouterr().err
    assert json.loads((tmp_path / "q" / "config.json").read_text())["dgml_graph"] == str(int8_graph.resolve())
    f, q = (np.load(tmp_path / r / "grasps" / "tape_a_combined_00" / "track.npz")["in_hand"] for r in "fq")
    assert not np.array_equal(f, q) and np.abs(f - q).max() < 0.5   # int8 rounding, not another track
    capsys.readouterr()
    other = str(pretrained.path("image"))
    for extra, msg in ((["--dgml-graph", str(tmp_path / "none.onnx")], "no such file"),
                       (["--dgml-graph", str(int8_graph), "--estimators", "tactile_slip"], "needs --estimators with dgml"),
                       (["--dgml-graph", str(int8_graph), "--checkpoint", other], "built for another model")):
        assert main([*args, "--out", str(tmp_path / "e"), *extra]) == 1
        assert msg in capsys.readouterr().err
        assert not (tmp_path / "e").exists()
