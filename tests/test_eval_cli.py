"""``inhand eval`` end to end on a tiny dataset with real (untrained) DGML checkpoints, and the
DGML predictor's window chaining."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eval.cli import main
from eval.experiments.runner import check_metrics_schema
from fusion import se2

torch = pytest.importorskip("torch")


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _tiny_checkpoint(path: Path, variant: str, mode: str = "windowed") -> Path:
    from dgml.checkpoint import save_checkpoint
    from dgml.model import ModelConfig, build_model
    from dgml.presets import get_preset

    torch.manual_seed(0)
    cfg = ModelConfig(preset=get_preset("tiny"), variant=variant, mode=mode, window=8)
    model = build_model(cfg)
    save_checkpoint(path, {"model": cfg.to_dict(), "state_dict": model.state_dict()})
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from test_eval_experiments import make_dataset

    root = tmp_path_factory.mktemp("cli")
    ds = make_dataset(root / "data", per_object=1, t=24)
    runs = root / "runs"
    for v in ("image", "tactile", "nogate", "dgml"):
        (runs / v).mkdir(parents=True)
        _tiny_checkpoint(runs / v / "best.pt", v)
    (runs / "dgml" / "curves.csv").write_text(
        "epoch,train_loss,val_loss,val_acc_trans_mm,val_acc_rot_deg\n1,0.5,0.6,3.0,2.0\n2,0.3,0.4,2.0,1.5\n")
    return ds.root, runs


def test_eval_cli_smoke(tiny, tmp_path, capsys):
    data, runs = tiny
    out = tmp_path / "out"
    args = ["eval", str(data), "--out", str(out), "--long-data", str(data), "--max-long", "1",
            "--scenario", "drop=camera:dropout(p=0.5)",
            "--checkpoints", f"{runs / 'image'},{runs / 'tactile'}",
            "--checkpoints", str(runs / "nogate"), "--checkpoints", str(runs / "dgml" / "best.pt")]
    assert main(args) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert check_metrics_schema(m) == []
    assert set(m["table1"]) == {"image", "tactile", "nogate", "dgml"}
    assert set(m["noise_sweep"]) == {"0", "400", "450", "500"}
    assert len(m["meta"]["checkpoints"]) == 4
    details = json.loads((out / "details.json").read_text())
    assert details["learning_curves"]["dgml"]["epochs"] == 2
    report = (out / "report.md").read_text()
    assert "figures/learning_curves.png" in report and (out / "figures" / "learning_curves.png").is_file()
    assert "Table I" in capsys.readouterr().out
    assert all(set(v) == {"normal", "no_image", "no_tactile", "drop", "long"} for v in m["tracking"].values())
    assert json.loads((out / "config.json").read_text())["scenarios"] == {"drop": "camera:dropout(p=0.5)"}


def test_eval_cli_bad_input_is_one_line(tmp_path, capsys):
    assert main(["eval", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "manifest.json" in err[0]
    (tmp_path / "r").mkdir()
    assert main(["eval", "--data", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--checkpoints", str(tmp_path / "r")]) == 1
    assert "no checkpoint" in capsys.readouterr().err
    assert main(["eval", "--data", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--scenario", "x=camera:blur"]) == 1
    assert "unknown kind 'blur'" in capsys.readouterr().err


class _OracleModel:
    """Stand-in network: frames carry their step index; outputs the true change since the
    window's first step (what a perfect windowed model would), alpha = step / 100."""

    uses_camera = uses_tactile = True

    def __init__(self, gt, mode, window):
        from types import SimpleNamespace

        self.gt, self.config = gt, SimpleNamespace(mode=mode, window=window, variant="dgml")

    def eval(self):
        return self

    def __call__(self, cam, tac, state=None):
        idx = cam[0, :, 0, 0].long().numpy()
        base = 0 if self.config.mode == "paper" else idx[0]
        out = se2.between(self.gt[base], self.gt[idx])
        a = torch.as_tensor(idx / 100.0)[None]
        return torch.as_tensor(out)[None], a, 1 - a, state


@pytest.mark.parametrize("mode,window,n", [("windowed", 5, 23), ("windowed", 8, 8), ("paper", 6, 20)])
def test_dgml_predictor_chains_windows_exactly(mode, window, n):
    from eval.experiments.dgml_predictor import DGMLPredictor
    from eval.sequence import Sequence

    rng = np.random.default_rng(n)
    gt = se2.cumulative_compose(rng.normal(0, 1, (n - 1, 3)) * [1, 1, 0.05])
    frames = np.repeat(np.arange(n, dtype=np.uint8)[:, None, None], 4, axis=1).repeat(4, axis=2)
    seq = Sequence(name="s", stamps=np.arange(n) / 15.0, camera=frames, tactile=frames, ground_truth=gt)
    pred = DGMLPredictor.__new__(DGMLPredictor)
    pred.model = _OracleModel(gt, mode, window)
    pred.prepare = lambda s: s  # frames already at the network's size
    out = pred(sequence=seq)
    np.testing.assert_allclose(out.changes, gt, atol=1e-9)
    np.testing.assert_allclose(out.alpha, np.arange(n) / 100.0)
