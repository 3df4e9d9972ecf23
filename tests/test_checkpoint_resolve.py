"""One checkpoint resolver: a run directory means the same file in every command.

The bug this guards against: ``inhand track --checkpoint RUN`` loaded ``best.pt`` while
``inhand eval --checkpoints RUN`` loaded ``calibrated.pt``, so ``track`` ignored the calibration.
"""

from __future__ import annotations

import json

import pytest

from dgml.errors import DGMLError
from eval.cli import main

torch = pytest.importorskip("torch")

from dgml.checkpoint import RUN_CHECKPOINTS, resolve_checkpoint  # noqa: E402


def _run_dir(tmp_path, names):
    run = tmp_path / "run"
    run.mkdir()
    for n in names:
        (run / n).write_bytes(b"not read by the resolver")
    return run


@pytest.mark.parametrize("names, expected", [
    (RUN_CHECKPOINTS, "calibrated.pt"),
    (("best.pt", "last.pt"), "best.pt"),
    (("last.pt",), "last.pt"),
    (("calibrated.pt", "last.pt"), "calibrated.pt"),
])
def test_resolution_order(tmp_path, names, expected):
    run = _run_dir(tmp_path, names)
    assert resolve_checkpoint(run) == run / expected
    assert resolve_checkpoint(run / names[-1]) == run / names[-1]  # a file is itself


def test_calibration_source_skips_the_calibrated_copy(tmp_path):
    run = _run_dir(tmp_path, RUN_CHECKPOINTS)
    assert resolve_checkpoint(run, calibrated=False) == run / "best.pt"


def test_errors_name_the_folder_and_what_was_looked_for(tmp_path):
    run = _run_dir(tmp_path, ("model.pt",))
    with pytest.raises(DGMLError, match=r"run: no checkpoint .*calibrated\.pt, best\.pt, last\.pt"):
        resolve_checkpoint(run)
    with pytest.raises(DGMLError, match="nowhere: no such checkpoint file or run directory"):
        resolve_checkpoint(tmp_path / "nowhere")


def test_track_and_eval_load_the_same_file_for_one_run_directory(tmp_path, monkeypatch):
    """``inhand track --checkpoint RUN`` and ``inhand eval --checkpoints RUN`` both pick
    RUN/calibrated.pt over RUN/best.pt (each a real, different checkpoint)."""
    from test_eval_cli import _tiny_checkpoint
    from test_track import _dataset, grasp

    from estimators.dgml import DGMLEstimator
    from eval.experiments import runner

    torch.set_num_threads(1)
    run = tmp_path / "run"
    run.mkdir()
    _tiny_checkpoint(run / "best.pt", "image")
    _tiny_checkpoint(run / "calibrated.pt", "tactile")
    ds = _dataset(tmp_path, [grasp("a", length=10)])
    loaded = []
    real = DGMLEstimator.from_checkpoint.__func__

    def spy(cls, path, **kwargs):
        loaded.append(path)
        return real(cls, path, **kwargs)

    monkeypatch.setattr(DGMLEstimator, "from_checkpoint", classmethod(spy))
    assert main(["track", "--data", str(ds.root), "--out", str(tmp_path / "t"),
                 "--checkpoint", str(run), "--bag-format", "none"]) == 0
    assert [resolve_checkpoint(p) for p in loaded] == [run / "calibrated.pt"]
    config = json.loads((tmp_path / "t" / "config.json").read_text())
    assert config["checkpoint"] == str(run / "calibrated.pt")

    seen = []

    class Stop(Exception):
        pass

    def fake_run_evaluation(cfg, **kwargs):
        seen.extend(cfg.checkpoints)
        raise Stop

    monkeypatch.setattr(runner, "run_evaluation", fake_run_evaluation)
    with pytest.raises(Stop):
        main(["eval", "--data", str(ds.root), "--out", str(tmp_path / "e"),
              "--checkpoints", str(run)])
    assert [resolve_checkpoint(p) for p in seen] == [run / "calibrated.pt"]
